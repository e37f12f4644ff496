"""Wall time of one function-encoder training step (paper Sec. IV-C), the quick pipeline's second
costliest stage: 2 descriptors x 12 segments, Eqn. 2 on 3, a 16-step rollout on the rest with the
terrain re-cropped and re-encoded at every predicted pose, then the backward pass.

Each measurement is a fresh process that trains ``STEPS`` steps on the library's stages (terrain
encoders, descriptor labels) and the dataset they were trained on, and reports the median step after
``WARMUP`` steps. With ``$VERTIAKD_BENCH_BASELINE`` set to a checkout of another commit (``git worktree
add /tmp/base COMMIT``), the same measurement alternates between that tree and this one, ``REPEATS``
times each, and the figures include the median of the paired ratios: the side-by-side comparison a
code change needs on a machine whose speed drifts.

Library and data: ``$VERTIAKD_BENCH_BUNDLE`` (default the committed quick bundle) and
``$VERTIAKD_BENCH_DATA`` (default ``runs/quick/data``: ``vertiakd collect --out runs/quick/data``
re-collects it, see ``bundles/README.md``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

STEPS = 40
WARMUP = 5
REPEATS = 3
THREADS = 2
ROOT = Path(__file__).resolve().parents[1]


def _worker(bundle: str, data: str, steps: int) -> list[float]:
    """Per-step wall times (ms) of ``steps`` training steps, in whichever tree ``vertiakd`` imports from."""
    import torch

    from vertiakd.bundle import Bundle
    from vertiakd.dataset import Dataset
    from vertiakd.experiments.prediction import scratch_groups
    from vertiakd.fe_training import train_function_encoder
    from vertiakd.heap import retain_heap
    from vertiakd.library import TrainedModels
    from vertiakd.training_data import (
        MapTerrain,
        Rows,
        chunk_starts,
        descriptor_groups,
        log_features,
        training_windows,
    )

    retain_heap()
    torch.set_num_threads(THREADS)
    models = TrainedModels.from_bundle(Bundle.open(bundle))
    cfg = models.preset
    dataset = Dataset.load(data)
    feats = log_features(models.terrain, dataset.logs)
    # The encoder's training split, whose windows the descriptor labels belong to (as in train()).
    train_w, _ = training_windows(dataset.logs, feats, cfg).split(cfg.encoder.val_fraction, cfg.seed)
    rows = Rows.build(dataset.logs, feats, models.basis.history)
    fe = cfg.function_encoder.model_copy(update={"steps": steps})
    labels = models.descriptors.arrays["labels"]
    if len(labels) == len(train_w.starts):
        groups = descriptor_groups(
            rows, train_w.starts, labels, cfg.encoder.window, fe.rollout_steps, cfg.seed
        )
    else:
        # Not the library's dataset (the same seed collects other logs on another CPU): its windows have
        # no descriptor labels, so group them by world; a step costs the same on any groups.
        print(
            f"the dataset holds {len(train_w.starts)} training windows, the library labels {len(labels)}: "
            "grouping by world",
            file=sys.stderr,
        )
        starts = chunk_starts(train_w.starts, cfg.encoder.window, fe.rollout_steps)
        groups = scratch_groups(rows.segments(starts, fe.rollout_steps), fe.traj_per_descriptor)
    trainable = {k: g for k, g in groups.items() if len(g) >= fe.traj_per_descriptor}
    terrain = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    stamps = [time.perf_counter()]
    train_function_encoder(trainable, terrain, fe, cfg.seed, lambda *_: stamps.append(time.perf_counter()))
    return (np.diff(stamps) * 1e3).tolist()


def _measure(tree: Path, bundle: Path, data: Path) -> float:
    """Median step (ms) after the warm-up, from a fresh process importing ``vertiakd`` from ``tree``."""
    # -P: the script's own folder (bench/, with its server.py and sim.py) must not shadow the packages.
    out = subprocess.run(
        [sys.executable, "-P", str(Path(__file__).resolve()), str(bundle.resolve()), str(data.resolve())],
        env={**os.environ, "PYTHONPATH": str(tree)},
        cwd=tree,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(np.median(json.loads(out.stdout.strip().splitlines()[-1])[WARMUP:]))


def run() -> dict[str, Any]:
    # Imported here, not at the top: the worker runs this file under the other tree's packages.
    from bench.common import BASELINE_ENV, commit
    from bench.server import BUNDLE_ENV, DEFAULT_BUNDLE
    from bench.terrain import DATA_ENV, DEFAULT_DATA

    bundle = Path(os.environ.get(BUNDLE_ENV, DEFAULT_BUNDLE))
    data = Path(os.environ.get(DATA_ENV, DEFAULT_DATA))
    if not (data / "dataset.json").is_file():
        raise SystemExit(f"no dataset at {data}: run `vertiakd collect --out {data}` (see bundles/README.md)")
    baseline = os.environ.get(BASELINE_ENV)
    trees = {"this tree": ROOT} | ({"baseline": Path(baseline).resolve()} if baseline else {})
    medians: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(REPEATS):
        for name, tree in trees.items():
            medians[name].append(round(_measure(tree, bundle, data), 2))
    figures: dict[str, Any] = {
        "bundle_version": json.loads((bundle / "manifest.json").read_text())["version"],
        "commit": commit(ROOT),
        "steps": STEPS,
        "warmup": WARMUP,
        "threads": THREADS,
        "step_ms": {n: {"runs": m, "median": round(float(np.median(m)), 2)} for n, m in medians.items()},
    }
    if baseline:
        ratios = np.array(medians["this tree"]) / np.array(medians["baseline"])
        figures["baseline_commit"] = commit(trees["baseline"])
        figures["ratio_this_to_baseline"] = {
            "runs": [round(float(r), 3) for r in ratios],
            "median": round(float(np.median(ratios)), 3),
        }
    return figures


if __name__ == "__main__":
    print(json.dumps(_worker(sys.argv[1], sys.argv[2], STEPS)))
