"""The client's MPPI and the server's prior on a CUDA device agree with the CPU (``--device``).

Skipped where torch sees no CUDA device: these run on the accelerator machine (bench/device_check.sh).
The CPU path's own tests are the rest of the suite, which runs with the default device ``cpu``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from client.costs import NavigationCost, ReferencePath
from client.mppi import MPPI, MPPIConfig
from client.vehicle_client import NavigationConfig, Navigator
from sim.inprocess import InProcessLink
from sim.terrain import WorldSpec, generate
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.library import TrainedModels
from vertiakd.logs import read_log
from vertiakd.prior import PriorEngine

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA device")
CUDA = torch.device("cuda")
CONFIG = VehicleConfig.parse("1.1,0.7,0.9")


def test_the_prior_on_the_gpu_is_the_cpus(tiny_library: tuple[Path, Path]) -> None:
    data, bundle = tiny_library
    log = read_log(sorted(data.rglob("*.npz"))[0])
    cpu, gpu = (
        PriorEngine.from_bundle(Bundle.open(bundle)),
        PriorEngine.from_bundle(Bundle.open(bundle), CUDA),
    )
    for config in (CONFIG, None):
        a, b = cpu.prior(log, config), gpu.prior(log, config)
        np.testing.assert_allclose(b.embeddings, a.embeddings, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(b.alpha_prior, a.alpha_prior, rtol=1e-4, atol=1e-6)
        assert [d.descriptor for d in b.descriptors] == [d.descriptor for d in a.descriptors]
    assert next(gpu.models.encoder.parameters()).device.type == "cpu"  # the library stays on the CPU


def test_mppi_plans_on_the_gpu_as_on_the_cpu(tiny_library: tuple[Path, Path]) -> None:
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    link = InProcessLink.simulate(CONFIG, generate(WorldSpec.parse("0:low")), "cuda-1", models.preset.patch)
    state = link.wait_for_vehicle()
    link.states(timeout=0.5)
    grid = link.local_map.grid_map()
    plans, costs = [], []
    for device in ("cpu", CUDA):
        navigator = Navigator(link, models, models.fleet_alpha, device=device)
        dynamics = navigator.dynamics
        packed = dynamics.pack(torch.tensor(state.pose), torch.zeros(models.basis.state_dim))
        assert packed.device.type == torch.device(device).type
        dynamics.set_map(grid, packed[:6])
        cost = NavigationCost(ReferencePath.named("s-curve", 10.0), device=device)
        cost.anchor(packed)
        config = MPPIConfig(samples=256, horizon=20, time_invariant_cost=True)
        controller = MPPI(dynamics, cost.running, cost.terminal, config)
        plans.append(controller.plan(packed).cpu())
        costs.append(controller.last.costs.cpu())
    np.testing.assert_allclose(costs[1], costs[0], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(plans[1], plans[0], atol=1e-3)


def test_a_navigation_run_on_the_gpu(tiny_library: tuple[Path, Path]) -> None:
    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    world = generate(WorldSpec.parse("0:low"))
    path = ReferencePath.named("straight", 4.0)
    config = NavigationConfig(mppi=MPPIConfig(samples=128, horizon=15), time_limit_s=3.0)
    logs = []
    for device in ("cpu", CUDA):
        link = InProcessLink.simulate(CONFIG, world, f"cuda-{device}", models.preset.patch)
        result = Navigator(link, models, models.fleet_alpha, config=config, device=device).run(path)
        assert result.log is not None and result.summary["rls"]["updates"] >= 1
        logs.append(result.log)
    # The first commands come from the same states; later ones may drift apart with rounding.
    np.testing.assert_allclose(logs[1].u[:3], logs[0].u[:3], atol=1e-2)
