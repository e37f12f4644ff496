"""State -> command latency over Zenoh on loopback, and one RLS update.

Latency is what the simulated vehicle measures (``vertiakd sim``, its own process, 10 Hz): from
publishing a state to receiving the command that echoes its seq, both on the vehicle's clock, p50/p99
over every echoing command (the sim's JSON summary). Two clients answer it in turn:

* ``responder``: a Zenoh callback that answers each state at once with a fixed command: the floor set
  by Zenoh, the codecs and the two processes;
* ``client_mppi_threads=N[_workers=W]``: the vehicle client's own loop
  (:class:`client.vehicle_client.Navigator`, N torch threads, W MPPI rollout workers) driving a loop
  path: per state received, the transition and RLS, the terrain field when the vehicle has moved 1 m,
  one MPPI step (K = 256, T = 20), then the command. A state that
  arrives while a step runs is answered by the next step, so its latency includes waiting for the
  current one.

``rls_update_us``: :meth:`vertiakd.rls.RLS.observe` on the call that runs the update (B = 10 buffered
transitions of 6 rows, K_b = 8; the chi-square gate included), median and p99 in microseconds.

The library is ``$VERTIAKD_BENCH_BUNDLE`` (default: the committed quick bundle, as for ``bench.server``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from bench.server import BUNDLE_ENV, DEFAULT_BUNDLE
from client.costs import ReferencePath
from client.link import VehicleLink
from client.mppi import MPPIConfig
from client.vehicle_client import NavigationConfig, Navigator
from vertiakd.bundle import Bundle
from vertiakd.experiments.processes import free_port
from vertiakd.library import TrainedModels
from vertiakd.rls import RLS
from vertiakd.wire import CommandMsg, StateMsg, cmd_key, session_config, state_key

VEHICLE = "bench-zenoh"
CONFIG = "1.2,0.75,1.2"
WORLD = "1:low"
RESPONDER_S = 15.0  # s of answering states with the trivial responder
LOOP_M = 20.0  # m, the loop path the client drives (a circle of 3.2 m radius around (0, 3.2))
RLS_UPDATES = 2000
CLIENT_THREADS = (1, 2)  # 1 is the client's default: it shares the cores with the vehicle process


@contextmanager
def _vehicle(summary: dict[str, Any]) -> Iterator[str]:
    """A ``vertiakd sim`` process listening on a free loopback port; yields its endpoint and fills
    ``summary`` with its JSON report once SIGINT has stopped it."""
    port = free_port()
    command = [str(Path(sys.executable).with_name("vertiakd")), "sim", "--vehicle", CONFIG, "--world", WORLD]
    command += ["--id", VEHICLE, "--listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the vehicle process did not start listening")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        yield f"tcp/127.0.0.1:{port}"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
        summary.update(json.loads(out.decode().strip().splitlines()[-1]))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def responder_latency() -> dict[str, Any]:
    """The floor: every state answered from Zenoh's callback thread, nothing computed."""
    summary: dict[str, Any] = {}
    with _vehicle(summary) as endpoint, zenoh.open(session_config(endpoint)) as session:
        publisher = session.declare_publisher(cmd_key(VEHICLE), express=True)
        u = np.array([0.0, 0.2], dtype=np.float32)
        sent = [0]

        def answer(sample: zenoh.Sample) -> None:
            state = StateMsg.decode(sample.payload.to_bytes())
            publisher.put(CommandMsg(sent[0], time.time(), state.seq, u).encode())
            sent[0] += 1

        subscriber = session.declare_subscriber(state_key(VEHICLE), answer)
        time.sleep(RESPONDER_S)
        subscriber.undeclare()
        publisher.undeclare()
    return {"commands": summary["commands"], **_rounded(summary["command_latency"])}


def _rounded(figures: dict[str, float]) -> dict[str, float]:
    return {name: round(value, 2) for name, value in figures.items()}


def client_latency(models: TrainedModels, threads: int, workers: int = 1) -> dict[str, Any]:
    """The vehicle client's loop (MPPI at its defaults but ``workers``, ``threads`` torch threads) driving
    a loop path."""
    summary: dict[str, Any] = {}
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with _vehicle(summary) as endpoint, VehicleLink(VEHICLE, endpoint) as link:
            link.wait_for_vehicle(timeout=30)
            config = NavigationConfig(mppi=MPPIConfig(workers=workers), time_limit_s=30.0)
            result = Navigator(link, models, models.fleet_alpha, config=config).run(
                ReferencePath.named("loop", LOOP_M)
            )
    finally:
        torch.set_num_threads(previous)
    control = result.summary["control"]
    return {
        "commands": summary["commands"],
        **_rounded(summary["command_latency"]),
        "samples": control["samples"],
        "horizon": control["horizon"],
        "control_step_ms": control["step_ms"],
        "run_end": result.end,
    }


def rls_update_us(n: int = RLS_UPDATES, seed: int = 0) -> dict[str, float]:
    """Median and p99 (us) of the observe() calls that run an update, B = 10, K_b = 8."""
    rng = np.random.default_rng(seed)
    alpha = rng.normal(size=8)
    rls = RLS(alpha, lam=1e-3, gamma=0.98, noise=1e-2, buffer=10)
    times = []
    while len(times) < n:
        G = rng.normal(size=(6, 8)) * 0.05
        y = G @ alpha + rng.normal(size=6) * 0.05
        start = time.perf_counter()
        updated = rls.observe(G, y)
        elapsed = time.perf_counter() - start
        if updated:
            times.append(elapsed * 1e6)
    return {
        "median_us": round(float(np.median(times)), 1),
        "p99_us": round(float(np.percentile(times, 99)), 1),
        "updates": n,
    }


def run() -> dict[str, Any]:
    bundle = Path(os.environ.get(BUNDLE_ENV, DEFAULT_BUNDLE))
    load_before = os.getloadavg()[0]
    models = TrainedModels.from_bundle(Bundle.open(bundle))
    out = {
        "responder": responder_latency(),
        **{f"client_mppi_threads={n}": client_latency(models, n) for n in CLIENT_THREADS},
        "client_mppi_threads=1_workers=2": client_latency(models, 1, workers=2),
        "rls_update_us": rls_update_us(),
        "bundle": str(bundle),
    }
    out["load_average_before_after"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
