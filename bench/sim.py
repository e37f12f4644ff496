"""Collection speed: simulated seconds per wall second on one core while recording patches.

The figure that matters is ``real_time_factor``: the median over repeats of recording exploration
(physics, per-class friction, state extraction and both patches at 10 Hz) in one process with one
torch thread. Target: at least 20.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch

from sim.collect import CollectJob, record
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from vertiakd.config import VehicleConfig, preset

SIM_SECONDS = 60.0
REPEATS = 3


def run() -> dict[str, Any]:
    torch.set_num_threads(1)
    out: dict[str, Any] = {"sim_seconds_per_repeat": SIM_SECONDS, "repeats": REPEATS, "presets": {}}
    for name in ("quick", "paper"):
        cfg = preset(name)
        per_world = {}
        for world_text in ("1:low", "3:high"):
            world = generate(WorldSpec.parse(world_text))
            vehicle = VehicleConfig.parse("1.0,0.75,1.2")
            rtfs = []
            for rep in range(REPEATS):
                sim = VehicleSim(vehicle, world, cfg.patch)
                job = CollectJob(
                    vehicle, "bench", world.spec, SIM_SECONDS / 60, rep, cfg.collect.episode_seconds
                )
                start = time.perf_counter()
                log = record(sim, job, cfg.patch)
                wall = time.perf_counter() - start
                rtfs.append(log.duration / wall)
            per_world[world.spec.world_id] = {
                "rtf_median": round(statistics.median(rtfs), 2),
                "rtf_all": [round(r, 2) for r in rtfs],
            }
        out["presets"][name] = {"patch": f"{cfg.patch.size}x{cfg.patch.size}", "worlds": per_world}
    quick = out["presets"]["quick"]["worlds"]
    out["real_time_factor"] = round(statistics.median(w["rtf_median"] for w in quick.values()), 2)
    out["target"] = 20
    return out
