import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vertiakd.cli import app
from vertiakd.config import DT
from vertiakd.dataset import Dataset
from vertiakd.experiments.history import (
    COMPONENTS,
    ZERO_MOTION,
    episode_halves,
    features,
    fit_ridge,
    linear_rollout,
    polynomial,
    probe_log,
    r_squared,
    rollout_starts,
    summarize,
    usable_rows,
)
from vertiakd.fe_training import pose_errors
from vertiakd.frames import compose, relative_motion
from vertiakd.logs import Log

SPEED = 7


@pytest.fixture(scope="module")
def log(tiny_library) -> Log:
    data, _ = tiny_library
    return Dataset.load(data).logs[0]


def lagged_response(log: Log, gain: float) -> Log:
    """The log with dx replaced by a response to the change of speed as well as the speed:
    dx_t = dt * (v_t + gain * (v_t - v_{t-1})), v_{t-1} = v_t at an episode's first step."""
    v = log.x[:, SPEED].astype(np.float64)
    previous = np.r_[v[:1], v[:-1]]
    first = np.r_[True, log.episode[1:] != log.episode[:-1]]
    previous[first] = v[first]
    x_next = log.x_next.copy()
    x_next[:, 0] = DT * (v + gain * (v - previous))
    return dataclasses.replace(log, x_next=x_next)


def test_usable_rows_have_their_history_in_their_episode(log):
    for lags in (0, 1, 2):
        rows = usable_rows(log, lags)
        assert len(rows) == len(log) - lags * len(list(log.episode_slices()))
        assert (log.episode[rows - lags] == log.episode[rows]).all()


def test_features_grow_by_speed_yaw_rate_and_control_per_previous_step(log):
    rows = usable_rows(log, 2)
    base, two = features(log, rows, 0), features(log, rows, 2)
    assert two.shape == (len(rows), base.shape[1] + 2 * 5)
    np.testing.assert_array_equal(two[:, : base.shape[1]], base)
    np.testing.assert_array_equal(two[:, base.shape[1]], log.x[rows - 1, SPEED])
    # The lateral speed over the step t-1 -> t: its y displacement in the frame of t-1 over dt.
    lateral = relative_motion(log.pose[rows - 1], log.pose[rows])[:, 1] / DT
    np.testing.assert_allclose(two[:, base.shape[1] + 1], lateral, atol=1e-5)


def test_terrain_regressors_are_appended_from_the_start_pose(log):
    rows = usable_rows(log, 1)
    F = features(log, rows, 1, terrain=lambda pose: pose[:, :2] * 2.0)
    np.testing.assert_array_equal(F[:, :-2], features(log, rows, 1))
    np.testing.assert_allclose(F[:, -2:], 2.0 * log.pose[rows, :2])


def test_the_fitting_and_scoring_halves_share_no_episode(log):
    rows = usable_rows(log, 1)
    fit, score = episode_halves(log, rows, seed=3)
    assert (fit ^ score).all() and fit.any() and score.any()
    assert not set(log.episode[rows][fit]) & set(log.episode[rows][score])


def test_r_squared_is_one_for_the_truth_and_zero_for_the_mean():
    y = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_allclose(r_squared(y, y), [1.0, 1.0])
    np.testing.assert_allclose(r_squared(y, np.broadcast_to(y.mean(0), y.shape)), [0.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="same"):
        r_squared(y, y[:, :1])


def test_ridge_recovers_a_linear_map_and_stays_finite_on_collinear_regressors():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(400, 3))
    F = np.c_[F, F[:, 0] + 1e-9 * rng.normal(size=400)]  # two nearly identical regressors
    y = np.c_[F[:, :3] @ [0.5, -2.0, 1.0] + 3.0, F[:, 1]]
    predicted = fit_ridge(F[:200], y[:200]).predict(F[200:])
    assert np.isfinite(predicted).all()
    assert (r_squared(y[200:], predicted) > 0.9999).all()


def test_degree_2_features_fit_a_quadratic_and_clipping_bounds_what_leaves_the_data():
    rng = np.random.default_rng(2)
    F = rng.uniform(-1, 1, size=(300, 2))
    y = np.c_[F[:, 0] * F[:, 1] + F[:, 1] ** 2]
    assert polynomial(F, 2).shape == (300, 2 + 3)
    assert r_squared(y, fit_ridge(F, y).predict(F))[0] < 0.5
    model = fit_ridge(F, y, degree=2, clip=True)
    assert r_squared(y, model.predict(F))[0] > 0.999
    far = np.array([[10.0, 10.0]])
    np.testing.assert_allclose(model.predict(far), model.predict(F.max(axis=0, keepdims=True)))
    with pytest.raises(ValueError, match="degree"):
        polynomial(F, 3)


def test_logs_split_over_the_same_episode_ids_get_the_same_halves(log):
    rows = usable_rows(log, 1)
    first = log.episode[rows] == log.episode[rows].min()
    ids = np.unique(log.episode[rows])
    whole, fewer = episode_halves(log, rows, 5, ids)[0], episode_halves(log, rows[~first], 5, ids)[0]
    np.testing.assert_array_equal(whole[~first], fewer)


