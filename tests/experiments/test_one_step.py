"""`vertiakd study one-step` on the tiny library: a tiny Table I run (one novel vehicle, one short world,
16-step windows, as tests/experiments/test_prediction.py sets it up), then the MLP on its data."""

import json
from dataclasses import replace

import pytest
import torch
from typer.testing import CliRunner

from sim.terrain import WorldSpec
from tests.tiny import tiny_preset
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.config import VehicleConfig
from vertiakd.experiments.one_step import (
    OneStepSettings,
    one_step_study,
    render_report,
    train_one_step,
    validation_split,
    window_errors,
    zero_increment,
)
from vertiakd.experiments.prediction import PredictionSettings, prepare_vehicle, run_prediction
from vertiakd.fe_training import prediction_errors
from vertiakd.function_encoder import combine, increment_targets
from vertiakd.prior import PriorEngine

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow

NOVEL = VehicleConfig.parse("2.4,0.7,1.0")
SETTINGS = PredictionSettings.from_preset(
    tiny_preset(),
    horizon=16,
    adapt_minutes=0.4,
    scratch_trajectories=12,
    heldout_windows=6,
    scratch_steps=2,
    minutes=3.0,
    episode_seconds=20.0,
    path_windows=2,
)
FAST = OneStepSettings(steps=60, eval_every=20, patience=3)


@pytest.fixture(scope="module")
def threads():
    # One torch thread, as the commands run: two contending threads make these small batches crawl.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def table(tiny_library, tmp_path_factory, threads):
    """(bundle dir, novel data dir, results.json) of a tiny Table I run."""
    _, bundle_dir = tiny_library
    out = tmp_path_factory.mktemp("table1")
    run_prediction(bundle_dir, [NOVEL], out, SETTINGS, [WorldSpec.parse("1:low")])
    return bundle_dir, out / "novel" / "novel-0", out / "results.json"


@pytest.fixture(scope="module")
def prepared(table):
    bundle_dir, data, _ = table
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    prep = prepare_vehicle(engine, "novel-0", NOVEL, data, SETTINGS)
    return engine, prep, prep.rows.segments(prep.split.eval_starts, SETTINGS.horizon)


@pytest.fixture(scope="module")
def study(table):
    bundle_dir, data, results = table
    return one_step_study(bundle_dir, data, train=FAST, table1=results)


class Teacher:
    """An increment model that replays the true increments of the windows, step after step."""

    def __init__(self, windows):
        self.y, self.t = increment_targets(windows.x, windows.x_next), 0

    def __call__(self, x, u, elev, sem):
        y = self.y[:, self.t]
        self.t += 1
        return y


def test_true_increments_roll_out_to_zero_pose_error(prepared):
    _, prep, windows = prepared
    errors = window_errors(Teacher(windows), windows, prep.terrain_fn, SETTINGS.horizon)
    assert errors.pose_sq.shape == (len(windows), SETTINGS.horizon, 6)
    assert errors.pose_sq.max() < 1e-9
    assert errors.step_sq.max() < 1e-9
    assert errors.summary()["forward_travel_ratio"] == pytest.approx(1.0)
    # No motion at all is far from zero error: the windows do move.
    assert window_errors(zero_increment, windows, prep.terrain_fn).pose_sq.mean() > 1e-3


def test_the_rollout_steps_an_increment_model_as_the_function_encoder_steps_its_basis(prepared):
    engine, prep, windows = prepared
    basis, alpha = engine.models.basis, engine.models.fleet_alpha

    def fleet(x, u, elev, sem):
        return combine(basis(x, u, elev, sem), alpha)

    ours = window_errors(fleet, windows, prep.terrain_fn, SETTINGS.horizon)
    theirs = prediction_errors(basis, alpha, windows, prep.terrain_fn, SETTINGS.horizon)
    for a, b in (
        (ours.pose_sq, theirs.pose_sq),
        (ours.step_sq, theirs.step_sq),
        (ours.travel, theirs.travel),
    ):
        assert a == pytest.approx(b, rel=1e-4, abs=1e-9)


def test_training_lowers_the_one_step_loss_and_a_seed_fixes_the_result(prepared):
    _, prep, _ = prepared
    trajectories = prep.rows.segments(prep.split.scratch_starts, SETTINGS.horizon)
    fit_idx, val_idx = validation_split(len(trajectories), 0.1, 0)
    assert set(fit_idx).isdisjoint(val_idx) and len(fit_idx) + len(val_idx) == len(trajectories)
    assert len(val_idx) >= 1
    fit, val = (trajectories.select(torch.from_numpy(i)) for i in (fit_idx, val_idx))
    first = train_one_step(fit, val, FAST)
    assert first.best_val_loss < first.initial_val_loss
    train_losses = [h["train_loss"] for h in first.history]
    assert train_losses[-1] < train_losses[0]
    again = train_one_step(fit, val, FAST)
    other = train_one_step(fit, val, replace(FAST, seed=1))
    for name, value in first.model.state_dict().items():
        assert torch.equal(value, again.model.state_dict()[name]), name
    assert again.history == first.history
    assert any(not torch.equal(v, other.model.state_dict()[k]) for k, v in first.model.state_dict().items())


