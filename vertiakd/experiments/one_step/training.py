"""Training of the one-step MLP: the early-stopped one-step phase and the optional fine-tuning on
rollouts, and the validation split of the From Scratch trajectories."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vertiakd.config import DT, NEXT_STATE_DIM
from vertiakd.experiments.one_step.model import OneStepMLP
from vertiakd.experiments.one_step.scoring import segment_rollout
from vertiakd.experiments.one_step.settings import OneStepSettings
from vertiakd.fe_training import TrajectorySegments
from vertiakd.function_encoder import WorldTerrainFn, increment_targets, input_dim


@dataclass
class OneStepTraining:
    """A trained MLP and how its training went."""

    model: OneStepMLP
    # Per validation: step, phase (0 one-step, 1 rollouts), train loss (mean since the last), val loss.
    history: list[dict[str, float]]
    initial_val_loss: float  # one-step validation loss of the untrained model (normalised MSE)
    best_val_loss: float  # of the weights kept after the one-step phase
    best_step: int
    stopped_at: int  # steps taken in the one-step phase
    finetune: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass(frozen=True)
class _Transitions:
    x: Tensor
    u: Tensor
    elev: Tensor
    sem: Tensor
    y: Tensor

    @classmethod
    def of(cls, seg: TrajectorySegments) -> _Transitions:
        x = seg.x.flatten(0, 1)
        return cls(
            x,
            seg.u.flatten(0, 1),
            seg.elev.flatten(0, 1),
            seg.sem.flatten(0, 1),
            increment_targets(x, seg.x_next.flatten(0, 1)),
        )

    def take(self, rows: Tensor | slice) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.x[rows], self.u[rows], self.elev[rows], self.sem[rows], self.y[rows]


class BestWeights:
    """Early stopping on a validation loss: the weights of the best loss so far (from ``initial``, the
    untrained model's, at step 0), and whether ``patience`` validations in a row brought no gain."""

    def __init__(self, model: torch.nn.Module, initial: float, patience: int) -> None:
        self.loss, self.step, self.patience, self._stale = initial, 0, patience, 0
        self._state = copy.deepcopy(model.state_dict())

    def update(self, model: torch.nn.Module, loss: float, step: int) -> bool:
        """Keep ``model``'s weights if ``loss`` is the best yet; True when training should stop."""
        if loss < self.loss:
            self.loss, self.step, self._stale = loss, step, 0
            self._state = copy.deepcopy(model.state_dict())
            return False
        self._stale += 1
        return self._stale >= self.patience

    def restore(self, model: torch.nn.Module) -> None:
        """Load the kept weights into ``model``."""
        model.load_state_dict(self._state)


def _one_step_loss(model: OneStepMLP, data: _Transitions, batch: int = 4096) -> float:
    """The normalised one-step MSE over every transition of ``data``."""
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(data.x), batch):
            x, u, e, s, y = data.take(slice(i, i + batch))
            total += float(((model.normalized(x, u, e, s) - (y - model.y_mean) / model.y_std) ** 2).sum())
    return total / (len(data.x) * NEXT_STATE_DIM)


