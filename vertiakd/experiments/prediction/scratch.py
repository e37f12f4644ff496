"""From Scratch trainings: the jobs a vehicle needs (:class:`ScratchJob`, one per training seed, its
training groups by :func:`scratch_groups`), which :func:`vertiakd.experiments.workers.run_jobs` runs here
or in spawned worker processes. :class:`ScratchJob` is defined at module level here, so that a spawned
process unpickles it by this module's name."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vertiakd.config import FunctionEncoderConfig
from vertiakd.experiments.prediction.settings import PredictionSettings
from vertiakd.fe_training import TrainResult, TrajectorySegments, train_function_encoder
from vertiakd.function_encoder import ProgressFn
from vertiakd.training_data import MapTerrain


@dataclass(frozen=True)
class ScratchJob:
    """One From Scratch training (model ``key`` of vehicle ``vehicle_id``). Picklable, so it runs in a
    worker process (:func:`~vertiakd.experiments.workers.run_jobs`) as it does in this one."""

    vehicle_id: str
    key: str
    seed: int
    groups: dict[str, TrajectorySegments]
    terrain_fn: MapTerrain
    cfg: FunctionEncoderConfig

    @property
    def name(self) -> str:
        return f"{self.vehicle_id} From Scratch (seed {self.seed})"

    def run(self, progress: ProgressFn | None = None) -> TrainResult:
        return train_function_encoder(self.groups, self.terrain_fn, self.cfg, self.seed, progress)


def scratch_groups(segments: TrajectorySegments, least: int) -> dict[str, TrajectorySegments]:
    """From Scratch's training groups: its segments by world, a world with fewer than ``least`` segments
    joining the largest group (all in one group if no world has enough)."""
    ids = np.asarray(segments.world_ids)
    worlds, counts = np.unique(ids, return_counts=True)
    big = [str(w) for w, n in zip(worlds, counts, strict=True) if n >= least]
    if not big:
        return {"scratch": segments}
    largest = str(worlds[np.argmax(counts)])
    owner = {str(w): (str(w) if str(w) in big else largest) for w in worlds}
    return {
        g: segments.select(torch.from_numpy(np.flatnonzero([owner[w] == g for w in ids.tolist()])))
        for g in big
    }


def scratch_seeds(settings: PredictionSettings) -> dict[str, int]:
    """Model key -> training seed of each From Scratch basis: ``scratch`` for the run's own seed (the one
    plotted), ``scratch/seed{s}`` for the extra seeds."""
    seeds = [settings.seed + i for i in range(settings.scratch_seeds)]
    return {("scratch" if i == 0 else f"scratch/seed{s}"): s for i, s in enumerate(seeds)}