def test_rollout_fine_tuning_keeps_the_best_validated_weights(prepared):
    _, prep, _ = prepared
    trajectories = prep.rows.segments(prep.split.scratch_starts, SETTINGS.horizon)
    fit, val = trajectories.select(slice(0, 10)), trajectories.select(slice(10, None))
    result = train_one_step(
        fit, val, replace(FAST, steps=20, finetune_steps=4, finetune_horizon=4, eval_every=2), prep.terrain_fn
    )
    ft = result.finetune
    assert ft["horizon"] == 4 and 1 <= ft["stopped_at"] <= 4
    assert ft["best_val_loss"] <= ft["initial_val_loss"]
    assert {h["phase"] for h in result.history} == {0, 1}
    with pytest.raises(ValueError, match="terrain function"):
        train_one_step(fit, val, replace(FAST, finetune_steps=1))


def test_the_study_sits_beside_table1_on_the_same_windows(study, table):
    _, _, results_path = table
    results = json.loads(results_path.read_text())
    (vehicle,) = results["vehicles"]
    check = study["table1"]["same_windows"]
    assert check["same"] and check["zero_motion_max_relative_difference"] < 1e-6
    assert check["windows"] == {"table1": SETTINGS.heldout_windows, "here": SETTINGS.heldout_windows}
    rows = study["table1"]["rows"]
    best = vehicle["acceptance"]["c"]["best_retained_descriptor"]
    assert rows["best_retained"]["key"] == f"descriptor{best}"
    for name, key in (("vertiakd/c/trajectories", "vertiakd/c/trajectories"), ("scratch", "scratch")):
        assert rows[name]["pose_mse"] == vehicle["models"][key]["errors"]["pose"]["mse"]
        assert "mlp_minus_this" in rows[name]
    mlp = study["models"]["mlp"]
    assert mlp["errors"]["windows"] == SETTINGS.heldout_windows
    assert len(mlp["errors"]["pose"]["step_mse"]) == SETTINGS.horizon
    assert set(mlp["pose_mse_first"]) == {"4", "8"} and len(mlp["one_step_r2"]) == 6
    assert study["split"]["scratch_trajectories"] == SETTINGS.scratch_trajectories
    assert study["split"]["validation_trajectories"] == 1 and study["data"]["config"] == NOVEL.label()
    report = render_report(study)
    assert "the same 6 held-out windows" in report and "From Scratch" in report
    assert "One-step MLP" in report


def test_windows_of_another_split_are_flagged(study, table):
    bundle_dir, data, results_path = table
    results = json.loads(results_path.read_text())
    results["settings"]["seed"] = 1  # the run here splits with seed 1; Table I's windows came from seed 0
    doc = one_step_study(bundle_dir, data, train=replace(FAST, steps=2), table1=results)
    check = doc["table1"]["same_windows"]
    assert not check["same"] and not check["evaluation_episodes_equal"]
    assert all("mlp_minus_this" not in row for row in doc["table1"]["rows"].values())
    assert "NOT the same held-out windows" in render_report(doc)


def test_cli_writes_the_study_and_refuses_bad_input(table, tmp_path, threads):
    bundle_dir, data, results = table
    runner = CliRunner()
    out = tmp_path / "study"
    args = ["study", "one-step", "--bundle", str(bundle_dir), "--data", str(data), "--out", str(out)]
    res = runner.invoke(app, [*args, "--table1", str(results), "--steps", "20", "--seed", "3"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "one_step.json").read_text())
    assert doc["one_step"]["seed"] == 3 and doc["one_step"]["steps"] == 20
    assert doc["table1"]["same_windows"]["same"]
    assert "| **One-step MLP** |" in (out / "report.md").read_text()
    assert "held-out windows are Table I's" in " ".join(res.output.split())

    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(
        app, ["study", "one-step", "--bundle", str(bundle_dir), "--data", str(empty), "--out", str(out)]
    )
    assert res.exit_code == 2 and "is not a dataset" in " ".join(res.output.split()), res.output
    with pytest.raises(ValueError, match="is not a dataset"):
        one_step_study(bundle_dir, empty)
    bogus = tmp_path / "results.json"
    bogus.write_text("{}")
    res = runner.invoke(app, [*args, "--table1", str(bogus)])
    assert res.exit_code == 2 and "not a Table I results.json" in " ".join(res.output.split()), res.output


def test_the_training_fleet_is_not_a_novel_vehicle_folder(tiny_library):
    data, bundle_dir = tiny_library
    with pytest.raises(ValueError, match="holds 3 vehicles"):
        one_step_study(bundle_dir, data)
