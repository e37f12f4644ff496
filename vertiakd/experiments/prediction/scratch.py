"""From Scratch trainings: the jobs a vehicle needs (:class:`ScratchJob`, one per training seed, its
training groups by :func:`scratch_groups`) and :func:`train_scratch`, which runs them here or in spawned
worker processes. What a worker unpickles (:class:`ScratchJob`, :func:`_train_in_worker`) is defined at
module level here, so that a spawned process imports it by this module's name."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from rich.progress import Progress

from vertiakd.config import FunctionEncoderConfig
from vertiakd.experiments.prediction.settings import PredictionSettings
from vertiakd.fe_training import TrainResult, TrajectorySegments, train_function_encoder
from vertiakd.function_encoder import ProgressFn
from vertiakd.heap import retain_heap
from vertiakd.training_data import MapTerrain


@dataclass(frozen=True)
class ScratchJob:
    """One From Scratch training (model ``key`` of vehicle ``vehicle_id``). Picklable, so it runs in a
    worker process (:func:`train_scratch`) as it does in this one."""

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


def _progress_sink(progress: Progress | None, job: ScratchJob) -> ProgressFn | None:
    """A training progress callback that shows ``job`` as its own task of ``progress``."""
    if progress is None:
        return None
    task = progress.add_task(job.name, total=job.cfg.steps)

    def on_step(done: int, total: int, loss: float) -> None:
        progress.update(task, completed=done, description=f"{job.name} loss {loss:.4f}")

    return on_step


def _train_in_worker(job: ScratchJob, threads: int, queue: Any) -> TrainResult:
    """A worker process's From Scratch training on ``threads`` torch threads, its progress sent to
    ``queue`` as (vehicle id, model key, steps done, total steps, loss) every 10 steps and at the end."""
    torch.set_num_threads(threads)
    retain_heap()

    def on_step(done: int, total: int, loss: float) -> None:
        if done % 10 == 0 or done == total:
            queue.put((job.vehicle_id, job.key, done, total, loss))

    return job.run(on_step)


def train_scratch(
    jobs: Sequence[ScratchJob], workers: int, progress: Progress | None = None
) -> Iterator[tuple[ScratchJob, TrainResult]]:
    """Train every From Scratch job, yielding each with its result as it completes.

    With ``workers`` > 1 the jobs run in that many spawned processes, the torch threads of this process
    shared out between them (at least one each): a training step gains little from a second thread, and
    two trainings side by side took 0.563 of the time of the same two one after the other (``python -m
    bench scratch``). A job's result does not depend on where it ran, given the same number of threads.
    With ``workers`` <= 1 they run here one after the other.
    """
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield job, job.run(_progress_sink(progress, job))
        return
    threads = max(1, torch.get_num_threads() // workers)
    sinks = {(j.vehicle_id, j.key): _progress_sink(progress, j) for j in jobs}
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()

        def drain() -> None:
            while not queue.empty():
                vid, key, done, total, loss = queue.get()
                sink = sinks[(vid, key)]
                if sink is not None:
                    sink(done, total, loss)

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            futures = {pool.submit(_train_in_worker, job, threads, queue): job for job in jobs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                drain()
                for future in done:
                    yield futures[future], future.result()
            drain()
