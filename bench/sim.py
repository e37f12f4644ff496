"""Collection speed: simulated seconds per wall second on one core while recording patches.

The figure that matters is ``real_time_factor``: the median over repeats of recording exploration
(physics with the tyre planes and blurred friction placed every physics step, state extraction and
both patches at 10 Hz) in one process with one
torch thread, in simulated seconds per wall second. Target: at least 20. On a shared machine the wall
figure drops with the load, so ``real_time_factor_cpu`` (per second of this process's CPU time) and
the load average are recorded beside it.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import torch

from sim.collect import CollectJob, record
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from sim.vehicle import SIMULATOR
from vertiakd.config import VehicleConfig, preset

SIM_SECONDS = 60.0
REPEATS = 3


def run() -> dict[str, Any]:
    torch.set_num_threads(1)
    out: dict[str, Any] = {
        "simulator": SIMULATOR,
        "sim_seconds_per_repeat": SIM_SECONDS,
        "repeats": REPEATS,
        "presets": {},
    }
    for name in ("quick", "paper"):
        cfg = preset(name)
        per_world = {}
        for world_text in ("1:low", "3:high"):
            world = generate(WorldSpec.parse(world_text))
            vehicle = VehicleConfig.parse("1.0,0.75,1.2")
            rtfs, cpu_rtfs = [], []
            for rep in range(REPEATS):
                sim = VehicleSim(vehicle, world, cfg.patch)
                job = CollectJob(
                    vehicle, "bench", world.spec, SIM_SECONDS / 60, rep, cfg.collect.episode_seconds
                )
                start, cpu_start = time.perf_counter(), time.process_time()
                log = record(sim, job, cfg.patch)
                rtfs.append(log.duration / (time.perf_counter() - start))
                cpu_rtfs.append(log.duration / (time.process_time() - cpu_start))
            per_world[world.spec.world_id] = {
                "rtf_median": round(statistics.median(rtfs), 2),
                "rtf_cpu_median": round(statistics.median(cpu_rtfs), 2),
                "rtf_all": [round(r, 2) for r in rtfs],
            }
        out["presets"][name] = {"patch": f"{cfg.patch.size}x{cfg.patch.size}", "worlds": per_world}
    quick = out["presets"]["quick"]["worlds"]
    out["real_time_factor"] = round(statistics.median(w["rtf_median"] for w in quick.values()), 2)
    out["real_time_factor_cpu"] = round(statistics.median(w["rtf_cpu_median"] for w in quick.values()), 2)
    out["load_average_1min"] = os.getloadavg()[0]
    out["target"] = 20
    return out
