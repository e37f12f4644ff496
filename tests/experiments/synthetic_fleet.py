"""A synthetic fleet for the Table II baselines' tests: vehicles whose one-step response differs by two
known gains, as :class:`vertiakd.fe_training.TrajectorySegments` built by the project's own state
conventions, over flat terrain with constant features. Fast enough to train on in a unit test."""

from __future__ import annotations

import torch
from torch import Tensor

from vertiakd.config import DT
from vertiakd.fe_training import TrajectorySegments
from vertiakd.frames import compose, state_vector
from vertiakd.function_encoder import next_state, with_history

FEATURES = (1, 2, 2)  # (C, H, W) of the constant terrain features


def vehicle_segments(
    speed_gain: float, turn_gain: float, n: int, length: int, seed: int, history: int = 1
) -> TrajectorySegments:
    """``n`` segments of ``length`` steps of a vehicle whose speed relaxes towards ``speed_gain`` x the
    speed command (m/s) and whose yaw rate is ``turn_gain`` x steer x speed (rad/s), under smooth random
    controls. A bigger gain is a lighter, grippier vehicle."""
    gen = torch.Generator().manual_seed(seed)
    steps = length + history
    phase = torch.rand(n, 1, 2, generator=gen) * 6.28
    freq = 0.2 + torch.rand(n, 1, 2, generator=gen) * 0.6
    t = torch.arange(steps, dtype=torch.float32)[None, :, None]
    u = torch.sin(freq * t * DT * 6.28 + phase).clamp(-1, 1)
    u[..., 1] = 0.5 + 0.5 * u[..., 1]
    speed = torch.zeros(n)
    x_rows, x_next_rows = [], []
    for k in range(steps):
        new_speed = speed + 0.3 * (speed_gain * 2.0 * u[:, k, 1] - speed)
        yaw_rate = turn_gain * u[:, k, 0] * new_speed
        zero = torch.zeros(n)
        x_rows.append(state_vector(zero, zero, zero if k == 0 else x_next_rows[-1][:, 5] / DT, speed))
        x_next_rows.append(torch.stack([new_speed * DT, zero, zero, zero, zero, yaw_rate * DT], -1))
        speed = new_speed
    x = torch.stack(x_rows, 1)
    x_next = torch.stack(x_next_rows, 1)
    x_in = torch.stack([with_history(x[i], torch.zeros(steps, dtype=torch.int64), history) for i in range(n)])
    poses = [torch.zeros(n, 6)]
    for k in range(steps - 1):
        poses.append(compose(poses[-1], x_next[:, k]))
    pose = torch.stack(poses, 1)
    keep = slice(history, None)
    feats = torch.full((n, length, *FEATURES), 0.5)
    return TrajectorySegments(
        x_in[:, keep], u[:, keep], x_next[:, keep], pose[:, keep], ("flat",) * n, feats, feats.clone()
    )


def flat_terrain(world_ids, poses: Tensor) -> tuple[Tensor, Tensor]:
    """The constant features of :func:`vehicle_segments` at any pose."""
    feats = torch.full((poses.shape[0], *FEATURES), 0.5)
    return feats, feats.clone()


def fleet(n_per_vehicle: int = 48, length: int = 16) -> dict[str, TrajectorySegments]:
    """Four training vehicles at the corners of a gain box."""
    gains = {"a": (0.6, 0.5), "b": (0.6, 1.5), "c": (1.4, 0.5), "d": (1.4, 1.5)}
    return {
        vid: vehicle_segments(s, g, n_per_vehicle, length, seed=i)
        for i, (vid, (s, g)) in enumerate(gains.items())
    }


def check_consistent(seg: TrajectorySegments) -> None:
    """The state of each step follows from the increment before it (the conventions hold)."""
    after = next_state(seg.x_next[:, :-1], DT)
    assert torch.allclose(after[..., 6:], seg.x[:, 1:, 6:8], atol=1e-5)
