import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.collect import collect
from sim.terrain import WorldSpec, generate
from sim.vehicle import default_config
from vertiakd.cli import app
from vertiakd.config import VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.experiments.heterogeneity import heterogeneity_study, study_vehicles, terrain_regressors
from vertiakd.experiments.history import episode_halves, usable_rows

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow

TINY_WORLD = WorldSpec(seed=0, difficulty="flat", size_m=16.0)
LIGHT = VehicleConfig.parse("0.5,0.75,1.2")
HEAVY = VehicleConfig.parse("2.0,0.75,1.2")
CLI_ARGS = [
    *("study", "heterogeneity", "--vehicle", "2.0,0.75,1.2", "--novel", "0.5,0.75,1.2"),
    *("--world", "0:flat", "--minutes", "1.2", "--episode-seconds", "5", "--lags", "1", "--workers", "1"),
]


@pytest.fixture(scope="module")
def doc():
    """A light and a heavy vehicle and the light one's twin, one simulated minute each."""
    return heterogeneity_study([LIGHT, HEAVY], [TINY_WORLD], 1.0, seed=0, novel=[LIGHT], episode_seconds=10.0)


def ratio(doc, steps, model, data):
    ids = [v["id"] for v in doc["vehicles"]]
    return doc["ratio"][steps][ids.index(model)][ids.index(data)]


def test_every_vehicle_drives_the_same_commands_and_splits_the_same_episodes(tmp_path):
    manifest = collect(
        [("a", LIGHT), ("b", HEAVY)],
        [TINY_WORLD],
        tmp_path,
        minutes=0.2,
        episode_seconds=3.0,
        workers=1,
        show_progress=False,
        shared_commands=True,
    )
    logs = Dataset.load(tmp_path).logs
    assert len({e.seed for e in manifest.logs}) == 1
    for a, b in zip(*(log.episode_slices() for log in logs), strict=False):
        np.testing.assert_array_equal(logs[0].u[a][:5], logs[1].u[b][:5])  # the edge guard acts later
    ids = np.arange(max(len(log.meta.episode_end) for log in logs))
    fit_ids = [
        set(log.episode[rows][episode_halves(log, rows, 0, ids)[0]])
        for log in logs
        for rows in [usable_rows(log, 1)]
    ]
    assert fit_ids[0] == fit_ids[1] and fit_ids[0]


def test_the_diagonal_is_one_and_the_vehicles_are_listed(doc):
    assert [(v["config"], v["role"]) for v in doc["vehicles"]] == [
        ("[0.5, 0.75, 1.2]", "novel"),
        ("[2, 0.75, 1.2]", "training"),
        ("[0.5005, 0.75, 1.2]", "twin"),
    ]
    for steps in ("1", "16"):
        assert np.diag(doc["ratio"][steps]).tolist() == [1.0] * 3
        assert np.array(doc["error_m"][steps]).shape == (3, 3)
    assert set(doc["one_step_r2"]) == {"dx", "dy", "dz", "droll", "dpitch", "dyaw"}
    assert doc["simulator"] and doc["worlds"] == [TINY_WORLD.world_id]


def test_a_vehicle_s_own_model_beats_a_four_times_heavier_one_s(doc):
    assert ratio(doc, "16", "veh-1", "veh-0") > 1.1
    assert ratio(doc, "16", "veh-0", "veh-1") > 1.1


def test_the_twin_is_the_noise_floor(doc):
    assert 0.85 < ratio(doc, "16", "veh-0-twin", "veh-0") < 1.15
    assert 0.85 < ratio(doc, "16", "veh-0", "veh-0-twin") < 1.15
    (target,) = doc["targets"]
    assert target["nearest"]["vehicle"] == "veh-1" and target["twin"] == "veh-0-twin"
    assert target["nearest_ratio"]["value"] == ratio(doc, "16", "veh-1", "veh-0")
    assert target["nearest_ratio"]["pass"] == (target["nearest_ratio"]["value"] >= 1.3)
    assert target["twin_ratio"]["pass"] == (target["twin_ratio"]["value"] <= 1.05)


def test_bad_inputs_are_refused_by_name():
    with pytest.raises(ValueError, match="no vehicles"):
        study_vehicles([])
    with pytest.raises(ValueError, match="given twice"):
        study_vehicles([LIGHT, LIGHT])
    with pytest.raises(ValueError, match="training vehicle"):
        study_vehicles([LIGHT], novel=[LIGHT])
    with pytest.raises(ValueError, match="at least two"):
        study_vehicles([LIGHT])
    with pytest.raises(ValueError, match="given twice"):
        heterogeneity_study([LIGHT, HEAVY], [TINY_WORLD, TINY_WORLD], 1.0, seed=0)
    with pytest.raises(ValueError, match="no window"):
        heterogeneity_study([LIGHT, HEAVY], [TINY_WORLD], 1.0, seed=0, episode_seconds=1.0)
    runner = CliRunner()
    for args, message in (
        (["--fleet", "huge"], "unknown preset"),
        ([], "training vehicle"),
        (["--vehicle", "1,2"], "3 comma-separated"),
    ):
        result = runner.invoke(app, ["study", "heterogeneity", *args])
        assert result.exit_code == 2 and message in result.output, result.output


def test_the_cli_writes_the_same_json_for_the_same_seed_and_a_report(tmp_path):
    docs = []
    for run in ("a", "b"):
        out = tmp_path / run
        result = CliRunner().invoke(app, [*CLI_ARGS, "--out", str(out)])
        assert result.exit_code == 0, result.output
        docs.append(json.loads((out / "heterogeneity.json").read_text()))
        docs[-1].pop("wall_s")
    assert docs[0] == docs[1]
    report = (out / "report.md").read_text()
    assert "[0.5, 0.75, 1.2]" in report and ("PASS" in report or "FAIL" in report)
    assert (out / "heterogeneity.png").stat().st_size > 0


def test_the_twin_s_trajectories_part_far_less_than_a_heavier_vehicle_s(doc):
    (target,) = doc["targets"]
    apart = target["separation"]
    assert apart["nearest"]["yaw_rate"] > 10 * apart["twin"]["yaw_rate"]
    assert apart["nearest"]["speed"] > 10 * apart["twin"]["speed"]
    matrix = np.array(doc["separation"]["yaw_rate"])
    np.testing.assert_array_equal(matrix, matrix.T)
    assert np.diag(matrix).tolist() == [0.0] * 3 and (np.array(doc["separation"]["episodes"]) >= 0).all()


def test_terrain_regressors_turn_with_the_vehicle():
    world = generate(WorldSpec(seed=3, difficulty="mid", size_m=16.0))
    params = default_config()
    regressors = terrain_regressors(world.wheel_surface(params.wheel_radius, params.friction_blur_m), params)
    pose = np.array([[1.0, -2.0, 0.0, 0.0, 0.0, 0.3], [1.0, -2.0, 0.0, 0.0, 0.0, 0.3 + np.pi]])
    forward, backward = regressors(pose)
    friction = [c.friction for c in world.spec.classes]
    assert min(friction) - 1e-9 <= forward[:4].min() and forward[:4].max() <= max(friction) + 1e-9
    # Turned around on the spot: front-left is where rear-right was, and the differences change sign.
    np.testing.assert_allclose(backward[:4], forward[[3, 2, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(backward[5:], -forward[5:], atol=1e-12)