def test_history_explains_a_response_to_the_change_of_speed(log):
    """dx depends on v_{t-1} as well as v_t: one previous step explains it, the paper's state cannot."""
    row = probe_log(lagged_response(log, gain=2.0), lags=1)
    assert row["r2"]["1"]["dx"] > 0.99  # ridge shrinkage alone keeps it below 1
    assert row["r2"]["0"]["dx"] < row["r2"]["1"]["dx"] - 0.01
    assert set(row["r2"]["0"]) == set(COMPONENTS)


def test_summaries_are_medians_over_the_logs_and_pool_the_windows(log):
    # gain 2 makes the speed recursion unstable: those rollouts overflow and leave the pooled figures
    rows = [probe_log(lagged_response(log, gain), lags=1, horizon=32, short=8) for gain in (0.0, 0.3, 2.0)]
    summary = summarize(rows)
    values = [r["r2"]["0"]["dx"] for r in rows]
    assert summary["r2"]["0"]["dx"] == {
        "median": round(float(np.median(values)), 4),
        "min": round(min(values), 4),
        "max": round(max(values), 4),
    }
    rollout = summary["rollout"]
    pooled = np.concatenate([np.array(r["window_pose_mse"]["1"]["horizon"], dtype=float) for r in rows])
    assert rollout["windows"] == np.isfinite(pooled).sum() > 0
    assert rollout["diverged"]["1"] == np.isnan(pooled).sum() > 0
    assert rollout["horizon"]["1"] == pytest.approx(np.nanmean(pooled), abs=1e-4)
    assert set(rollout["horizon"]) == {"0", "1", ZERO_MOTION} and set(rollout["horizon_paired_vs_0"]) == {"1"}


def test_pose_errors_vanish_for_the_true_path(log):
    window = np.arange(10)[None] + np.arange(0, 40, 10)[:, None]
    poses = torch.from_numpy(log.pose[window])
    x_next = torch.from_numpy(log.x_next[window].astype(np.float64))
    torch.testing.assert_close(pose_errors(poses, x_next, compose(poses, x_next)), torch.zeros_like(poses))
    with pytest.raises(ValueError, match="predicted"):
        pose_errors(poses, x_next, poses[:, :-1])


def test_a_linear_rollout_steps_like_a_function_encoder(log):
    """Step 1 is the teacher-forced prediction; step 2 starts from the predicted roll, pitch, dyaw / dt and
    dx / dt, with the true x_t as the previous step."""
    rows = usable_rows(log, 1)
    model = fit_ridge(features(log, rows, 1), np.c_[log.x_next[rows, :3], log.x_next[rows, 3:] - 0.0])
    starts = rollout_starts(log, rows, 2, 1)
    errors = linear_rollout(model, log, starts, 2, 1)
    step1 = model.predict(features(log, starts, 1))
    step1[:, 3] += log.x[starts, 3]
    step1[:, 4] += log.x[starts, 4]
    pose1 = compose(torch.from_numpy(log.pose[starts]), torch.from_numpy(step1))
    x, u = log.x.astype(np.float64), log.u.astype(np.float64)
    v, w = step1[:, 0] / DT, step1[:, 5] / DT
    F2 = np.c_[step1[:, 3], step1[:, 4], w, v, u[starts + 1], v * w, v[:, None] * u[starts + 1]]
    F2 = np.c_[F2, x[starts, 7], step1[:, 1] / DT, x[starts, 6], u[starts]]
    step2 = model.predict(F2)
    step2[:, 3] += step1[:, 3]
    step2[:, 4] += step1[:, 4]
    predicted = torch.stack([pose1, compose(pose1, torch.from_numpy(step2))], 1)
    window = starts[:, None] + np.arange(2)
    want = pose_errors(
        torch.from_numpy(log.pose[window]), torch.from_numpy(log.x_next[window].astype(np.float64)), predicted
    )
    np.testing.assert_allclose(errors, want.numpy(), atol=1e-12)


def test_a_log_of_one_episode_is_refused_by_name(log):
    one = log.select(next(log.episode_slices()))
    with pytest.raises(ValueError, match="at least 2"):
        probe_log(one, lags=1)
    with pytest.raises(ValueError, match="lags"):
        probe_log(log, lags=-1)


def test_the_cli_writes_the_json_and_the_plot(tiny_library, tmp_path):
    data, _ = tiny_library
    out = tmp_path / "history"
    result = CliRunner().invoke(
        app, ["study", "history", "--data", str(data), "--out", str(out), "--lags", "1", "--horizon", "32"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "history.json").read_text())
    assert len(doc["rows"]) == len(Dataset.load(data).logs) and set(doc["summary"]["r2"]) == {"0", "1"}
    assert (out / "history.png").stat().st_size > 0
    bad = CliRunner().invoke(app, ["study", "history", "--data", str(tmp_path / "missing")])
    assert bad.exit_code == 2
