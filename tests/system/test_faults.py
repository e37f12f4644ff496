"""Faults of a deployment, with real processes.

* The link between a vehicle and its client is cut for 2 s: the vehicle runs in a network namespace of
  its own, reached over a veth pair whose host end is taken down and up again (a TCP proxy would not
  do: Zenoh peers reconnect at once on the locators they learnt). The vehicle's watchdog brakes, the
  client stops commanding and resumes on the same episode, and no transition reaches RLS twice.
  Needs root and iproute2 (``ip netns``); skipped, saying why, without them.
* The router of a routed deployment dies while a vehicle and its client drive, and the control loop
  goes on: Zenoh peers that found each other through the router connect directly (gossip).
* The fleet server restarts while clients drive: they drive on their coefficients (the run needs no
  server once it has its prior), and the restarted server, on the same registry, serves their next
  request and holds every prior it acknowledged before.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from client.costs import ReferencePath
from client.link import VehicleLink
from client.mppi import MPPIConfig
from client.outcome import ExitCode
from client.sdk import FleetClient
from client.vehicle_client import NavigationConfig, NavigationResult, Navigator
from fleet_registry import open_registry
from sim.process import watchdog_events
from tests.system.test_drive import wait
from vertiakd.bundle import Bundle
from vertiakd.experiments.processes import VERTIAKD, child_process, free_port, wait_listening
from vertiakd.library import TrainedModels

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

ROUTER_GONE_S = 2.0  # s the loop must go on without the router
CUT_S = 2.0  # s the link is down
WATCHDOG_S = 0.3  # s without a command before the vehicle brakes (README, sim/process.py)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextmanager
def _isolated_host() -> Iterator[tuple[str, str, str]]:
    """A network namespace joined to this one by a veth pair: yields (namespace, host-side interface,
    the namespace's address); removed with its interfaces when the block exits."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("a network namespace needs root and iproute2")
    tag = uuid.uuid4().hex[:6]
    ns, host_if, ns_if = f"vkd-{tag}", f"vkh{tag}", f"vkn{tag}"
    net = 200 + int(tag[:2], 16) % 50  # 10.<net>.<x>.0/24, an address range nothing else here uses
    host_ip, ns_ip = f"10.{net}.{int(tag[2:4], 16)}.1", f"10.{net}.{int(tag[2:4], 16)}.2"
    try:
        _ip("netns", "add", ns)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create a network namespace here: {exc.stderr.strip()}")
    try:
        _ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        _ip("link", "set", ns_if, "netns", ns)
        _ip("addr", "add", f"{host_ip}/24", "dev", host_if)
        _ip("link", "set", host_if, "up")
        for args in (
            ("addr", "add", f"{ns_ip}/24", "dev", ns_if),
            ("link", "set", ns_if, "up"),
            ("link", "set", "lo", "up"),
        ):
            _ip("netns", "exec", ns, "ip", *args)
        yield ns, host_if, ns_ip
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", host_if], capture_output=True)


def _watch(link: VehicleLink) -> tuple[dict[int, float], list[int]]:
    """Record, as the client uses ``link``, each received state's vehicle time by seq and the state seq
    each command answered."""
    state_t: dict[int, float] = {}
    commanded: list[int] = []
    states, command = link.states, link.command

    def recording_states(timeout: float) -> list:
        got = states(timeout)
        state_t.update((s.seq, float(s.t)) for s in got)
        return got

    def recording_command(u: np.ndarray, state_seq: int | None):
        if state_seq is not None:
            commanded.append(state_seq)
        return command(u, state_seq)

    link.states, link.command = recording_states, recording_command
    return state_t, commanded


def _navigator(models: TrainedModels, link: VehicleLink) -> Navigator:
    config = NavigationConfig(mppi=MPPIConfig(samples=32, horizon=10), lost_after_s=20.0, time_limit_s=30.0)
    return Navigator(link, models, models.fleet_alpha, config=config)


@pytest.mark.system
@pytest.mark.slow
def test_a_link_cut_for_two_seconds_brakes_the_vehicle_and_the_client_resumes(
    tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    vehicle, port = "fault-1", 7447
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    results: list[NavigationResult] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    log = tmp_path / "sim.log"
    try:
        with _isolated_host() as (ns, host_if, ns_ip):
            sim_cmd = ["ip", "netns", "exec", ns, sys.executable, "-m", "vertiakd.cli", "sim"]
            sim_cmd += ["--vehicle", "1.1,0.75,0.9", "--world", "2:low", "--id", vehicle, "--preset", "quick"]
            sim_cmd += ["--listen", f"tcp/{ns_ip}:{port}"]
            with child_process(sim_cmd, log) as sim:
                wait_listening(sim, port, log, 60, host=ns_ip)
                with VehicleLink(vehicle, f"tcp/{ns_ip}:{port}") as link:
                    link.wait_for_vehicle(timeout=60)
                    state_t, commanded = _watch(link)
                    navigator = _navigator(models, link)
                    path = ReferencePath.named("straight", 10.0)
                    runner = threading.Thread(target=lambda: results.append(navigator.run(path)), daemon=True)
                    runner.start()
                    wait(lambda: navigator.steps >= 10, 60)
                    _ip("link", "set", host_if, "down")
                    last_commanded = state_t[commanded[-1]]  # vehicle time of the last state answered
                    time.sleep(0.5)
                    sent = link.sent
                    time.sleep(CUT_S - 0.5)
                    assert link.sent == sent, "commands went on while the link was down"
                    _ip("link", "set", host_if, "up")
                    back = time.monotonic()
                    wait(lambda: link.sent > sent + 10, 30)
                    resumed_s = time.monotonic() - back
                    runner.join(timeout=90)
                assert sim.poll() is None, "the vehicle process died"
    finally:
        torch.set_num_threads(threads)
    assert not runner.is_alive() and results
    result = results[0]
    summary = result.summary
    print(f"commands resumed {resumed_s:.2f} s after the link returned; stream {summary['stream']}")
    assert result.end not in ("vehicle_lost", "vehicle_reset"), summary
    assert summary["stream"]["gaps"] >= 1 and max(summary["stream"]["gap_s"]) >= CUT_S - 0.5, summary[
        "stream"
    ]

    # The vehicle braked on its own within the watchdog period of the last command that reached it.
    stops = [s for kind, s, _ in watchdog_events(log.read_text()) if kind == "stop"]
    braked = [s for s in stops if last_commanded < s < last_commanded + CUT_S]
    assert braked, (last_commanded, stops)
    print(f"braked {braked[0] - last_commanded:.2f} s (vehicle time) after the last state answered")
    assert braked[0] - last_commanded <= WATCHDOG_S + 0.2, (last_commanded, braked)  # + a period, latency
    assert result.log is not None
    t = np.asarray(result.log.t)

    # Every transition reached RLS once: as many one-step scores as logged transitions, none repeated.
    assert len(np.unique(t)) == len(t)
    assert len(navigator.adaptation.errors) == len(t)


@pytest.mark.system
@pytest.mark.slow
def test_the_router_can_die_once_the_vehicle_and_its_client_have_met(
    tiny_library: tuple[Path, Path], tmp_path: Path
) -> None:
    vehicle, port = "fault-2", free_port()
    router = f"tcp/127.0.0.1:{port}"
    sim_cmd = [*VERTIAKD, "sim", "--vehicle", "1.1,0.75,0.9", "--world", "2:low", "--id", vehicle]
    sim_cmd += ["--connect", router, "--preset", "quick"]
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with child_process([*VERTIAKD, "router", "--listen", router], tmp_path / "router.log") as proc:
            wait_listening(proc, port, tmp_path / "router.log", 60)
            with child_process(sim_cmd, tmp_path / "sim.log"), VehicleLink(vehicle, router) as link:
                link.wait_for_vehicle(timeout=60)
                navigator = _navigator(models, link)
                path = ReferencePath.named("straight", 10.0)
                runner = threading.Thread(target=navigator.run, args=(path,), daemon=True)
                runner.start()
                wait(lambda: navigator.steps >= 10, 60)
                proc.terminate()
                proc.wait(10)
                sent = link.sent
                time.sleep(ROUTER_GONE_S)
                # Zenoh peers that found each other through the router connect directly (gossip): the
                # control loop does not go through it.
                assert link.sent >= sent + 10, "commands stopped with the router"
                runner.join(timeout=90)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.system
@pytest.mark.slow
def test_a_server_restarted_while_clients_drive(tiny_library: tuple[Path, Path], tmp_path: Path) -> None:
    data, bundle = tiny_library
    url = f"sqlite:///{tmp_path}/registry.db"
    with open_registry(url, tmp_path / "artifacts") as registry:
        _, admin_key = registry.create_api_key("admin", ["admin"])
        _, vehicle_key = registry.create_api_key("vehicles", ["vehicle"])
    port = free_port()
    serve = [
        *VERTIAKD,
        "serve",
        "--port",
        str(port),
        "--registry-url",
        url,
        "--artifacts",
        str(tmp_path / "artifacts"),
    ]
    server = f"http://127.0.0.1:{port}"
    sims, drives = [], []
    with ExitStack() as stack:
        proc = stack.enter_context(child_process(serve, tmp_path / "server.log"))
        wait_listening(proc, port, tmp_path / "server.log", 60)
        with FleetClient(server, admin_key) as admin:
            admin.publish(bundle, activate=True)
        for i, config in enumerate(("0.9,0.8,1.1", "1.5,0.65,0.8")):
            sim_port = free_port()
            command = [*VERTIAKD, "sim", "--vehicle", config, "--world", "1:low", "--id", f"restart-{i}"]
            command += ["--listen", f"tcp/127.0.0.1:{sim_port}"]
            sim = stack.enter_context(child_process(command, tmp_path / f"sim-{i}.log"))
            wait_listening(sim, sim_port, tmp_path / f"sim-{i}.log", 60)
            sims.append(sim)
            command = [
                *VERTIAKD,
                "drive",
                "--vehicle-id",
                f"restart-{i}",
                "--config",
                config,
                "--server",
                server,
            ]
            command += ["--zenoh", f"tcp/127.0.0.1:{sim_port}", "--path", "straight", "--path-length", "16"]
            command += ["--explore-s", "8", "--time-limit", "30", "--samples", "32", "--horizon", "15"]
            command += ["--out", str(tmp_path / f"drive-{i}"), "--cache", str(tmp_path / f"cache-{i}")]
            env = os.environ | {"VERTIAKD_API_KEY": vehicle_key}
            log = (tmp_path / f"drive-{i}.log").open("wb")
            stack.callback(log.close)
            drives.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env))
            stack.callback(lambda p=drives[-1]: p.poll() is None and p.kill())
        # Both have their priors and drive: then the server goes down for 2 s and comes back.
        wait(lambda: all("navigating" in (tmp_path / f"drive-{i}.log").read_text() for i in range(2)), 120)
        proc.terminate()
        proc.wait(30)
        assert all(d.poll() is None for d in drives), "a drive ended before the server went down"
        time.sleep(2.0)
        proc = stack.enter_context(child_process(serve, tmp_path / "server-2.log"))
        wait_listening(proc, port, tmp_path / "server-2.log", 60)
        ends = [d.wait(timeout=120) for d in drives]
        summaries = [json.loads((tmp_path / f"drive-{i}" / "summary.json").read_text()) for i in range(2)]
        for code, summary in zip(ends, summaries, strict=True):
            assert summary["prior"]["source"] == "server", summary["prior"]
            assert code == ExitCode.for_end(summary["end"]) and code not in (ExitCode.ERROR, 7), (
                code,
                summary,
            )
            assert summary["control"]["steps"] >= 20, summary["control"]
        # The restarted server holds both acknowledged priors and serves the next request.
        with FleetClient(server, admin_key) as admin:
            held = {p.request_id for p in admin.list_priors()}
        assert {s["prior"]["request_id"] for s in summaries} <= held
        with FleetClient(server, vehicle_key) as fleet:
            log = next((data / "logs").glob("*.npz"))
            again = fleet.request_prior(log, config="0.9,0.8,1.1", vehicle_id="restart-0")
        assert again.request_id not in held
