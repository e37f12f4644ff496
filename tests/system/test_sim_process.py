"""Two processes on loopback: `vertiakd sim` and a Zenoh peer acting as the vehicle client.

Shows state at ~10 Hz, commands applied, the watchdog braking and releasing, resets, the local map, the
liveliness token coming and going, a clean exit on SIGINT, and measures state -> command latency.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.node import LocalMapper
from sim.process import run_vehicle_process
from sim.terrain import WorldSpec, generate
from vertiakd.config import DT, MAX_SPEED_MPS, VehicleConfig, preset
from vertiakd.experiments.processes import free_port, wait_listening
from vertiakd.patches import GridMap
from vertiakd.wire import (
    WATCHDOG_S,
    CommandMsg,
    LocalMapMsg,
    ResetReply,
    ResetRequest,
    StateMsg,
    alive_key,
    cmd_key,
    map_key,
    reset_key,
    session_config,
    state_key,
)

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

VEHICLE_ID = "sys-test-1"
V, YAW_RATE = 7, 6  # indices of v (m/s) and yaw rate (rad/s) in x_t


@pytest.fixture
def sim_process(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], int, Path]]:
    port = free_port()
    log, summary = tmp_path / "sim.log", tmp_path / "summary.json"
    command = [
        str(Path(sys.executable).with_name("vertiakd")),
        *("sim", "--vehicle", "0.6,0.75,1.2", "--world", "1:low", "--id", VEHICLE_ID),
        *("--listen", f"tcp/127.0.0.1:{port}"),
    ]
    with log.open("wb") as err, summary.open("wb") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=err)
    try:
        wait_listening(proc, port, log, timeout=40)
        yield proc, port, log
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        print(f"--- vehicle process stderr ---\n{log.read_text()}")  # pytest shows it on failure


class Client:
    """Answers each state with a command (echoing its seq) while ``u`` is set; silent while it is None."""

    def __init__(self, session: Any):
        self.session = session
        self.states: queue.Queue[tuple[float, StateMsg]] = queue.Queue()
        self.u: np.ndarray | None = None
        self.sent = 0
        self.last_sent = -math.inf  # s, wall clock of the newest command
        self.lock = threading.Lock()
        self.publisher = session.declare_publisher(cmd_key(VEHICLE_ID), express=True)

    def on_state(self, sample: Any) -> None:
        arrival = time.time()
        state = StateMsg.decode(sample.payload.to_bytes())
        with self.lock:
            if self.u is not None:
                stamp = time.time()
                self.publisher.put(CommandMsg(self.sent, stamp, state.seq, self.u).encode())
                self.sent += 1
                self.last_sent = stamp
        self.states.put((arrival, state))

    def drive(self, u: list[float] | None) -> None:
        with self.lock:
            self.u = None if u is None else np.asarray(u, dtype=np.float32)

    def collect(self, seconds: float) -> list[tuple[float, StateMsg]]:
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                out.append(self.states.get(timeout=left))
            except queue.Empty:
                break
        return out

    def next_state(self, timeout: float = 5.0) -> StateMsg:
        return self.states.get(timeout=timeout)[1]

    def flush(self) -> None:
        while not self.states.empty():
            self.states.get_nowait()


def wait_for(events: queue.Queue[Any], kind: Any, timeout: float) -> float:
    """Wall time at which a liveliness event of ``kind`` arrived."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        try:
            arrival, got = events.get(timeout=left)
        except queue.Empty:
            break
        if got == kind:
            return float(arrival)
    raise AssertionError(f"no liveliness {kind} within {timeout} s")