def validation_split(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) indices of ``n`` trajectories: a seeded ``fraction`` of them (at least one,
    leaving at least one) for validation."""
    if n < 2:
        raise ValueError(f"need at least 2 From Scratch trajectories to hold some back, got {n}")
    order = np.random.default_rng(seed).permutation(n)
    n_val = min(n - 1, max(1, round(fraction * n)))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def train_one_step(
    train: TrajectorySegments,
    val: TrajectorySegments,
    settings: OneStepSettings,
    terrain_fn: WorldTerrainFn | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    dt: float = DT,
) -> OneStepTraining:
    """Train :class:`OneStepMLP` on every transition of the ``train`` segments, early-stopped on the one-
    step loss of the ``val`` segments; with ``settings.finetune_steps`` > 0 (needs ``terrain_fn``), then
    on rollouts (see the package docstring). ``progress(step, steps, loss)`` after each step."""
    if settings.finetune_steps and terrain_fn is None:
        raise ValueError("rollout fine-tuning needs the terrain function")
    if train.x.shape[-1] != val.x.shape[-1] or train.feature_shape != val.feature_shape:
        raise ValueError("training and validation segments disagree on the state width or terrain shape")
    start = time.perf_counter()
    history = (train.x.shape[-1] - input_dim(0)) // 2
    data, held = _Transitions.of(train), _Transitions.of(val)
    with torch.random.fork_rng():
        torch.manual_seed(settings.seed)
        model = OneStepMLP(train.feature_shape, history, settings.hidden, settings.terrain_dim)
    model.fit_normalization(data.x, data.y, data.elev, data.sem)
    gen = torch.Generator().manual_seed(settings.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, settings.steps, settings.lr / 10)

    initial = _one_step_loss(model, held)
    keep = BestWeights(model, initial, settings.patience)
    log: list[dict[str, float]] = []
    since, step = [], 0
    for step in range(1, settings.steps + 1):
        x, u, e, s, y = data.take(torch.randint(len(data.x), (settings.batch,), generator=gen))
        loss = ((model.normalized(x, u, e, s) - (y - model.y_mean) / model.y_std) ** 2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        since.append(float(loss.detach()))
        if progress is not None:
            progress(step, settings.steps + settings.finetune_steps, since[-1])
        if step % settings.eval_every == 0 or step == settings.steps:
            val_loss = _one_step_loss(model, held)
            log.append({"step": step, "phase": 0, "train_loss": float(np.mean(since)), "val_loss": val_loss})
            since = []
            if keep.update(model, val_loss, step):
                break
    keep.restore(model)
    result = OneStepTraining(model, log, initial, keep.loss, keep.step, step)
    if settings.finetune_steps and terrain_fn is not None:
        result.finetune = _finetune(model, train, val, settings, terrain_fn, log, progress, dt)
    model.eval()
    result.seconds = time.perf_counter() - start
    return result


def _finetune(
    model: OneStepMLP,
    train: TrajectorySegments,
    val: TrajectorySegments,
    settings: OneStepSettings,
    terrain_fn: WorldTerrainFn,
    log: list[dict[str, float]],
    progress: Callable[[int, int, float], None] | None,
    dt: float,
) -> dict[str, Any]:
    """Adam on the x_{t+1} MSE (each component over its standard deviation in the training data) of
    ``finetune_horizon``-step rollouts from random offsets of the training segments, terrain re-read at
    the predicted poses; validated on the rollouts from every non-overlapping segment start of ``val``,
    the best weights (the one-step model's included) kept."""
    k = min(settings.finetune_horizon, train.horizon)
    scale = train.x_next.flatten(0, 1).std(0).clamp_min(1e-4)
    starts = np.arange(0, val.horizon - k + 1, k)
    val_k = _offset_segments(val, np.repeat(np.arange(len(val)), len(starts)), np.tile(starts, len(val)), k)

    def rollout_loss(seg: TrajectorySegments) -> Tensor:
        pred = segment_rollout(model, seg, terrain_fn, k, dt).x_next
        return ((pred - seg.x_next.to(pred)) / scale).square().mean()

    with torch.no_grad():
        initial = float(rollout_loss(val_k))
    keep = BestWeights(model, initial, settings.patience)
    gen = torch.Generator().manual_seed(settings.seed + 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.finetune_lr)
    since = []
    for step in range(1, settings.finetune_steps + 1):
        traj = torch.randint(len(train), (settings.finetune_batch,), generator=gen).numpy()
        offset = torch.randint(train.horizon - k + 1, (settings.finetune_batch,), generator=gen).numpy()
        loss = rollout_loss(_offset_segments(train, traj, offset, k))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        since.append(float(loss.detach()))
        if progress is not None:
            progress(settings.steps + step, settings.steps + settings.finetune_steps, since[-1])
        if step % settings.eval_every == 0 or step == settings.finetune_steps:
            with torch.no_grad():
                val_loss = float(rollout_loss(val_k))
            log.append({"step": step, "phase": 1, "train_loss": float(np.mean(since)), "val_loss": val_loss})
            since = []
            if keep.update(model, val_loss, step):
                break
    keep.restore(model)
    return {
        "horizon": k,
        "initial_val_loss": initial,
        "best_val_loss": keep.loss,
        "best_step": keep.step,
        "stopped_at": step,
    }


def _offset_segments(
    seg: TrajectorySegments, traj: np.ndarray, offset: np.ndarray, length: int
) -> TrajectorySegments:
    """Sub-segments of ``length`` steps: segment ``traj[i]`` from step ``offset[i]``."""
    t = torch.from_numpy(traj)[:, None]
    idx = torch.from_numpy(offset)[:, None] + torch.arange(length)
    return TrajectorySegments(
        seg.x[t, idx],
        seg.u[t, idx],
        seg.x_next[t, idx],
        seg.poses[t, idx],
        tuple(seg.world_ids[i] for i in traj.tolist()),
        seg.elev[t, idx],
        seg.sem[t, idx],
    )
