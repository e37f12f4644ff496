"""Autoregressive rollouts of an increment model and Table I's errors and one-step R^2 of them, with the
zero-motion reference as an increment model."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from vertiakd.config import DT, NEXT_STATE_DIM
from vertiakd.experiments.common import OneStep
from vertiakd.fe_training import PredictionErrors, TrajectorySegments, pose_errors
from vertiakd.frames import compose, wrap_angle
from vertiakd.function_encoder import (
    Rollout,
    TerrainFn,
    WorldTerrainFn,
    advance,
    increment_targets,
    initial_state,
)

_DYAW = 5
# (x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> increment y (N, 6) (m, rad)
IncrementModel = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]


def rollout_model(
    model: IncrementModel,
    x0: Tensor,
    pose0: Tensor,
    u_seq: Tensor,
    terrain_fn: TerrainFn,
    terrain0: tuple[Tensor, Tensor] | None = None,
    dt: float = DT,
) -> Rollout:
    """Autoregressive T-step prediction of an increment model, step for step as
    :func:`vertiakd.function_encoder.rollout` steps a basis: x_{t+1} = s0 + model(x_in, u_t, terrain),
    the world pose composed with :func:`vertiakd.frames.compose`, the next state input formed by
    :func:`vertiakd.function_encoder.advance`, terrain re-read at the (detached) predicted pose
    (``terrain0`` may supply the first step's). x0 (N, 8 + 2H), pose0 (N, 6), u_seq (N, T, 2).

    A model with memory of its own earlier inputs (a sequence model, e.g. the AnyCar baseline) has a
    ``begin_rollout(n)`` method, called with the batch size before the first step of every rollout."""
    if u_seq.ndim != 3 or u_seq.shape[0] != x0.shape[0] or u_seq.shape[1] < 1:
        raise ValueError(f"u_seq must be (N={x0.shape[0]}, T >= 1, 2), got {tuple(u_seq.shape)}")
    begin = getattr(model, "begin_rollout", None)
    if begin is not None:
        begin(x0.shape[0])
    x, pose = x0, pose0
    preds, poses = [], [pose0]
    for t in range(u_seq.shape[1]):
        elev, sem = terrain0 if t == 0 and terrain0 is not None else terrain_fn(pose.detach())
        x_next = initial_state(x) + model(x, u_seq[:, t], elev, sem).to(x)
        pose = compose(pose, x_next.to(pose))
        x = advance(x, x_next, dt)
        preds.append(x_next)
        poses.append(pose)
    return Rollout(torch.stack(preds, 1), torch.stack(poses, 1))


def segment_rollout(
    model: IncrementModel, w: TrajectorySegments, terrain_fn: WorldTerrainFn, horizon: int, dt: float
) -> Rollout:
    """A rollout of ``horizon`` steps from the true start of every segment with its recorded controls."""

    def terrain(poses: Tensor) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            return terrain_fn(w.world_ids, poses)

    return rollout_model(
        model, w.x[:, 0], w.poses[:, 0], w.u[:, :horizon], terrain, (w.elev[:, 0], w.sem[:, 0]), dt
    )


def window_errors(
    model: IncrementModel,
    windows: TrajectorySegments,
    terrain_fn: WorldTerrainFn,
    horizon: int | None = None,
    batch: int = 256,
    dt: float = DT,
) -> PredictionErrors:
    """Table I's errors of an increment model, as :func:`vertiakd.fe_training.prediction_errors`
    forms them for a basis: x_{t+1} against the truth (dyaw wrapped), the pose after each step relative
    to the start pose (:func:`vertiakd.fe_training.pose_errors`), and the forward travel. ``dt``:
    the step the next state's rates are formed with (the basis' ``dt``)."""
    horizon = windows.horizon if horizon is None else horizon
    if not 1 <= horizon <= windows.horizon:
        raise ValueError(f"horizon must be in [1, {windows.horizon}] (the window length), got {horizon}")
    step_sq, pose_sq, travel = [], [], []
    with torch.no_grad():
        for i in range(0, len(windows), batch):
            w = windows.select(slice(i, i + batch))
            out = segment_rollout(model, w, terrain_fn, horizon, dt)
            truth = w.x_next[:, :horizon].to(out.x_next)
            err = out.x_next - truth
            err = torch.cat([err[..., :_DYAW], wrap_angle(err[..., _DYAW:])], -1)
            pose = pose_errors(w.poses[:, :horizon].to(out.poses), truth.to(out.poses), out.poses[:, 1:])
            step_sq.append(err.square().double().numpy())
            pose_sq.append(pose.square().double().numpy())
            travel.append(torch.stack([out.x_next[..., 0].sum(1), truth[..., 0].sum(1)], -1).double().numpy())
    return PredictionErrors(*(np.concatenate(a) for a in (step_sq, pose_sq, travel)))


def zero_increment(x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
    """No motion, roll and pitch held: Table I's alpha = 0 reference as an increment model."""
    return x.new_zeros(x.shape[0], NEXT_STATE_DIM)


def one_step_r2(model: IncrementModel, windows: TrajectorySegments, batch: int = 4096) -> list[float]:
    """(6,) teacher-forced one-step R^2 of each increment component on every transition of ``windows``,
    by Table I's formula (:class:`vertiakd.experiments.common.OneStep`)."""
    x, u = windows.x.flatten(0, 1), windows.u.flatten(0, 1)
    elev, sem = windows.elev.flatten(0, 1), windows.sem.flatten(0, 1)
    with torch.no_grad():
        pred = torch.cat(
            [
                model(x[i : i + batch], u[i : i + batch], elev[i : i + batch], sem[i : i + batch])
                for i in range(0, len(x), batch)
            ]
        )
    y = increment_targets(x, windows.x_next.flatten(0, 1)).to(pred)
    return OneStep(pred.unsqueeze(-1), y).r2(torch.ones(1))
