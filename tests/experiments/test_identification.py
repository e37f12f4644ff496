import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.tiny import TINY_VEHICLES
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.dataset import Dataset
from vertiakd.experiments.identification import (
    descriptor_owners,
    effective_number,
    sample_trajectories,
    self_identification,
    summarize,
)
from vertiakd.prior import PriorEngine


def test_effective_number_is_one_for_a_single_descriptor_and_k_for_equal_weights():
    assert effective_number(np.array([0.0, 1.0, 0.0])) == pytest.approx(1.0)
    assert effective_number(np.full(8, 1 / 8)) == pytest.approx(8.0)
    assert effective_number(np.array([0.5, 0.25, 0.25])) == pytest.approx(1 / 0.375)
    for bad in (np.array([]), np.array([0.7, 0.7]), np.array([1.5, -0.5]), np.ones((2, 2)) / 4):
        with pytest.raises(ValueError, match="weights"):
            effective_number(bad)


def test_a_descriptor_belongs_to_the_vehicle_holding_most_of_its_windows():
    composition = [
        {"descriptor": 0, "vehicles": {"a": 3, "b": 10}},
        {"descriptor": 1, "vehicles": {"a": 7}},
    ]
    assert descriptor_owners(composition) == {0: "b", 1: "a"}


def test_sampled_trajectories_are_distinct_and_each_inside_one_episode(tiny_library):
    logs = Dataset.load(tiny_library[0]).logs[:1]
    picked = sample_trajectories(logs, 3, 64, np.random.default_rng(0))
    assert sum(len(log) for log in picked) == 3 * 64
    for log in picked:
        for s in log.episode_slices():
            assert s.stop - s.start == 64 and np.all(np.diff(log.t[s]) > 0)
    with pytest.raises(ValueError, match="fewer than"):
        sample_trajectories(logs, 10_000, 64, np.random.default_rng(0))


@pytest.mark.slow
def test_each_training_vehicle_gets_a_row_per_subset_and_mode_with_consistent_figures(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    rows = self_identification(engine, Dataset.load(data).logs, trajectories=2, seed=0)
    k = engine.models.descriptors.k
    assert len(rows) == len(TINY_VEHICLES) * 2 * 2
    for r in rows:
        assert sorted(r["ranked"]) == list(range(k)) and r["swd"] == sorted(r["swd"])
        assert 1 <= r["effective_descriptors"] <= k + 1e-9 and 1 <= r["retained"] <= k
        assert 0 <= r["own_weight"] <= 1 + 1e-9
        if r["own"]:
            assert (
                r["own_rank"]
                == r["ranked"].index(r["own"][0]) + 1
                == min(r["ranked"].index(d) for d in r["own"]) + 1
            )
        else:
            assert r["own_rank"] is None and r["own_weight"] == 0
    summary = summarize(rows)
    assert set(summary) == {"all logs/c", "all logs/u", "2 trajectories/c", "2 trajectories/u"}
    assert all(v["vehicles"] == len(TINY_VEHICLES) for v in summary.values())
    assert rows == self_identification(engine, Dataset.load(data).logs, trajectories=2, seed=0)


def test_logs_of_no_training_vehicle_are_refused(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    log = Dataset.load(data).logs[0]
    renamed = replace(log, meta=log.meta.model_copy(update={"vehicle_id": "someone-else"}))
    with pytest.raises(ValueError, match="training fleet"):
        self_identification(engine, [renamed])


@pytest.mark.slow
def test_the_command_writes_the_rows_and_says_it_studied_the_training_data(tiny_library, tmp_path):
    data, bundle_dir = tiny_library
    args = ["study", "identification", "--bundle", str(bundle_dir), "--data", str(data)]
    result = CliRunner().invoke(app, [*args, "--trajectories", "2", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "identification.json").read_text())
    assert doc["training_data"] is True and doc["bundle"] == Bundle.open(bundle_dir).version
    assert len(doc["rows"]) == len(TINY_VEHICLES) * 4 and "own descriptor first" in result.output
    missing = CliRunner().invoke(app, [*args[:4], "--data", str(tmp_path / "none"), "--out", str(tmp_path)])
    assert missing.exit_code == 2
