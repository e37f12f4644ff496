"""`vertiakd eval navigation` on the tiny library: one novel vehicle, one trial per mode in its seen and an
unseen world, a 4 m straight path, light MPPI."""

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from client.vehicle_client import path_start
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.config import DT
from vertiakd.experiments.navigation import (
    Mode,
    NavigationSettings,
    stream_rows,
    trial_plans,
)
from vertiakd.experiments.statistics import wilson_interval
from vertiakd.library import TrainedModels
from vertiakd.logs import read_log
from vertiakd.rls import RLS

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow

pytest.importorskip("mujoco")

VEHICLE = "0.9,0.7,1.0"  # not one of the tiny library's vehicles
LIGHT = ["--samples", "32", "--horizon", "10", "--threads", "1"]
RUN = ["--trials", "1", "--path", "straight", "--path-length", "4", "--nominal-speed", "0.5"]
RUN += ["--explore-s", "12", "--cautious", "300", *LIGHT]


def invoke(args: list[str]):
    threads = torch.get_num_threads()  # the command sets one thread; give the session its own back
    try:
        return CliRunner().invoke(app, ["eval", "navigation", *args])
    finally:
        torch.set_num_threads(threads)


def flat(output: str) -> str:
    """The output on one line, without the frame of rich's error panel."""
    return " ".join(output.replace("│", " ").split())


