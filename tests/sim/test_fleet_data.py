"""``vertiakd train`` collects the preset's fleet when its data folder is empty: with the preset's
collect section as given, ``--set`` overrides included."""

from __future__ import annotations

import pytest
from rich.console import Console

from vertiakd.cli.train_cmd import ensure_fleet_data
from vertiakd.config import preset, with_overrides
from vertiakd.dataset import Dataset

pytest.importorskip("mujoco")


@pytest.mark.slow
def test_the_fleet_is_collected_with_the_collect_overrides(tmp_path):
    cfg = with_overrides(
        preset("quick"),
        [
            "collect.minutes=0.1",
            "collect.fleet_size=2",
            'collect.worlds=["1:low"]',
            "collect.episode_seconds=3",
        ],
    )
    assert ensure_fleet_data(cfg, tmp_path / "data", 2, Console(quiet=True)) is not None
    dataset = Dataset.load(tmp_path / "data")
    assert [log.meta.world_id for log in dataset.logs] == ["w1-low", "w1-low"]
    for log in dataset.logs:
        assert len(log) <= 60  # 0.1 min at 10 Hz, not the preset's 3 minutes
        assert max(log.t) < 3.0 + 1e-6  # episodes of at most 3 s
    assert ensure_fleet_data(cfg, tmp_path / "data", 2, Console(quiet=True)) is None  # kept
