"""The vehicle client end to end on loopback: the fleet server (in this process; the committed quick
library for the drive, the tiny one otherwise), a simulated vehicle process and the client (`vertiakd
drive` as a process, or the Navigator in this process). The client explores, gets a prior, and drives
a short path to its end; a stream lost for a second stops the client's commands and they resume; a
dead server falls back to the cached prior."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from client.costs import ReferencePath
from client.link import VehicleLink
from client.mppi import MPPIConfig
from client.outcome import ExitCode
from client.prior import PriorCache, acquire_prior
from client.vehicle_client import NavigationConfig, NavigationResult, Navigator
from sim.process import watchdog_events
from vertiakd.bundle import Bundle
from vertiakd.config import MAX_SPEED_MPS
from vertiakd.experiments.demo import COMMITTED_BUNDLE
from vertiakd.experiments.processes import free_port, wait_listening
from vertiakd.foxglove import DrivePlan, export_mcap
from vertiakd.library import TrainedModels
from vertiakd.logs import read_log

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

VEHICLE = "drive-test-1"
CONFIG = "0.8,0.7,1.0"  # not one of the tiny library's vehicles
VERTIAKD = str(Path(sys.executable).with_name("vertiakd"))
LIGHT = ("--samples", "64", "--horizon", "15")  # MPPI small enough for a busy 2-core machine
PATH_M = 6.0


class SimProcess:
    def __init__(self, proc: subprocess.Popen[bytes], endpoint: str, log: Path):
        self.proc, self.endpoint, self.log = proc, endpoint, log


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    """One simulated novel vehicle for the module's tests (each resets it to its path's start)."""
    port = free_port()
    log = tmp_path_factory.mktemp("sim") / "sim.log"
    command = [VERTIAKD, "sim", "--vehicle", CONFIG, "--world", "1:low", "--id", VEHICLE]
    with log.open("wb") as err:
        proc = subprocess.Popen([*command, "--listen", f"tcp/127.0.0.1:{port}"], stdout=err, stderr=err)
    try:
        wait_listening(proc, port, log, timeout=60)
        yield SimProcess(proc, f"tcp/127.0.0.1:{port}", log)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)  # in case a test stopped it
            proc.kill()
            proc.wait()
        print(f"--- vehicle process output ---\n{log.read_text()}")


def drive_process(args: list[str], api_key: str, timeout: float = 150) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "VERTIAKD_API_KEY": api_key, "COLUMNS": "200"}
    command = [VERTIAKD, "drive", *args]
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout)


def run_drive(args: list[str], api_key: str, timeout: float = 150) -> tuple[dict[str, Any], str]:
    """`vertiakd drive ARGS` to the end of a run (killed at ``timeout``): its JSON summary and its stderr;
    the exit code is the run's end's."""
    done = drive_process(args, api_key, timeout)
    assert done.stdout.strip(), f"drive exited {done.returncode} without a summary:\n{done.stderr}"
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert done.returncode == ExitCode.for_end(summary["end"]), (done.returncode, summary["end"])
    return summary, done.stderr


@pytest.mark.system
def test_explores_gets_a_prior_and_drives_a_path_to_its_end(
    sim: SimProcess, make_fleet: Callable[..., Any], tmp_path: Path
) -> None:
    fleet = make_fleet(library=COMMITTED_BUNDLE, socket=True)
    out, cache = tmp_path / "out", tmp_path / "cache"
    args = ["--server", fleet.url, "--vehicle-id", VEHICLE, "--zenoh", sim.endpoint, "--config", CONFIG]
    args += ["--path", "straight", "--path-length", str(PATH_M), "--explore-s", "8", *LIGHT]
    summary, stderr = run_drive([*args, "--out", str(out), "--cache", str(cache)], fleet.keys["vehicle"])

    assert summary["success"] and summary["end"] == "goal", stderr
    # The prior as `vertiakd prior` prints it, on stderr.
    for shown in ("OOD score", "descriptors", "SWD", "weight", "alpha_prior"):
        assert shown in stderr, shown
    assert summary["path"]["final_distance_to_goal_m"] <= 1.0
    # The shipped library keeps this unseen vehicle on the path (0.08 m mean, 0.24 m max error measured
    # on an idle machine); the bounds leave room for a late command on a busy one. The tiny library is
    # too little trained to drive: it wandered up to 6.8 m off this path and still reached the goal.
    assert summary["path"]["mean_error_m"] < 0.5 and summary["path"]["max_error_m"] < 1.5, summary["path"]
    # Reaching the goal already means within the drive's time limit; how fast depends on the plan and
    # the machine's load, so only the physical floor is checked here.
    assert summary["time_s"] >= PATH_M / MAX_SPEED_MPS
    prior = summary["prior"]
    assert prior["source"] == "server" and prior["conditional"]
    assert prior["library_version"] == fleet.active_version
    # The server registered the vehicle and recorded its prior; the client cached the answer and bundle.
    recorded = fleet.registry.list_priors(vehicle_id=VEHICLE)
    assert [r.id for r in recorded] == [prior["request_id"]]
    assert (cache / "priors" / VEHICLE / f"{prior['library_version']}.json").is_file()
    assert Bundle.open(cache / "bundles" / prior["library_version"]).version == prior["library_version"]
    # Both drives are logs of the usual format: the exploration (8 s) and the run itself.
    explored, run = read_log(summary["files"]["explore"]), read_log(summary["files"]["run"])
    assert len(explored) == 80 and explored.meta.vehicle_id == VEHICLE
    assert len(run) >= 10 and run.meta.source == "client-navigation"
    assert summary["rls"]["enabled"] and summary["rls"]["updates"] >= 1
    assert summary["control"]["steps"] >= 5 and summary["control"]["command_latency_ms"] is not None
    assert json.loads((out / "summary.json").read_text()) == summary
    # Beside the run: its reference path and every plan's weighted mean rollout, starting where the
    # vehicle was when it planned; `vertiakd log export` finds it there.
    plan = DrivePlan.load(summary["files"]["plan"])
    torch.testing.assert_close(
        torch.from_numpy(plan.reference).float(), ReferencePath.load("straight", PATH_M).waypoints
    )
    # Every plan is in the file. On this real-time link a busy machine may answer a step or two with the
    # plan before (the control summary counts both), so the plans are not pinned to the steps.
    control = summary["control"]
    assert len(plan.planned_t) == control["plans"] >= control["steps"] // 2
    assert plan.planned_xy.shape[1:] == (15, 2)
    inside = [
        (i, abs(run.t - t).argmin()) for i, t in enumerate(plan.planned_t) if run.t[0] <= t <= run.t[-1]
    ]
    plans, rows = (list(c) for c in zip(*inside, strict=True))
    assert np.hypot(*(plan.planned_xy[plans, 0] - run.pose[rows, :2]).T).max() < 1.0
    exported = export_mcap(run, tmp_path / "run.mcap", plan)
    assert exported.messages["/path/reference"] == 1 and exported.messages["/mppi/planned"] >= len(inside)


@pytest.mark.system
def test_a_stream_lost_for_a_second_stops_the_commands_which_then_resume(
    sim: SimProcess, tiny_library: tuple[Path, Path]
) -> None:
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    config = NavigationConfig(mppi=MPPIConfig(samples=64, horizon=15), lost_after_s=15.0)
    path = ReferencePath.named("straight", 2 * PATH_M)
    results: list[NavigationResult] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with VehicleLink(VEHICLE, sim.endpoint) as link:
        link.wait_for_vehicle(timeout=20)
        navigator = Navigator(link, models, models.fleet_alpha, config=config)
        runner = threading.Thread(target=lambda: results.append(navigator.run(path)), daemon=True)
        runner.start()
        try:
            wait(lambda: navigator.steps >= 5, 60)
            stopped_at = navigator.steps
            os.kill(sim.proc.pid, signal.SIGSTOP)
            time.sleep(0.6)  # the client has seen the stream stop (stale after 0.5 s)
            sent = link.sent
            time.sleep(0.4)
            assert link.sent == sent, "commands went on while the vehicle was silent"
        finally:
            os.kill(sim.proc.pid, signal.SIGCONT)
            torch.set_num_threads(threads)
        runner.join(timeout=90)
        assert link.sent > sent, "commands never resumed"
    assert not runner.is_alive() and results
    summary = results[0].summary
    assert summary["stream"]["gaps"] == 1 and 0.9 <= summary["stream"]["gap_s"][0] < 2.0, summary["stream"]
    # After the gap the client went on controlling the same episode (at least 1 s of steps) until the run
    # ended for a reason of its own, not for the stream. Whether the barely trained tiny model then
    # reaches the goal, gets stuck or wanders is not this test's subject (the drive test above is).
    end = results[0].end
    assert end not in ("vehicle_lost", "vehicle_reset"), summary
    assert summary["control"]["steps"] - stopped_at >= 10, summary["control"]
    # The stopped vehicle lost no state (its seq goes on), so its log stays one episode.
    assert results[0].log is not None and results[0].log.meta.episode_end == {"0": end}


class SlowDynamics:
    """The client's dynamics, 0.25 s slower per plan (at the first step of every rollout)."""

    def __init__(self, inner: Any):
        object.__setattr__(self, "inner", inner)

    def __call__(self, state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        if t == 0:
            time.sleep(0.25)
        return self.inner(state, u, t)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.inner, name, value)