@pytest.fixture(scope="module")
def table(tiny_library, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_navigation")
    result = invoke(["--bundle", str(tiny_library[1]), "--vehicle", VEHICLE, *RUN, "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, json.loads((out / "results.json").read_text())


def _worlds(results):
    (vehicle,) = results["vehicles"]
    return vehicle["worlds"]


def test_writes_the_table_for_both_worlds_and_every_mode(table):
    out, results = table
    assert results["worlds"] == {
        "seen": {"world_id": "w1-low", "in_training": True},
        "unseen": {"world_id": "w2-mid", "in_training": False},
    }
    assert results["success"]["time_limit_s"] == pytest.approx(4 / 0.5)
    assert list(results["modes"]) == ["adapted", "fixed", "cautious-300"]
    assert results["modes"]["cautious-300"] == {
        "adapt": True,
        "uncertainty_weight": 300,
        "label": "Cautious (w 300)",
    }
    for role, world in _worlds(results).items():
        for mode in results["modes"]:
            m = world["modes"][mode]["metrics"]
            trials = [t for t in world["trials"] if t["mode"] == mode]
            assert m["trials"] == len(trials) == 1
            assert m["successes"] == sum(t["success"] for t in trials)
            assert m["success_rate"] == m["successes"] / m["trials"]
            assert m["success_rate_ci95"] == list(wilson_interval(m["successes"], m["trials"]))
            # Time and HD over the successful trials only; roll and pitch over all of them.
            if m["successes"]:
                assert m["time_s"]["mean"] == trials[0]["time_s"] and m["hausdorff_m"]["std"] == 0
            else:
                assert m["time_s"] is None and m["hausdorff_m"] is None
            assert m["roll_deg"]["mean"] == trials[0]["roll_deg"] >= 0
            assert m["ends"] == {trials[0]["end"]: 1}
            assert trials[0]["success"] == (trials[0]["end"] == "goal")
        assert world["role"] == role and world["exploration"]["transitions"] == 120
    for name in ("paths_nav-0_seen.png", "paths_nav-0_unseen.png", "study.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    for text in ("| Success rate ↑ |", "| HD ↓ |", "**Seen environment** (w1-low)", "(w2-mid)", "8.0 s"):
        assert text in report
    assert "| | Adapted prior | Fixed prior | Cautious (w 300) |" in report
    for world in _worlds(results).values():  # each success rate with its Wilson interval
        cells = []
        for mode in results["modes"]:
            m = world["modes"][mode]["metrics"]
            low, high = m["success_rate_ci95"]
            cells.append(f"{m['successes']}/1 [{low:.2f}, {high:.2f}]")
        assert f"| Success rate ↑ | {' | '.join(cells)} |" in report
    assert "| Cautious (w 300) | seen |" in report and "| Cautious (w 300) | unseen |" in report
    assert "[0.9, 0.7, 1]" in report and "one-step model error" in report
    assert "| both worlds |" in report and "McNemar p" in report


def test_every_trial_is_logged_in_the_log_format(table):
    out, results = table
    for world in _worlds(results).values():
        explored = read_log(out / world["exploration"]["log"])
        assert len(explored) == 120 and explored.meta.source == "client-exploration"
        for trial in world["trials"]:
            log = read_log(out / trial["log"])
            assert log.meta.source == "client-navigation" and log.meta.world_id == world["world_id"]
            mode = results["modes"][trial["mode"]]
            assert log.meta.extra["adapt"] == mode["adapt"]
            assert log.meta.extra["uncertainty_weight"] == mode["uncertainty_weight"]
            # Lockstep: one unbroken episode of consecutive steps, one control step per transition (but
            # the run's last), the end of the run in the metadata.
            assert log.meta.episode_end == {"0": trial["end"]} and not log.episode.any()
            np.testing.assert_allclose(np.diff(log.t), DT, atol=1e-5)
            assert (
                trial["summary"]["control"]["steps"] <= len(log) <= trial["summary"]["control"]["steps"] + 1
            )


def test_adapted_and_fixed_trials_are_paired(table):
    out, results = table
    for world in _worlds(results).values():
        adapted, fixed = (next(t for t in world["trials"] if t["mode"] == m) for m in ("adapted", "fixed"))
        assert adapted["start"] == fixed["start"] and adapted["mppi_seed"] == fixed["mppi_seed"]
        assert adapted["start_pose"] == fixed["start_pose"]
        # The vehicle starts where it was put (it settles, then one braked step).
        assert math.dist(adapted["start_pose"][:2], adapted["start"][:2]) < 0.1
        # Same start, MPPI seed and alpha: both drive the same until RLS first changes alpha.
        a, f = read_log(out / adapted["log"]), read_log(out / fixed["log"])
        same = min(len(a), len(f), results["rls"]["buffer"])
        np.testing.assert_array_equal(a.pose[:same], f.pose[:same])
        np.testing.assert_array_equal(a.u[:same], f.u[:same])
        assert fixed["summary"]["rls"]["updates"] == 0
        assert fixed["summary"]["rls"]["alpha"] == [round(v, 6) for v in world["prior"]["alpha_prior"]]


def test_study_is_the_rls_alpha_against_the_fixed_prior_on_the_same_stream(table, tiny_library):
    out, results = table
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    cfg = models.preset
    for world in _worlds(results).values():
        study = world["study"]
        adapted = next(t for t in world["trials"] if t["mode"] == "adapted")
        log = read_log(out / adapted["log"])
        assert study["transitions"] == len(log) == sum(b["transitions"] for b in study["bins"])
        for series in ("fixed", "adapted", "hindsight"):
            binned = sum(b["transitions"] * b[f"{series}_m"] for b in study["bins"] if b["transitions"])
            assert binned / study["transitions"] == pytest.approx(study["mean_m"][series])
        # The fixed trial tracked the prior's error online; the batch recomputation agrees with it.
        assert study["recompute_max_abs_m"] < 1e-4
        # Replaying RLS from the prior over the logged stream gives the study's error of the RLS alpha
        # at each moment and the alpha the adapted trial ended with.
        rows = stream_rows(models, log)
        prior = np.asarray(world["prior"]["alpha_prior"])
        rls = RLS.from_config(prior, cfg.rls)
        before = []
        for G, y in zip(rows.G.double().numpy(), rows.y.double().numpy(), strict=True):
            before.append(np.linalg.norm((G @ rls.alpha - y)[:3]))
            rls.observe(G, y)
        assert np.mean(before) == pytest.approx(study["mean_m"]["adapted"], rel=1e-3)
        assert np.mean(rows.position_errors(torch.from_numpy(prior))) == pytest.approx(
            study["mean_m"]["fixed"]
        )
        np.testing.assert_allclose(rls.alpha, adapted["summary"]["rls"]["alpha"], rtol=1e-3, atol=1e-4)
        assert rls.updates == adapted["summary"]["rls"]["updates"] >= 1
        assert len(study["hindsight_alpha"]) == models.basis.n_basis
        early, late = study["first_bin_m"], study["after_first_bin_m"]
        if late["adapted"] is not None:
            assert study["adapted_error_falls"] == (late["adapted"] < early["adapted"])


def test_trial_starts_are_seeded_perturbations_of_the_path_start(tmp_path):
    settings = NavigationSettings(trials=4, seed=3)
    path = settings.reference()
    # A named path is centred on the map: the world origin, where the start clearing is.
    ends = path.waypoints.numpy()
    np.testing.assert_allclose((ends.min(0) + ends.max(0)) / 2, 0, atol=1e-5)
    plans = trial_plans(path, settings)
    assert plans == trial_plans(path, settings) and len({p.start for p in plans}) == 4
    x, y, yaw = path_start(path)
    for p in plans:
        assert abs(p.start[2] - yaw) <= settings.start_yaw_rad
        assert math.dist(p.start[:2], (x, y)) <= settings.start_offset_m + 1e-9
    assert trial_plans(path, NavigationSettings(trials=4, seed=4))[0] != plans[0]
    # A waypoint file is taken in world coordinates, as it is.
    (tmp_path / "path.csv").write_text("x,y\n2,1\n5,1\n5,4\n")
    from_file = NavigationSettings(path=str(tmp_path / "path.csv")).reference()
    assert from_file.waypoints.tolist() == [[2, 1], [5, 1], [5, 4]]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--vehicle", "0.6,0.75"], "--vehicle"),
        (["--vehicle", "0.6,0.75"], "3 comma-separated numbers"),
        (["--vehicle", VEHICLE, "--world", "1-low"], "--world"),
        (["--vehicle", VEHICLE, "--world", "1-low"], "SEED:DIFFICULTY"),
        (["--vehicle", VEHICLE, "--unseen-world", "2:steep"], "--unseen-world"),
        (["--vehicle", VEHICLE, "--trials", "0"], "--trials"),
        (["--vehicle", VEHICLE, "--unseen-world", "1:low"], "one of the bundle's training worlds"),
        (["--vehicle", "9,0.7,1.0"], "simulator supports: mass_scale=9 outside"),
        (["--vehicle", VEHICLE, "--path", "zigzag"], "path 'zigzag' is neither a named path"),
        (["--vehicle", VEHICLE, "--path-length", "40"], "path: the reference path leaves world w1-low's"),
    ],
)
def test_bad_input_is_refused_naming_the_problem(tiny_library, tmp_path, args, expected):
    result = invoke(["--bundle", str(tiny_library[1]), *args, "--out", str(tmp_path)])
    assert result.exit_code == 2 and expected in flat(result.output), result.output
    assert not (tmp_path / "results.json").exists()


def test_cautious_trials_pay_for_the_predicted_variance(table):
    out, results = table
    for world in _worlds(results).values():
        cautious, adapted = (
            next(t for t in world["trials"] if t["mode"] == m) for m in ("cautious-300", "adapted")
        )
        assert cautious["start_pose"] == adapted["start_pose"] and cautious["summary"]["rls"]["updates"] >= 1
        # Same start, seed and alpha until RLS's first update, but a cost that charges the variance: the
        # commands differ already (the first logged one is the settling brake of both).
        c, a = read_log(out / cautious["log"]), read_log(out / adapted["log"])
        same = min(len(c), len(a), results["rls"]["buffer"])
        np.testing.assert_array_equal(c.u[0], a.u[0])
        assert not np.array_equal(c.u[:same], a.u[:same])


def test_modes_follow_the_cautious_weights():
    settings = NavigationSettings(cautious=(30.0, 300.0))
    modes = settings.modes()
    assert list(modes) == ["adapted", "fixed", "cautious-30", "cautious-300"]
    assert modes["cautious-30"] == Mode(adapt=True, uncertainty_weight=30.0)
    path = settings.reference()
    nav = settings.navigation(path, 1, modes["cautious-300"])
    assert nav.cautious and nav.cost.uncertainty_weight == 300.0
    plain = settings.navigation(path, 1, modes["fixed"])
    assert not plain.cautious
    with pytest.raises(ValueError, match="every cautious weight > 0"):
        NavigationSettings(cautious=(0.0,))
    with pytest.raises(ValueError, match="distinct cautious weights"):
        NavigationSettings(cautious=(5.0, 5.0))


def test_settings_name_the_bad_field():
    with pytest.raises(ValueError, match="trials"):
        NavigationSettings(trials=0)
    with pytest.raises(ValueError, match="nominal_speed_mps"):
        NavigationSettings(nominal_speed_mps=0.0)