def reset(session: Any, request: ResetRequest) -> ResetReply:
    replies = list(session.get(reset_key(VEHICLE_ID), payload=request.encode(), timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return ResetReply.decode(replies[0].ok.payload.to_bytes())


@pytest.mark.system
def test_vehicle_process_over_loopback(sim_process: tuple[subprocess.Popen[bytes], int, Path]) -> None:
    proc, port, log = sim_process
    with zenoh.open(session_config(f"tcp/127.0.0.1:{port}")) as session:
        alive: queue.Queue[tuple[float, Any]] = queue.Queue()
        maps: queue.Queue[LocalMapMsg] = queue.Queue()
        client = Client(session)
        subscribers = [
            session.liveliness().declare_subscriber(
                alive_key(VEHICLE_ID), lambda s: alive.put((time.time(), s.kind)), history=True
            ),
            session.declare_subscriber(state_key(VEHICLE_ID), client.on_state),
            session.declare_subscriber(
                map_key(VEHICLE_ID), lambda s: maps.put(LocalMapMsg.decode(s.payload.to_bytes()))
            ),
        ]
        try:
            wait_for(alive, zenoh.SampleKind.PUT, timeout=20)
            client.next_state(timeout=10)

            # No commands yet: state flows at 10 Hz and the watchdog holds the vehicle.
            idle = client.collect(1.5)
            seqs = [s.seq for _, s in idle]
            hz = (seqs[-1] - seqs[0]) / (idle[-1][0] - idle[0][0])
            assert 8.5 < hz < 11.5, f"state rate {hz:.1f} Hz"
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "states lost or reordered on loopback"
            assert all(s.braking and abs(s.x[V]) < 0.2 for _, s in idle)
            local = maps.get(timeout=2)
            assert local.elevation.shape == (128, 128) and local.resolution == 0.1
            x0, y0 = local.origin
            pose = idle[-1][1].pose
            assert x0 < pose[0] < x0 + 12.8 and y0 < pose[1] < y0 + 12.8

            # Commands: speed 0.5 (2.5 m/s), steer 0.5 (left); answer ~100 states.
            client.drive([0.5, 0.5])
            driving = client.collect(10.0)
            late = [s for _, s in driving[-20:]]
            assert not any(s.braking for s in late)
            np.testing.assert_allclose(late[-1].u, [0.5, 0.5])
            v_drive = float(np.mean([s.x[V] for s in late]))
            assert v_drive > 0.5 * 0.5 * MAX_SPEED_MPS, f"commanded 2.5 m/s, drives {v_drive:.2f}"
            assert np.mean([s.x[YAW_RATE] for s in late]) > 0.5, "steer +0.5 must turn left"
            latencies = np.array([s.command_latency for _, s in driving if s.command_latency is not None])
            one_way = np.array([arrival - s.stamp for arrival, s in driving])
            assert len(latencies) >= 80

            # Commands stop: the watchdog brakes after WATCHDOG_S and the vehicle stops.
            client.drive(None)
            silent = client.collect(2.5)
            first_brake = next(s for _, s in silent if s.braking)
            delay = first_brake.stamp - client.last_sent
            assert WATCHDOG_S <= delay < WATCHDOG_S + 0.2, f"watchdog braked after {delay:.3f} s"
            speeds = [float(s.x[V]) for _, s in silent if s.braking]
            assert speeds[0] > 1.5 and abs(speeds[-1]) < 0.25, f"braking from 2.5 m/s: {np.round(speeds, 2)}"

            # Commands return: it resumes.
            client.drive([0.0, 0.5])
            resumed = [s for _, s in client.collect(1.5)]
            assert not resumed[-1].braking and resumed[-1].x[V] > 1.0

            # Reset queryable: back to a start pose, new episode; a pose off the map is refused. Commands
            # keep flowing (at rest): had they stopped, a reset answered later than WATCHDOG_S on a busy
            # machine would count a second watchdog stop.
            client.drive([0.0, 0.0])
            reply = reset(session, ResetRequest(start=(1.0, -1.0, 0.5)))
            assert reply.ok and reply.episode == 1
            np.testing.assert_allclose(reply.pose[[0, 1, 5]], [1.0, -1.0, 0.5], atol=0.05)
            client.flush()
            after = client.next_state()
            assert after.episode == 1 and after.t < 0.5
            np.testing.assert_allclose(after.pose[:2], [1.0, -1.0], atol=0.05)
            refused = reset(session, ResetRequest(start=(100.0, 0.0, 0.0)))
            assert not refused.ok and "map" in refused.reason and refused.episode == 1

            # Commands stop again; once the watchdog brakes (its second stop), every command sent has
            # arrived, so none is in flight when the process is interrupted.
            client.drive(None)
            client.flush()
            deadline = time.monotonic() + 5
            while not client.next_state().braking:
                assert time.monotonic() < deadline, "the watchdog did not brake"

            # SIGINT: exits 0 within a couple of seconds and its liveliness token goes away.
            interrupted = time.time()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=5) == 0, log.read_text()
            assert time.time() - interrupted < 2.5
            gone = wait_for(alive, zenoh.SampleKind.DELETE, timeout=3)
            assert gone - interrupted < 2.5
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            client.publisher.undeclare()

    summary = json.loads((log.parent / "summary.json").read_text())
    assert summary["commands"] == client.sent and summary["invalid_commands"] == 0
    assert summary["watchdog_stops"] == 2 and summary["resets"] == 1
    ms = {name: np.percentile(a, [50, 99]) * 1e3 for name, a in (("cmd", latencies), ("state", one_way))}
    print(
        f"\nstate publish -> command at the vehicle (n={len(latencies)}): p50 {ms['cmd'][0]:.2f} ms,"
        f" p99 {ms['cmd'][1]:.2f} ms; state publish -> client: p50 {ms['state'][0]:.2f} ms,"
        f" p99 {ms['state'][1]:.2f} ms; vehicle's report {summary['command_latency']}"
    )


def test_local_map_is_a_snapped_world_aligned_window() -> None:
    # A linear field is reproduced exactly by bilinear sampling: value = x + 10 y.
    n, res = 41, 0.05
    ticks = np.arange(n) * res - 1.0
    xs, ys = np.meshgrid(ticks, ticks)  # rows +y, columns +x
    grid = GridMap.from_arrays(
        (xs + 10 * ys).astype(np.float32), np.zeros((n, n, 3), np.uint8), (-1.0, -1.0), res
    )
    mapper = LocalMapper(grid, resolution=0.1, size=8)
    elevation, rgb, (ox, oy) = mapper.window(x=0.23, y=-0.31)
    assert elevation.shape == (8, 8) and elevation.dtype == np.float32
    assert rgb.shape == (8, 8, 3) and rgb.dtype == np.uint8
    # Snapped to the 0.1 m lattice from the grid origin, with the vehicle in cell (size // 2).
    np.testing.assert_allclose([ox, oy], [0.2 - 0.4, -0.3 - 0.4], atol=1e-9)
    for i, j in [(0, 0), (4, 4), (2, 7)]:
        np.testing.assert_allclose(elevation[i, j], (ox + j * 0.1) + 10 * (oy + i * 0.1), atol=1e-4)
    # Off the map, the border value repeats.
    edge, _, _ = mapper.window(x=0.95, y=0.0)
    np.testing.assert_allclose(edge[4, -1], 1.0 + 10 * 0.0, atol=1e-4)


@pytest.mark.slow
def test_faster_than_real_time_and_stop_event() -> None:
    port = free_port()
    stop = threading.Event()
    reports: list[Any] = []
    world = generate(WorldSpec.parse("0:flat"))
    runner = threading.Thread(
        target=lambda: reports.append(
            run_vehicle_process(
                VehicleConfig.parse("1.0,0.75,1.0"),
                world,
                "fast-1",
                preset("quick").patch,
                listen=f"tcp/127.0.0.1:{port}",
                rate=5.0,
                map_every=4,
                stop=stop,
            )
        )
    )
    runner.start()
    states: queue.Queue[tuple[float, StateMsg]] = queue.Queue()
    map_seqs: list[int] = []
    try:
        with zenoh.open(session_config(f"tcp/127.0.0.1:{port}")) as session:
            subs = [
                session.declare_subscriber(
                    state_key("fast-1"),
                    lambda s: states.put((time.time(), StateMsg.decode(s.payload.to_bytes()))),
                ),
                session.declare_subscriber(
                    map_key("fast-1"), lambda s: map_seqs.append(LocalMapMsg.decode(s.payload.to_bytes()).seq)
                ),
            ]
            first = states.get(timeout=20)
            time.sleep(1.0)
            for sub in subs:
                sub.undeclare()
    finally:
        stop.set()
        runner.join(timeout=5)
    assert not runner.is_alive() and len(reports) == 1
    last = list(states.queue)[-1]
    speedup = (last[1].t - first[1].t) / (last[0] - first[0])
    # Never faster than asked; how close to 5x it gets depends on what else the cores run (3.6x beside a
    # training run), so the lower bound only says it is paced faster than real time.
    assert 1.5 < speedup < 6.0, f"asked for 5x real time, ran {speedup:.1f}x"
    assert map_seqs and all(seq % 4 == 0 for seq in map_seqs)
    assert reports[0].steps >= last[1].seq and last[1].t == pytest.approx(last[1].seq * DT)
