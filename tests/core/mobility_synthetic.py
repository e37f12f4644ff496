"""Synthetic window datasets with a known vehicle signal (in the transitions) and terrain signal (in the
terrain embeddings), shared by the mobility-representation tests."""

from __future__ import annotations

import numpy as np
import torch

from vertiakd.windows import WindowDataset


def synthetic_windows(
    vehicles: int = 3,
    worlds: int = 2,
    episodes: int = 3,
    rows: int = 40,
    window: int = 8,
    stride: int = 2,
    terrain_dim: int = 12,
    seed: int = 0,
) -> WindowDataset:
    """Every (vehicle, world) group has ``episodes`` episodes of ``rows`` transitions. A vehicle shifts
    the x_{t+1} part of its tokens by its own offset; a world sets the mean and spread of its terrain."""
    rng = np.random.default_rng(seed)
    vehicle_shift = rng.normal(0, 1.5, (vehicles, 6))
    world_mean = rng.normal(0, 2.0, (worlds, terrain_dim))
    world_spread = rng.uniform(0.3, 1.5, (worlds, terrain_dim))
    configs = rng.uniform(0, 1, (vehicles, 3))
    tokens, terrain, episode, starts, config, vehicle, world = [], [], [], [], [], [], []
    n = 0
    ep = 0
    for v in range(vehicles):
        for w in range(worlds):
            for _ in range(episodes):
                tok = rng.normal(0, 1, (rows, 16))
                tok[:, [0, 1, 2, 5]] = 0.0
                tok[:, 10:] += vehicle_shift[v]
                tokens.append(tok)
                terrain.append(world_mean[w] + world_spread[w] * rng.normal(0, 1, (rows, terrain_dim)))
                episode.append(np.full(rows, ep))
                s = np.arange(0, rows - window + 1, stride) + n
                starts.append(s)
                config.append(np.repeat(configs[v][None], len(s), axis=0))
                vehicle.append(np.full(len(s), v))
                world.append(np.full(len(s), w))
                n += rows
                ep += 1
    return WindowDataset(
        tokens=torch.tensor(np.concatenate(tokens), dtype=torch.float32),
        terrain=torch.tensor(np.concatenate(terrain), dtype=torch.float32),
        episode=np.concatenate(episode).astype(np.int64),
        starts=np.concatenate(starts).astype(np.int64),
        config=torch.tensor(np.concatenate(config), dtype=torch.float32),
        vehicle=np.concatenate(vehicle).astype(np.int64),
        world=np.concatenate(world).astype(np.int64),
        window=window,
        vehicle_names=tuple(f"v{i}" for i in range(vehicles)),
        world_names=tuple(f"w{i}" for i in range(worlds)),
    )
