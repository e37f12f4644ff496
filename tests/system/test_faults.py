"""Faults of a deployment, with real processes: the router of a routed deployment dies while a vehicle and
its client drive, and the control loop goes on, because Zenoh peers that found each other through the
router connect directly (gossip). The same makes a cut of one TCP connection no cut of the link: the
peers reconnect at once on the locators they learnt, so a 2-s partition needs a packet filter or a
network namespace, which this test does not build."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import torch

from client.costs import ReferencePath
from client.link import VehicleLink
from client.mppi import MPPIConfig
from client.vehicle_client import NavigationConfig, Navigator
from tests.system.test_drive import wait
from vertiakd.bundle import Bundle
from vertiakd.experiments.processes import VERTIAKD, child_process, free_port, wait_listening
from vertiakd.library import TrainedModels

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

ROUTER_GONE_S = 2.0  # s the loop must go on without the router


def _navigator(models: TrainedModels, link: VehicleLink) -> Navigator:
    config = NavigationConfig(mppi=MPPIConfig(samples=32, horizon=10), lost_after_s=20.0, time_limit_s=30.0)
    return Navigator(link, models, models.fleet_alpha, config=config)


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
