"""The vehicle client's MPPI and the fleet server's prior on every device this machine has: the CPU, and
the first CUDA device when torch sees one (``drive --device``, ``VERTIAKD_DEVICE`` of the server).

* ``mppi``: one control step of :class:`client.mppi.MPPI` with the client's dynamics
  (:class:`client.dynamics.FunctionEncoderDynamics`, traced, random weights at the preset's sizes) and
  :class:`client.costs.NavigationCost` on a 20 m s-curve, at K = 800, T = 20 (Verti-Bench's setting)
  and K = 256; ``set_map_ms`` is the terrain field's encoding of a new local map (once a metre).
* ``prior``: :meth:`vertiakd.prior.PriorEngine.prior` on a novel vehicle's one-minute log (600
  transitions recorded in the simulator, ``bench.server.novel_log``) with the committed quick bundle,
  whose sizes are the only trained ones here.

Medians of ``REPEATS`` calls after ``WARMUP``, each synchronised with the GPU. Preset of the MPPI
models: ``$VERTIAKD_BENCH_PRESET`` (default ``paper``).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from bench.mppi import client_dynamics
from bench.server import NOVEL_VEHICLE, novel_log
from client.costs import NavigationCost, ReferencePath
from client.mppi import MPPI, MPPIConfig
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.prior import PriorEngine

PRESET_ENV = "VERTIAKD_BENCH_PRESET"
BUNDLE = Path(__file__).resolve().parents[1] / "bundles" / "quick"
SAMPLES = (256, 800)
HORIZON = 20
WARMUP, REPEATS = 3, 15


def _median_ms(fn: Callable[[], object], device: torch.device) -> tuple[float, list[float]]:
    def once() -> float:
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return (time.perf_counter() - start) * 1e3

    for _ in range(WARMUP):
        once()
    times = [once() for _ in range(REPEATS)]
    return round(statistics.median(times), 2), [round(t, 2) for t in times]


def _mppi(preset_name: str, device: torch.device) -> dict[str, Any]:
    dynamics, set_map = client_dynamics(0, preset_name, device)
    cost = NavigationCost(ReferencePath.named("s-curve"), device=device)
    state = dynamics.pack(torch.zeros(6), torch.zeros(dynamics.basis.state_dim))
    cost.anchor(state)
    rows: dict[str, Any] = {"set_map_ms": _median_ms(set_map, device)[0]}
    for k in SAMPLES:
        config = MPPIConfig(samples=k, horizon=HORIZON, time_invariant_cost=True)
        controller = MPPI(dynamics, cost.running, cost.terminal, config)
        median, each = _median_ms(lambda c=controller: c.plan(state), device)
        rows[f"K{k}_T{HORIZON}"] = {"step_ms": median, "step_ms_each": each}
    return rows


def _prior(device: torch.device) -> dict[str, Any]:
    engine = PriorEngine.from_bundle(Bundle.open(BUNDLE), device)
    log, config = novel_log(), VehicleConfig.parse(NOVEL_VEHICLE)
    median, each = _median_ms(lambda: engine.prior(log, config), device)
    return {"prior_ms": median, "prior_ms_each": each, "transitions": len(log)}


def run() -> dict[str, Any]:
    preset_name = os.environ.get(PRESET_ENV, "paper")
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    rows = {}
    for device in devices:
        rows[f"{device.type}/mppi"] = _mppi(preset_name, device)
        rows[f"{device.type}/prior"] = _prior(device)
    return {
        "mppi_preset": preset_name,
        "prior_bundle": "bundles/quick",
        "threads": torch.get_num_threads(),
        "devices": [torch.cuda.get_device_name(0) if d.type == "cuda" else "cpu" for d in devices],
        "rows": rows,
    }