@pytest.mark.system
def test_slow_plans_never_trip_the_watchdog_and_the_vehicle_reaches_the_goal(sim: SimProcess) -> None:
    models = TrainedModels.from_bundle(Bundle.open(COMMITTED_BUNDLE))
    # Half the top speed: a 0.3 s old plan at full speed (3.4 m/s) overshoots the path now and then and
    # ends stuck, which is the controller's latency, not the watchdog this test is about.
    config = NavigationConfig(mppi=MPPIConfig(samples=64, horizon=15, u_max=(1.0, 0.5)))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with VehicleLink(VEHICLE, sim.endpoint) as link:
            link.wait_for_vehicle(timeout=20)
            navigator = Navigator(link, models, models.fleet_alpha, config=config)
            navigator.dynamics = SlowDynamics(navigator.dynamics)  # type: ignore[assignment]
            logged = len(sim.log.read_bytes())
            result = navigator.run(ReferencePath.named("straight", PATH_M))
            text = sim.log.read_bytes()[logged:].decode()
    finally:
        torch.set_num_threads(threads)
    control = result.summary["control"]
    assert result.end == "goal", result.summary
    # Every plan took over 0.25 s, so the client commanded from older plans at every state in between.
    assert control["step_ms"]["p50"] >= 250 and control["steps"] >= 2 * control["plans"], control
    # The budget probed fewer samples down to its floor, found them no faster (the time is the sleep's)
    # and planned with the full K again.
    assert control["samples_achieved"]["min"] == config.min_samples and control["plan_deadline_ms"] == 80
    assert control["samples_achieved"]["p50"] == config.mppi.samples, control
    # The vehicle process logs each watchdog event with its vehicle time: none in the run's episode
    # before its last state (the one after the client's final brake may come later).
    events = watchdog_events(text)
    episode = max(e for _, _, e in events)
    assert result.log is not None
    assert ("flowing", episode) in {(kind, e) for kind, _, e in events}, text
    end = float(result.log.t[-1])
    assert [t for kind, t, e in events if kind == "stop" and e == episode and t <= end] == [], text


