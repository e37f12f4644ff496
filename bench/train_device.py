"""Training steps per second of each trainer at a preset's model sizes, on every device this machine has:
the CPU, and the first CUDA device when torch sees one (``--device`` of ``vertiakd train``).

The inputs are synthetic at the preset's shapes (patches, windows, function-encoder segments), so the
figures measure the trainers, not a dataset: the autoencoders (one kind each) on random patches, the
mobility encoder on random windows of a five-vehicle, three-world fleet, the function encoder on random
segments with a terrain function that returns random feature maps (the real one crops and encodes on
the CPU, which this leaves out). A step's time is the difference between runs of 2N and N steps, over
N, so set-up is not counted; the median of ``REPEATS`` such differences is reported.

Preset: ``$VERTIAKD_BENCH_PRESET`` (default ``paper``); ``$VERTIAKD_BENCH_REPEATS`` (default 3).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from vertiakd.autoencoder import train_autoencoder
from vertiakd.config import Preset, preset
from vertiakd.fe_training import TrajectorySegments, train_function_encoder
from vertiakd.function_encoder import input_dim
from vertiakd.triplets import train_mobility_encoder
from vertiakd.windows import TOKEN_DIM, WindowDataset

PRESET_ENV = "VERTIAKD_BENCH_PRESET"
REPEATS_ENV = "VERTIAKD_BENCH_REPEATS"
STEPS = {"autoencoder_elevation": 8, "autoencoder_rgb": 8, "mobility_encoder": 8, "function_encoder": 4}


def _patches(cfg: Preset, kind: str, n: int = 256) -> np.ndarray:
    rng, s = np.random.default_rng(0), cfg.patch.size
    if kind == "elevation":
        return rng.normal(0.0, 0.2, (n, s, s)).astype(np.float32)
    return rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8)


def _windows(cfg: Preset, vehicles: int = 5, worlds: int = 3, per_episode: int = 300) -> WindowDataset:
    rng, length = np.random.default_rng(1), cfg.encoder.window
    episodes = vehicles * worlds * 2
    n = episodes * per_episode
    c, h, w = cfg.autoencoder.feature_shape
    starts = np.concatenate(
        [e * per_episode + np.arange(0, per_episode - length, 8) for e in range(episodes)]
    )
    episode_of = starts // per_episode
    return WindowDataset(
        tokens=torch.randn(n, TOKEN_DIM),
        terrain=torch.randn(n, 2 * c * h * w),
        episode=np.repeat(np.arange(episodes), per_episode),
        starts=starts.astype(np.int64),
        config=torch.from_numpy(rng.uniform(0, 1, (vehicles, 3)).astype(np.float32))[
            episode_of // (2 * worlds)
        ],
        vehicle=(episode_of // (2 * worlds)).astype(np.int64),
        world=((episode_of // 2) % worlds).astype(np.int64),
        window=length,
        vehicle_names=tuple(f"v{i}" for i in range(vehicles)),
        world_names=tuple(f"w{i}" for i in range(worlds)),
    )


def _segments(cfg: Preset, m: int) -> TrajectorySegments:
    fe, (c, h, w) = cfg.function_encoder, cfg.autoencoder.feature_shape
    t = fe.rollout_steps
    return TrajectorySegments(
        x=torch.randn(m, t, input_dim(fe.history)) * 0.1,
        u=torch.rand(m, t, 2) * 2 - 1,
        x_next=torch.randn(m, t, 6) * 0.05,
        poses=torch.randn(m, t, 6),
        world_ids=("w0",) * m,
        elev=torch.randn(m, t, c, h, w),
        sem=torch.randn(m, t, c, h, w),
    )


def _trainer(cfg: Preset, name: str, device: torch.device) -> Callable[[int], None]:
    """A function that trains ``name`` for the given number of steps on ``device``."""
    if name.startswith("autoencoder"):
        kind = name.removeprefix("autoencoder_")
        patches = _patches(cfg, kind)
        return lambda steps: train_autoencoder(
            patches,
            kind,
            cfg.autoencoder.model_copy(update={"steps": steps}),
            cfg.patch,
            seed=0,
            device=device,
        )
    if name == "mobility_encoder":
        windows = _windows(cfg)
        return lambda steps: train_mobility_encoder(
            windows,
            cfg.encoder.model_copy(
                update={"max_iters": steps, "eval_every": 10 * steps, "pool_refresh": 10 * steps}
            ),
            seed=0,
            device=device,
        )
    fe = cfg.function_encoder
    groups = {str(k): _segments(cfg, 2 * fe.traj_per_descriptor) for k in range(fe.descriptors_per_step)}
    c, h, w = cfg.autoencoder.feature_shape

    def terrain(world_ids: Any, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.randn(poses.shape[0], c, h, w), torch.randn(poses.shape[0], c, h, w)

    return lambda steps: train_function_encoder(
        groups, terrain, fe.model_copy(update={"steps": steps}), seed=0, device=device
    )


def _step_s(train: Callable[[int], None], steps: int, device: torch.device) -> float:
    def timed(n: int) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        train(n)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    return max(timed(2 * steps) - timed(steps), 0.0) / steps


def run() -> dict[str, Any]:
    cfg = preset(os.environ.get(PRESET_ENV, "paper"))
    repeats = int(os.environ.get(REPEATS_ENV, "3"))
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    rows: dict[str, dict[str, Any]] = {}
    for device in devices:
        for name, steps in STEPS.items():
            train = _trainer(cfg, name, device)
            train(1)  # warm-up: kernels, allocator, lazy imports
            seconds = [_step_s(train, steps, device) for _ in range(repeats)]
            median = statistics.median(seconds)
            rows[f"{device.type}/{name}"] = {
                "step_ms": round(median * 1e3, 2),
                "steps_per_s": round(1 / median, 2) if median > 0 else None,
                "step_ms_each": [round(s * 1e3, 2) for s in seconds],
            }
    return {
        "preset": cfg.name,
        "threads": torch.get_num_threads(),
        "devices": [torch.cuda.get_device_name(0) if d.type == "cuda" else "cpu" for d in devices],
        "rows": rows,
    }
