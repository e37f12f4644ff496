"""``vertiakd study probe``: does the mobility embedding carry the vehicle?"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from sim.collect import collect
from sim.terrain import WorldSpec
from tests.tiny import TINY_VEHICLES
from vertiakd.cli import app
from vertiakd.experiments.probe import leave_one_out, window_statistics
from vertiakd.windows import WindowDataset


def labels(vehicles: int, worlds: int, per: int) -> tuple[np.ndarray, np.ndarray]:
    grid = np.indices((vehicles, worlds, per)).reshape(3, -1)
    return grid[0], grid[1]


def test_a_feature_that_names_the_vehicle_is_found_in_every_unseen_world():
    vehicle, world = labels(3, 3, 40)
    rng = np.random.default_rng(0)
    # The vehicle shifts one feature, the world another (which the probe must not need).
    features = rng.normal(size=(len(vehicle), 4)) * 0.1
    features[:, 0] += vehicle
    features[:, 1] += 5 * world
    rows = leave_one_out(features, vehicle, world)
    assert [r["held_out"] for r in rows] == [0, 1, 2] and all(r["windows"] == 120 for r in rows)
    assert all(r["accuracy"] == 1.0 and r["chance"] == pytest.approx(1 / 3) for r in rows)
    # And the world from the feature it shifts, trained on the other vehicles.
    assert all(r["accuracy"] == 1.0 for r in leave_one_out(features, world, vehicle))
    assert np.mean([r["accuracy"] for r in leave_one_out(features[:, 2:], world, vehicle)]) < 0.5


def test_features_without_the_vehicle_score_near_chance():
    vehicle, world = labels(3, 3, 200)
    features = np.random.default_rng(1).normal(size=(len(vehicle), 4))
    accuracy = np.mean([r["accuracy"] for r in leave_one_out(features, vehicle, world)])
    assert abs(accuracy - 1 / 3) < 0.08


def test_bad_probe_inputs_are_refused():
    vehicle, world = labels(2, 2, 5)
    with pytest.raises(ValueError, match=r"features must be \(M, F\)"):
        leave_one_out(np.zeros(len(vehicle)), vehicle, world)
    with pytest.raises(ValueError, match="at least two vehicles and two worlds"):
        leave_one_out(np.zeros((len(vehicle), 2)), vehicle, np.zeros_like(world))


def test_window_statistics_are_each_windows_mean_and_std():
    tokens = torch.arange(10 * 16, dtype=torch.float32).reshape(10, 16) ** 1.5
    data = WindowDataset(
        tokens=tokens,
        terrain=torch.zeros(10, 2),
        episode=np.zeros(10, dtype=np.int64),
        starts=np.array([0, 3, 6]),
        config=None,
        vehicle=np.zeros(3, dtype=np.int64),
        world=np.zeros(3, dtype=np.int64),
        window=4,
    )
    stats = window_statistics(data)
    window = tokens[3:7].double().numpy()
    assert stats.shape == (3, 32)
    np.testing.assert_allclose(stats[1], np.concatenate([window.mean(0), window.std(0, ddof=1)]))


@pytest.mark.slow
def test_the_command_probes_a_library_on_two_worlds(tiny_library, tmp_path):
    data = tmp_path / "data"
    worlds = [WorldSpec.parse("1:low"), WorldSpec.parse("2:mid")]
    collect(list(TINY_VEHICLES[:2]), worlds, data, minutes=0.6, seed=0, workers=1, show_progress=False)
    args = ["study", "probe", "--bundle", str(tiny_library[1]), "--data", str(data), "--out", str(tmp_path)]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "probe.json").read_text())
    assert doc["vehicles"] == ["tiny-a", "tiny-b"] and doc["worlds"] == ["w1-low", "w2-mid"]
    assert doc["training_data"] is False and doc["embedding_dim"] == 32
    for key, held_out in (("scores", doc["worlds"]), ("world_scores", doc["vehicles"])):
        for rows in doc[key].values():
            assert [r["held_out"] for r in rows] == held_out
            assert all(0 <= r["accuracy"] <= 1 and 0.5 <= r["chance"] <= 1 for r in rows)
    report = (tmp_path / "report.md").read_text()
    assert f"| mean | | {doc['mean_chance']:.3f} | {doc['mean_accuracy']['embedding']:.3f} |" in report
    assert "| held-out vehicle | windows |" in report and "| tiny-b |" in report
    assert (tmp_path / "probe.png").read_bytes()[:4] == b"\x89PNG"
    result = CliRunner().invoke(app, [*args, "--vehicle", "tiny-z"], env={"COLUMNS": "200"})
    assert result.exit_code == 2
    assert "no log of vehicle(s) tiny-z; the data has tiny-a, tiny-b" in result.output