@pytest.mark.system
def test_a_dead_server_falls_back_to_the_cached_prior(
    sim: SimProcess, make_fleet: Callable[..., Any], tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    fleet = make_fleet(socket=True)
    data, bundle = tiny_library
    cache = PriorCache(tmp_path / "cache")
    given = next((data / "logs").glob("*.npz"))
    first, _ = acquire_prior(fleet.url, fleet.keys["vehicle"], VEHICLE, lambda: read_log(given), cache)
    assert first.source == "server" and first.response is not None

    dead = f"http://127.0.0.1:{free_port()}"
    # Without a cached prior, a library at hand still gives the fleet mean.
    mean, log = acquire_prior(dead, "unused", "another-vehicle", pytest.fail, cache, bundle_dir=bundle)
    assert mean.source == "fleet_mean" and log is None
    assert mean.alpha.tolist() == TrainedModels.from_bundle(Bundle.open(bundle)).fleet_alpha.tolist()

    args = ["--server", dead, "--vehicle-id", VEHICLE, "--zenoh", sim.endpoint, "--path", "straight"]
    args += ["--path-length", str(PATH_M), "--cache", str(cache.root), "--out", str(tmp_path / "out"), *LIGHT]
    summary, stderr = run_drive(args, fleet.keys["vehicle"])
    assert summary["prior"]["source"] == "cache", stderr
    assert summary["prior"]["request_id"] == first.response.request_id
    assert summary["prior"]["alpha"] == [round(a, 6) for a in first.alpha.tolist()]
    assert "unavailable" in stderr and "cached prior" in stderr
    assert "explore" not in summary["files"], "no exploration when the server cannot take its log"
    # It drove on the cached prior; whether this barely trained tiny model reaches the goal or gets stuck
    # on the terrain is closed-loop quality, which `vertiakd eval navigation` measures, not this test.
    assert summary["control"]["steps"] >= 5 and summary["end"] in {
        "goal",
        "stuck",
        "time_limit",
        "rollover",
    }, summary


def wait(condition: Callable[[], bool], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.mark.system
def test_no_server_and_nothing_cached_exits_server_unreachable(sim: SimProcess, tmp_path: Path) -> None:
    args = ["--server", f"http://127.0.0.1:{free_port()}", "--vehicle-id", VEHICLE, "--zenoh", sim.endpoint]
    args += ["--path", "straight", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    done = drive_process(args, "unused", timeout=60)
    assert done.returncode == ExitCode.SERVER_UNREACHABLE, done.stderr
    assert "no library to fall back on" in done.stderr and not done.stdout
