"""The training fleet's data as the baselines' tasks (:func:`fleet_tasks`): one set of segments per
training vehicle, with the library's terrain features, the same logs VertiAKD was trained on."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from vertiakd.dataset import Dataset
from vertiakd.fe_training import TrajectorySegments
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.training_data import MapTerrain, Rows, log_features


def episode_chunks(episode: np.ndarray, length: int) -> np.ndarray:
    """Starts (M,) of non-overlapping runs of ``length`` rows that stay inside one episode, for the rows'
    episode ids (N,) (consecutive rows of an episode are consecutive transitions)."""
    if episode.ndim != 1 or length < 1:
        raise ValueError(f"episode must be (N,) and length >= 1, got {episode.shape} and {length}")
    first = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[first[1:], len(episode)]
    return np.concatenate(
        [np.arange(s, e - length + 1, length) for s, e in zip(first, ends, strict=True)] or [np.zeros(0)]
    ).astype(np.int64)


def fleet_tasks(
    dataset: Dataset, models: TrainedModels, length: int, max_segments: int, seed: int
) -> tuple[dict[str, TrajectorySegments], MapTerrain]:
    """Each training vehicle's segments of ``length`` transitions (at most ``max_segments``, a seeded
    subsample), with the library's state history and terrain features, and the terrain function of the
    fleet's worlds. Refuses a dataset whose logs name no vehicle or that holds fewer than two."""
    cfg = models.preset
    by_vehicle: dict[str, list[Log]] = defaultdict(list)
    for log in dataset.logs:
        if not log.meta.vehicle_id:
            raise ValueError(f"a log of world {log.meta.world_id} names no vehicle: cannot form tasks")
        by_vehicle[log.meta.vehicle_id].append(log)
    if len(by_vehicle) < 2:
        raise ValueError(f"the fleet dataset holds {len(by_vehicle)} vehicle(s); meta-learning needs >= 2")
    rng = np.random.default_rng(seed)
    tasks = {}
    for vid, logs in sorted(by_vehicle.items()):
        rows = Rows.build(logs, log_features(models.terrain, logs), models.basis.history)
        offsets = np.cumsum([0, *(len(log) for log in logs)])
        starts = np.concatenate(
            [episode_chunks(log.episode, length) + off for log, off in zip(logs, offsets, strict=False)]
        )
        if len(starts) == 0:
            raise ValueError(f"vehicle {vid} has no episode of {length} transitions")
        if len(starts) > max_segments:
            starts = np.sort(rng.choice(starts, max_segments, replace=False))
        tasks[vid] = rows.segments(starts, length)
    terrain = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    return tasks, terrain
