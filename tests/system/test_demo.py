"""`vertiakd demo` on the tiny library: the whole system on loopback (the fleet server and a simulated
vehicle as processes, the vehicle client in the demo's), its printed and written results, and no process
left behind, whether it ends or is interrupted."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest

from client.outcome import ExitCode
from vertiakd.bundle import Bundle
from vertiakd.experiments.demo import DemoSettings
from vertiakd.experiments.processes import VERTIAKD
from vertiakd.logs import read_log

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

# A short run: 8 s of exploration (enough windows for the tiny library), light MPPI on a busy machine.
SHORT = ["--explore-s", "8", "--path", "straight", "--path-length", "6", "--time-limit", "12"]
SHORT += ["--samples", "64", "--horizon", "15"]
# Wide enough that no printed line wraps; unbuffered so that a progress line reaches the test when it is
# printed (piped output is block-buffered, and the SIGINT test would then signal a demo long finished).
ENV = {**os.environ, "COLUMNS": "200", "PYTHONUNBUFFERED": "1"}
ENDS = {"goal", "time_limit", "rollover", "stuck"}  # a tiny model may not reach the goal


def demo_command(bundle: Path, out: Path) -> list[str]:
    return [*VERTIAKD, "demo", "--bundle", str(bundle), "--out", str(out), *SHORT]


def started_pids(text: str) -> list[int]:
    """The processes the demo says it started: "(pid N)" in its progress lines."""
    return [int(pid) for pid in re.findall(r"\(pid (\d+)\)", text)]


def survivors(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running, killed here so that a failing test leaves nothing behind."""
    alive = []
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            continue
        alive.append(pid)
    return alive


@pytest.mark.system
def test_demo_runs_the_whole_system_and_stops_every_process(
    tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    bundle, out = tiny_library[1], tmp_path / "demo"
    done = subprocess.run(demo_command(bundle, out), capture_output=True, text=True, env=ENV, timeout=150)
    text = done.stdout
    pids = started_pids(text)
    assert survivors(pids) == [], "processes outlived the demo"
    assert len(pids) == 2, text  # the fleet server and the vehicle process

    summary = json.loads((out / "summary.json").read_text())
    client, version = summary["client"], Bundle.open(bundle).version
    assert done.returncode == ExitCode.for_end(client["end"]), f"demo exited {done.returncode}:\n{text}"
    # The server's log holds its info lines: the prior request among them.
    assert "POST /v1/priors" in (out / "server.log").read_text()
    prior = client["prior"]
    assert prior["source"] == "server" and prior["conditional"], prior
    assert prior["library_version"] == summary["library_version"] == version
    assert {"descriptors", "retained", "out_of_distribution"} <= set(prior)
    for shown in ("SWD", "weight", "retained", "conditional=True", "alpha_prior", "OOD score"):
        assert shown in text, shown
    assert client["end"] in ENDS and client["success"] == (client["end"] == "goal")
    for shown in ("traversal time", "Hausdorff distance to the reference", "roll mean", "pitch mean", "RLS"):
        assert shown in text, shown
    assert client["rls"]["enabled"] and "updates" in client["rls"]
    # The client's files: its exploration and run logs, its summary; the bundle cached by version.
    assert len(read_log(client["files"]["explore"])) == 80
    assert read_log(client["files"]["run"]).meta.source == "client-navigation"
    assert json.loads((out / "client" / "summary.json").read_text()) == client
    assert Bundle.open(out / "cache" / "bundles" / version).version == version
    assert (out / "path.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["files"]["plot"] == str(out / "path.png") and str(out / "summary.json") in text
    assert summary["wall_s"]["total_s"] > 0


@pytest.mark.system
def test_an_interrupted_demo_stops_every_process_it_started(
    tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    command = demo_command(tiny_library[1], tmp_path / "demo")
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    seen, pids = [], []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # pytest-timeout bounds this loop should the demo hang
            seen.append(line)
            pids += started_pids(line)
            if line.startswith("exploring"):  # the vehicle process runs and the client drives it
                break
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = "".join(seen) + rest
    assert survivors(pids) == [], f"processes outlived the interrupted demo:\n{text}"
    assert len(pids) == 2, text
    assert proc.returncode == 130 and "interrupted: every process the demo started is stopped" in rest, text


def test_settings_name_the_bad_field_and_say_how_to_build_a_missing_bundle(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").touch()  # all the settings look for; the demo opens the bundle itself
    good = {
        "out": tmp_path,
        "bundle": tmp_path,
        "vehicle": "1.3,0.68,0.9",
        "world": "7:mid",
        "path": "s-curve",
        "path_length_m": 12.0,
        "time_limit_s": 40.0,
        "explore_s": 60.0,
        "samples": 256,
        "horizon": 20,
    }
    DemoSettings(**good)
    bad = {
        "bundle": (tmp_path / "missing", r"bundle: no fleet bundle .*vertiakd train"),
        "vehicle": ("5,0.7,1", r"vehicle: .*simulator supports: mass_scale=5"),
        "world": ("7:steep", "world: "),
        "path": ("zigzag", "path: "),
        "path_length_m": (40.0, r"path: the reference path leaves world 7:mid's map"),
        "samples": (1, "samples must be >= 2"),
        "explore_s": (0.0, "explore_s must be > 0"),
    }
    for field, (value, message) in bad.items():
        with pytest.raises(ValueError, match=message):
            DemoSettings(**{**good, field: value})
