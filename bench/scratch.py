"""Wall time of Table I's From Scratch trainings (``vertiakd eval prediction``) run one after the other
in this process on every core's torch threads, against side by side in worker processes at one thread
each (:func:`vertiakd.experiments.workers.run_jobs`).

``JOBS`` trainings of ``STEPS`` steps each (seeds 0, 1, ...), with the library's function encoder, on
as many trajectories of the dataset as Table I gives From Scratch; the two ways alternate ``REPEATS`` times
and the figures include the median of the paired ratios, since this machine's speed drifts. The side
by side wall time includes what the workers cost (spawning, importing, pickling the data over: about
10 s, whatever the steps); the training loops' own times (summed one after the other, the longest side
by side) leave it out.

Library and data: ``$VERTIAKD_BENCH_BUNDLE`` (default the committed quick bundle) and
``$VERTIAKD_BENCH_DATA`` (default ``runs/quick/data``: ``vertiakd collect --out runs/quick/data``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

JOBS = 2
STEPS = 100
REPEATS = 3


def _jobs(bundle: Path, data: Path) -> list[Any]:
    """Table I's From Scratch jobs for the dataset's logs as if they were one novel vehicle's: its
    ``eval.scratch_trajectories`` training windows (the encoder's split, seeded pick) cut into rollout
    segments and grouped by world."""
    from vertiakd.bundle import Bundle
    from vertiakd.dataset import Dataset
    from vertiakd.experiments.prediction import ScratchJob, scratch_groups
    from vertiakd.library import TrainedModels
    from vertiakd.training_data import MapTerrain, Rows, chunk_starts, log_features, training_windows

    models = TrainedModels.from_bundle(Bundle.open(bundle))
    cfg = models.preset
    dataset = Dataset.load(data)
    feats = log_features(models.terrain, dataset.logs)
    train_w, _ = training_windows(dataset.logs, feats, cfg).split(cfg.encoder.val_fraction, cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    starts = np.sort(rng.permutation(train_w.starts)[: cfg.eval.scratch_trajectories])
    fe = cfg.function_encoder.model_copy(update={"steps": STEPS})
    segments = Rows.build(dataset.logs, feats, models.basis.history).segments(
        chunk_starts(starts, cfg.encoder.window, fe.rollout_steps), fe.rollout_steps
    )
    groups = scratch_groups(segments, fe.traj_per_descriptor)
    terrain = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    return [ScratchJob("bench", f"scratch/seed{s}", s, groups, terrain, fe) for s in range(JOBS)]


def run() -> dict[str, Any]:
    from bench.common import commit
    from bench.server import BUNDLE_ENV, DEFAULT_BUNDLE
    from bench.terrain import DATA_ENV, DEFAULT_DATA
    from vertiakd.experiments.workers import run_jobs
    from vertiakd.heap import retain_heap

    bundle = Path(os.environ.get(BUNDLE_ENV, DEFAULT_BUNDLE))
    data = Path(os.environ.get(DATA_ENV, DEFAULT_DATA))
    if not (data / "dataset.json").is_file():
        raise SystemExit(f"no dataset at {data}: run `vertiakd collect --out {data}` (see bundles/README.md)")
    retain_heap()
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    jobs = _jobs(bundle, data)
    ways = {"one after the other": 1, "side by side": JOBS}
    seconds: dict[str, list[float]] = {name: [] for name in ways}
    # The training loops' own time: summed one after the other, the longest side by side.
    loops: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(REPEATS):
        for name, workers in ways.items():
            start = time.perf_counter()
            done = [result.seconds for _, result in run_jobs(jobs, workers)]
            seconds[name].append(round(time.perf_counter() - start, 2))
            if len(done) != JOBS:
                raise RuntimeError(f"{name}: {len(done)} of {JOBS} trainings came back")
            loops[name].append(round(sum(done) if workers == 1 else max(done), 2))
    ratios = np.array(seconds["side by side"]) / np.array(seconds["one after the other"])
    loop_ratios = np.array(loops["side by side"]) / np.array(loops["one after the other"])
    return {
        "commit": commit(Path(__file__).resolve().parents[1]),
        "jobs": JOBS,
        "steps": STEPS,
        "threads_in_this_process": threads,
        "threads_per_worker": max(1, threads // JOBS),
        "wall_s": {n: {"runs": s, "median": round(float(np.median(s)), 2)} for n, s in seconds.items()},
        "training_loops_s": {
            n: {"runs": s, "median": round(float(np.median(s)), 2)} for n, s in loops.items()
        },
        "ratio_side_by_side_to_one_after_the_other": {
            "runs": [round(float(r), 3) for r in ratios],
            "median": round(float(np.median(ratios)), 3),
        },
        "ratio_of_the_training_loops": {
            "runs": [round(float(r), 3) for r in loop_ratios],
            "median": round(float(np.median(loop_ratios)), 3),
        },
    }
