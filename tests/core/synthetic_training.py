"""Synthetic training inputs at the quick preset's shapes, for tests that compare loss curves (several
processes, mixed precision): windows of vehicles whose transitions differ in scale, and function-encoder
segments over a terrain that depends on the pose alone."""

from __future__ import annotations

import numpy as np
import torch

from vertiakd.config import preset
from vertiakd.fe_training import TrajectorySegments, train_function_encoder
from vertiakd.function_encoder import input_dim
from vertiakd.triplets import train_mobility_encoder
from vertiakd.windows import TOKEN_DIM, WindowDataset

STEPS = 12


def windows() -> WindowDataset:
    cfg, gen, rng = preset("quick"), torch.Generator().manual_seed(3), np.random.default_rng(3)
    vehicles, worlds, per_episode, length = 4, 2, 120, cfg.encoder.window
    episodes = vehicles * worlds * 2  # two per vehicle and world: one can be held out
    starts = np.concatenate(
        [e * per_episode + np.arange(0, per_episode - length, 4) for e in range(episodes)]
    )
    episode = starts // per_episode
    vehicle = episode // (2 * worlds)
    configs = torch.from_numpy(rng.uniform(0, 1, (vehicles, 3)).astype(np.float32))
    # Each vehicle's transitions differ in scale, so that the triplets have something to separate.
    scale = torch.repeat_interleave(torch.linspace(0.5, 2.0, vehicles), 2 * worlds * per_episode)[:, None]
    return WindowDataset(
        tokens=torch.randn(episodes * per_episode, TOKEN_DIM, generator=gen) * scale,
        terrain=torch.randn(episodes * per_episode, 8, generator=gen),
        episode=np.repeat(np.arange(episodes), per_episode),
        starts=starts.astype(np.int64),
        config=configs[vehicle],
        vehicle=vehicle.astype(np.int64),
        world=((episode // 2) % worlds).astype(np.int64),
        window=length,
    )


SHAPE = (2, 4, 4)
_TERRAIN = torch.randn(2, 2 * int(np.prod(SHAPE)), generator=torch.Generator().manual_seed(5))


def terrain(world_ids, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature maps that depend on the pose alone, the same in every process."""
    f = torch.tanh(poses[:, :2] @ _TERRAIN).reshape(-1, 2, *SHAPE)
    return f[:, 0], f[:, 1]


def segments(m: int, seed: int) -> TrajectorySegments:
    gen, t = torch.Generator().manual_seed(seed), preset("quick").function_encoder.rollout_steps
    poses = torch.randn(m, t, 6, generator=gen)
    elev, sem = terrain(None, poses.reshape(-1, 6))
    return TrajectorySegments(
        x=torch.randn(m, t, input_dim(1), generator=gen) * 0.1,
        u=torch.rand(m, t, 2, generator=gen) * 2 - 1,
        x_next=torch.randn(m, t, 6, generator=gen) * 0.05,
        poses=poses,
        world_ids=("w",) * m,
        elev=elev.reshape(m, t, *SHAPE),
        sem=sem.reshape(m, t, *SHAPE),
    )


def curve(which: str, precision: str = "fp32") -> list[float]:
    """The loss of every step of a short training of ``encoder`` or ``function_encoder`` on synthetic data."""
    cfg = preset("quick")
    if which == "encoder":
        enc = cfg.encoder.model_copy(
            update={"max_iters": STEPS, "eval_every": 4, "pool_refresh": 6, "batch": 32}
        )
        data = windows()
        train, val = data.split(0.25, 0)
        return [
            h["loss"]
            for h in train_mobility_encoder(train, enc, seed=0, val=val, precision=precision).history
        ]
    fe = cfg.function_encoder.model_copy(update={"hidden": 16, "steps": STEPS, "descriptors_per_step": 2})
    groups = {str(k): segments(2 * fe.traj_per_descriptor, k) for k in range(3)}
    return train_function_encoder(groups, terrain, fe, seed=0, precision=precision).losses
