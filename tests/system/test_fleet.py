"""`vertiakd fleet` on the tiny library: a router, a two-worker server and two vehicles with their clients
as processes on loopback, every prior recorded, and no process left behind."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from tests.system.test_demo import started_pids, survivors
from vertiakd.experiments.processes import VERTIAKD

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

ENV = {**os.environ, "COLUMNS": "200", "PYTHONUNBUFFERED": "1"}
SHORT = ["--explore-s", "8", "--path", "straight", "--path-length", "5", "--time-limit", "10"]
SHORT += ["--samples", "32", "--horizon", "15"]


@pytest.mark.system
@pytest.mark.slow
def test_fleet_runs_vehicles_through_one_router_on_a_multi_worker_server(
    tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    out = tmp_path / "fleet"
    command = [*VERTIAKD, "fleet", "--bundle", str(tiny_library[1]), "--out", str(out), *SHORT]
    command += ["--vehicle", "0.9,0.8,1.1", "--vehicle", "1.6,0.6,0.7", "--world", "3:low", "--workers", "2"]
    done = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)
    assert survivors(started_pids(done.stdout)) == []
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((out / "fleet.json").read_text())
    assert summary["settings"]["workers"] == 2 and summary["settings"]["registry"] == "sqlite"
    rows = {r["vehicle_id"]: r for r in summary["vehicles"]}
    assert set(rows) == {"vehicle-1", "vehicle-2"}
    for vid, row in rows.items():
        assert row["prior_source"] == "server" and row["priors_in_registry"] == 1, row
        assert row["exit"] is not None and row["end"] in {"goal", "time_limit", "rollover", "stuck"}, row
        assert 0 < row["commands_per_s"] <= 10.5, row  # one command per state at most, 10 states per s
        assert (out / vid / "run.npz").is_file() and (out / f"{vid}.sim.log").is_file()
    assert rows["vehicle-2"]["config"] == [1.6, 0.6, 0.7]
    assert re.search(r"fleet server at http://127\.0\.0\.1:\d+ with 2 workers", done.stdout)


def test_fleet_refuses_bad_settings_before_starting_anything(tmp_path: Path) -> None:
    done = subprocess.run(
        [*VERTIAKD, "fleet", "--out", str(tmp_path), "--world", "nowhere", "--explore-s", "5"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert done.returncode == 2 and "world" in done.stderr.lower()
    assert not (tmp_path / "router.log").exists()
