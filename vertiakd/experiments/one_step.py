"""``vertiakd study one-step``: does the function-encoder basis family cap Table I's accuracy?

A one-step model from outside that family, trained on the very data of Table I's From Scratch function
encoder and scored on the very held-out windows, with the same metric:

* **Model** (:class:`OneStepMLP`): an MLP, two hidden layers of 128 SiLU units, from the normalised
  state input with history (:func:`vertiakd.function_encoder.with_history`, the width of the bundle's
  basis), the control u_t and a fused terrain feature (the elevation and semantic feature maps at the
  vehicle's pose, each channel z-scored, flattened together and projected linearly to ``terrain_dim``
  features, learnt with the rest) to the normalised increment ``y = x_{t+1} - s0 = [dx, dy, dz,
  droll, dpitch, dyaw]`` (:func:`vertiakd.function_encoder.increment_targets`). No basis, no
  coefficients, no ODE: it predicts the increment directly.
* **Data** (:func:`vertiakd.experiments.prediction.prepare_vehicle`, the split Table I makes): the novel
  vehicle's From Scratch trajectories (preset: 400 of 64 steps). About a tenth of them, whole
  trajectories, are held back for early stopping; the rest give one-step transitions.
* **Training** (:func:`train_one_step`): Adam on the one-step MSE of the normalised increment, batches
  drawn with a seeded generator, cosine decay to a tenth of the step, the validation loss every
  ``eval_every`` steps, the best weights kept, stopped after ``patience`` evaluations without a gain.
  Optionally (``finetune_steps`` > 0) a second phase on the loss the function encoder trains on: the
  x_{t+1} MSE of ``finetune_horizon``-step rollouts, each component over its standard deviation, terrain
  re-read at the predicted poses.
* **Scoring** (:func:`window_errors`): ``horizon``-step autoregressive rollouts (:func:`rollout_model`)
  from the true start of every held-out window with its recorded controls, terrain re-read at the
  predicted poses, in a :class:`vertiakd.fe_training.PredictionErrors`; pose MSE over the horizon
  and over its first quarter, per-component teacher-forced one-step R^2 on the held-out transitions.

With a Table I ``results.json`` of the same bundle, the numbers are set beside that vehicle's VertiAKD
(configuration given, adaptation trajectories), best retained descriptor and From Scratch rows, with
paired differences over the windows, after checking that the windows are Table I's: the same split
settings, the same evaluation episodes, and the zero-motion reference (which depends on the windows
alone) reproduced window by window.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vertiakd.bundle import Bundle
from vertiakd.config import CONTROL_DIM, DT, NEXT_STATE_DIM, VehicleConfig
from vertiakd.dataset import read_manifest
from vertiakd.experiments.common import OneStep, paired_difference
from vertiakd.experiments.prediction import (
    PredictionSettings,
    PreparedVehicle,
    prepare_vehicle,
    shorter_horizons,
)
from vertiakd.experiments.worlds import require_this_simulator
from vertiakd.fe_training import PredictionErrors, TrajectorySegments, pose_errors
from vertiakd.frames import compose, wrap_angle
from vertiakd.function_encoder import (
    Rollout,
    TerrainFn,
    WorldTerrainFn,
    advance,
    increment_targets,
    initial_state,
    input_dim,
)
from vertiakd.prior import PriorEngine

COMPONENTS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")  # increment_targets' columns (m, rad)
_DYAW = 5
# (x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> increment y (N, 6) (m, rad)
IncrementModel = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]
# The prediction settings the held-out windows (and the From Scratch trajectories) depend on.
SPLIT_KEYS: tuple[str, ...] = (
    "seed",
    "horizon",
    "adapt_trajectories",
    "adapt_minutes",
    "scratch_trajectories",
    "heldout_windows",
)
# Table I's rows set beside the MLP: model key -> what the report calls it (descriptor: filled in).
TABLE1_KEYS = {
    "vertiakd/c/trajectories": "VertiAKD (config given, adaptation trajectories)",
    "best_retained": "Best retained descriptor",
    "scratch": "From Scratch",
    "oracle_alpha": "Fleet basis, alpha fitted on the held-out windows",
    "zero_motion": "Zero motion (alpha = 0)",
}


# --- Settings --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OneStepSettings:
    """The MLP and its training."""

    steps: int = 8000  # most Adam steps of the one-step phase
    batch: int = 256  # transitions per step
    lr: float = 1e-3
    hidden: int = 128  # width of both hidden layers
    terrain_dim: int = 32  # fused terrain features
    val_fraction: float = 0.1  # From Scratch trajectories held back for early stopping
    eval_every: int = 200  # steps between validation losses
    patience: int = 10  # validation losses without a gain before training stops
    seed: int = 0  # initialisation, batch draws and the validation split
    # Optional second phase on the function encoder's own loss (rollouts of finetune_horizon steps).
    finetune_steps: int = 0
    finetune_horizon: int = 16
    finetune_batch: int = 32  # rollout segments per step
    finetune_lr: float = 3e-4

    def __post_init__(self) -> None:
        positive: tuple[str, ...] = ("steps", "batch", "hidden", "terrain_dim", "eval_every", "patience")
        positive += ("finetune_horizon", "finetune_batch")
        bad = [n for n in positive if getattr(self, n) < 1]
        bad += [n for n in ("lr", "finetune_lr") if not getattr(self, n) > 0]
        if self.finetune_steps < 0:
            bad.append("finetune_steps")
        if not 0 < self.val_fraction < 1:
            bad.append("val_fraction (in (0, 1))")
        if bad:
            raise ValueError(f"one-step settings must be positive: {', '.join(bad)}")


# --- The model -------------------------------------------------------------------------------------


def _safe(std: Tensor) -> Tensor:
    """Unit scale where a column never varies (the zero columns of x_t)."""
    return torch.where(std > 1e-8, std, torch.ones_like(std))


class OneStepMLP(nn.Module):
    """``forward(x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> y (N, 6)`` (m, rad):
    the increment x_{t+1} - s0, from [normalised x_in, u, fused terrain features] through two SiLU
    layers. :meth:`normalized` gives the output before its de-normalisation (the training target)."""

    x_mean: Tensor
    x_std: Tensor
    elev_mean: Tensor
    elev_std: Tensor
    sem_mean: Tensor
    sem_std: Tensor
    y_mean: Tensor
    y_std: Tensor

    def __init__(
        self, feature_shape: tuple[int, int, int], history: int, hidden: int = 128, terrain_dim: int = 32
    ) -> None:
        super().__init__()
        if len(feature_shape) != 3 or min(feature_shape) < 1:
            raise ValueError(f"feature_shape must be (C, H, W) positive, got {feature_shape}")
        self.feature_shape = tuple(int(v) for v in feature_shape)
        self.history, self.state_dim = int(history), input_dim(history)
        channels = self.feature_shape[0]
        self.terrain = nn.Linear(2 * math.prod(self.feature_shape), terrain_dim)
        self.net = nn.Sequential(
            nn.Linear(self.state_dim + CONTROL_DIM + terrain_dim, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, NEXT_STATE_DIM),
        )
        for name, size in (("x", self.state_dim), ("elev", channels), ("sem", channels)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))
        self.register_buffer("y_mean", torch.zeros(NEXT_STATE_DIM))
        self.register_buffer("y_std", torch.ones(NEXT_STATE_DIM))

    @torch.no_grad()
    def fit_normalization(self, x: Tensor, y: Tensor, elev: Tensor, sem: Tensor) -> None:
        """Input and output statistics of training transitions: x (M, 8 + 2H), increments y (M, 6), terrain
        maps (M, C, H, W) per channel."""
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(_safe(x.std(0)))
        self.y_mean.copy_(y.mean(0))
        self.y_std.copy_(_safe(y.std(0)))
        for feats, mean, std in ((elev, self.elev_mean, self.elev_std), (sem, self.sem_mean, self.sem_std)):
            flat = feats.transpose(0, 1).reshape(feats.shape[1], -1)
            mean.copy_(flat.mean(1))
            std.copy_(_safe(flat.std(1)))

    def normalized(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """The z-scored increment (N, 6)."""

        def maps(f: Tensor, mean: Tensor, std: Tensor) -> Tensor:
            return ((f.to(mean) - mean[:, None, None]) / std[:, None, None]).flatten(1)

        terrain = self.terrain(
            torch.cat([maps(elev, self.elev_mean, self.elev_std), maps(sem, self.sem_mean, self.sem_std)], -1)
        )
        xn = (x.to(self.x_mean) - self.x_mean) / self.x_std
        return self.net(torch.cat([xn, u.to(xn), terrain], -1))

    def forward(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        return self.normalized(x, u, elev, sem) * self.y_std + self.y_mean


# --- Rollout and scoring ---------------------------------------------------------------------------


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
    (``terrain0`` may supply the first step's). x0 (N, 8 + 2H), pose0 (N, 6), u_seq (N, T, 2)."""
    if u_seq.ndim != 3 or u_seq.shape[0] != x0.shape[0] or u_seq.shape[1] < 1:
        raise ValueError(f"u_seq must be (N={x0.shape[0]}, T >= 1, 2), got {tuple(u_seq.shape)}")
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


def _segment_rollout(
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
            out = _segment_rollout(model, w, terrain_fn, horizon, dt)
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


# --- Training --------------------------------------------------------------------------------------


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
    on rollouts (see the module docstring). ``progress(step, steps, loss)`` after each step."""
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
    best, best_step, best_state = initial, 0, copy.deepcopy(model.state_dict())
    log: list[dict[str, float]] = []
    since, stale, step = [], 0, 0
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
            if val_loss < best:
                best, best_step, best_state, stale = val_loss, step, copy.deepcopy(model.state_dict()), 0
            else:
                stale += 1
                if stale >= settings.patience:
                    break
    model.load_state_dict(best_state)
    result = OneStepTraining(model, log, initial, best, best_step, step)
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
        pred = _segment_rollout(model, seg, terrain_fn, k, dt).x_next
        return ((pred - seg.x_next.to(pred)) / scale).square().mean()

    with torch.no_grad():
        initial = float(rollout_loss(val_k))
    best, best_step, best_state = initial, 0, copy.deepcopy(model.state_dict())
    gen = torch.Generator().manual_seed(settings.seed + 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.finetune_lr)
    since, stale = [], 0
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
            if val_loss < best:
                best, best_step, best_state, stale = val_loss, step, copy.deepcopy(model.state_dict()), 0
            else:
                stale += 1
                if stale >= settings.patience:
                    break
    model.load_state_dict(best_state)
    return {
        "horizon": k,
        "initial_val_loss": initial,
        "best_val_loss": best,
        "best_step": best_step,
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


# --- The study -------------------------------------------------------------------------------------


def data_vehicle(data_dir: str | Path) -> tuple[str, VehicleConfig | None]:
    """The one vehicle of a novel-vehicle data folder (Table I writes them to ``<out>/novel/<id>``): its
    id and configuration as the collection recorded them."""
    manifest = read_manifest(data_dir)
    ids = sorted({v.vehicle_id for v in manifest.vehicles} | {e.vehicle_id for e in manifest.logs})
    if len(ids) != 1:
        raise ValueError(
            f"{data_dir} holds {len(ids)} vehicles ({', '.join(ids) or 'none'}); a Table I novel-vehicle "
            "folder holds one"
        )
    configs = [v.config for v in manifest.vehicles if v.vehicle_id == ids[0]]
    return ids[0], configs[0] if configs else None


def load_table1(path: str | Path) -> dict[str, Any]:
    """A Table I ``results.json`` (``vertiakd eval prediction``'s OUT/results.json)."""
    try:
        results = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
    if not isinstance(results, dict) or not {"settings", "vehicles", "bundle"} <= set(results):
        raise ValueError(f"{path} is not a Table I results.json (no settings, vehicles and bundle)")
    return results


def _table1_vehicle(results: dict[str, Any], vehicle_id: str, source: str) -> dict[str, Any]:
    found = [v for v in results["vehicles"] if v.get("vehicle_id") == vehicle_id]
    if not found:
        have = ", ".join(str(v.get("vehicle_id")) for v in results["vehicles"])
        raise ValueError(f"{source} has no vehicle {vehicle_id!r} (it holds {have})")
    return found[0]


def _early(pose_sq: np.ndarray, h: int) -> float:
    return float(pose_sq[:, :h].mean())


def _model_record(
    label: str, errors: PredictionErrors, early: Sequence[int], r2: list[float] | None
) -> dict[str, Any]:
    per_window = errors.pose_sq.mean(axis=(1, 2))
    return {
        "label": label,
        "errors": errors.summary(),
        "pose_mse_per_window": per_window.tolist(),
        "pose_mse_first": {str(h): _early(errors.pose_sq, h) for h in early},
        "one_step_r2": r2,
    }


def same_windows(
    table1: dict[str, Any],
    vehicle: dict[str, Any],
    prep: PreparedVehicle,
    settings: PredictionSettings,
    zero: np.ndarray,
) -> dict[str, Any]:
    """Whether the held-out windows scored here are Table I's: the split's settings (seed, horizon,
    counts), the same evaluation episodes, as many windows, and Table I's zero-motion pose MSE (which
    depends on the windows alone) reproduced window by window (``zero`` (W,), scored here)."""
    t1, keys = table1["settings"], SPLIT_KEYS
    settings_equal = {k: t1.get(k) == getattr(settings, k) for k in keys}
    episodes = [asdict(e) for e in prep.split.roles["evaluation"]]
    theirs = np.asarray(vehicle["models"].get("zero_motion", {}).get("pose_mse_per_window", []), dtype=float)
    count = int(vehicle["split"]["heldout_windows"])
    zero_rel = (
        float(np.max(np.abs(theirs - zero) / np.maximum(np.abs(theirs), 1e-12)))
        if theirs.shape == zero.shape
        else None
    )
    checks = {
        "settings_equal": all(settings_equal.values()),
        "window_count_equal": count == len(zero),
        "evaluation_episodes_equal": vehicle["split"]["episodes"]["evaluation"] == episodes,
        "zero_motion_reproduced": zero_rel is not None and zero_rel < 1e-4,
    }
    return {
        "same": all(checks.values()),
        **checks,
        "settings_compared": {k: {"table1": t1.get(k), "here": getattr(settings, k)} for k in keys},
        "windows": {"table1": count, "here": len(zero)},
        "zero_motion_max_relative_difference": zero_rel,
    }


def _comparison(
    table1: dict[str, Any],
    vehicle: dict[str, Any],
    mlp: dict[str, Any],
    check: dict[str, Any],
    early: Sequence[int],
    seed: int,
) -> dict[str, Any]:
    """Table I's rows of this vehicle beside the MLP, with paired differences (MLP - row) over the windows
    when they are the same."""
    models, acceptance = vehicle["models"], vehicle["acceptance"]["c"]
    best = int(acceptance["best_retained_descriptor"])
    mine = np.asarray(mlp["pose_mse_per_window"])
    rows: dict[str, Any] = {}
    for name, label in TABLE1_KEYS.items():
        key, label = (f"descriptor{best}", f"{label} ({best})") if name == "best_retained" else (name, label)
        if key not in models:
            continue
        m = models[key]
        steps = np.asarray(m["errors"]["pose"]["step_mse"])
        row = {
            "key": key,
            "label": label,
            "pose_mse": m["errors"]["pose"]["mse"],
            "pose_std": m["errors"]["pose"]["std"],
            "pose_median": m["errors"]["pose"]["median"],
            "pose_mse_first": {str(h): float(steps[:h].mean()) for h in early},
            "forward_travel_ratio": m["errors"]["forward_travel_ratio"],
            "one_step_r2": m.get("one_step_r2"),
        }
        theirs = np.asarray(m.get("pose_mse_per_window", []), dtype=float)
        if check["same"] and theirs.shape == mine.shape and len(mine) >= 2:
            row["mlp_minus_this"] = paired_difference(mine, theirs, seed)
        rows[name] = row
    seeds = acceptance.get("scratch_seed_mse", {})
    return {
        "bundle": table1["bundle"]["version"],
        "same_windows": check,
        "rows": rows,
        "scratch_mean_over_seeds": float(acceptance["scratch_mse"]) if len(seeds) > 1 else None,
        "scratch_seeds": len(seeds),
    }


def one_step_study(
    bundle_dir: str | Path,
    data_dir: str | Path,
    config: VehicleConfig | None = None,
    settings: PredictionSettings | None = None,
    train: OneStepSettings | None = None,
    table1: str | Path | dict[str, Any] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> dict[str, Any]:
    """The MLP of :mod:`vertiakd.experiments.one_step` on one Table I novel vehicle (``data_dir``).

    ``config`` defaults to the one the data's collection recorded; ``settings`` (the split and horizon)
    to the Table I run's (``table1``: its ``results.json`` or the parsed document) when given, else to
    the bundle's preset. Returns the JSON-able study document (see :func:`render_report`).
    """
    start = time.perf_counter()
    train = train or OneStepSettings()
    vehicle_id, recorded = data_vehicle(data_dir)
    config = config or recorded
    if config is None:
        raise ValueError(f"{data_dir} records no vehicle configuration; pass one")
    bundle = Bundle.open(bundle_dir)
    require_this_simulator(bundle)
    engine = PriorEngine.from_bundle(bundle)
    results: dict[str, Any] | None = None
    vehicle: dict[str, Any] | None = None
    source = ""
    if table1 is not None:
        source = "the Table I results" if isinstance(table1, dict) else str(table1)
        results = table1 if isinstance(table1, dict) else load_table1(table1)
        if results["bundle"]["version"] != bundle.version:
            raise ValueError(
                f"{source} was computed with bundle {str(results['bundle']['version'])[:12]}, --bundle is "
                f"{bundle.version[:12]}: the terrain features and the fleet's rows would not be the same"
            )
        vehicle = _table1_vehicle(results, vehicle_id, source)
        if VehicleConfig.parse(vehicle["label"].strip("[]")).distance(config) > 1e-9:
            raise ValueError(
                f"{source} scored {vehicle_id} as {vehicle['label']}, the data say {config.label()}"
            )
        table_settings = PredictionSettings(**results["settings"])
        if settings is not None:
            differ = [k for k in SPLIT_KEYS if getattr(settings, k) != getattr(table_settings, k)]
            if differ:
                raise ValueError(f"settings {', '.join(differ)} differ from those of {source}")
        settings = table_settings
    settings = settings or PredictionSettings.from_preset(engine.models.preset)

    prep = prepare_vehicle(engine, vehicle_id, config, Path(data_dir), settings)
    for log in prep.logs:
        c = log.meta.vehicle_config
        if c is not None and recorded is not None and c.distance(recorded) > 1e-9:
            raise ValueError(f"{data_dir}: a log records {c.label()}, the manifest {recorded.label()}")
    prepare_s = time.perf_counter() - start
    rows, split, terrain_fn, horizon = prep.rows, prep.split, prep.terrain_fn, settings.horizon
    windows = rows.segments(split.eval_starts, horizon)
    trajectories = rows.segments(split.scratch_starts, horizon)
    fit_idx, val_idx = validation_split(len(trajectories), train.val_fraction, train.seed)
    fit = trajectories.select(torch.from_numpy(fit_idx))
    val = trajectories.select(torch.from_numpy(val_idx))
    dt = engine.models.basis.dt
    trained = train_one_step(fit, val, train, terrain_fn, progress, dt)

    score_start = time.perf_counter()
    early = shorter_horizons(horizon)
    model = trained.model
    mlp = _model_record(
        "One-step MLP",
        window_errors(model, windows, terrain_fn, horizon, dt=dt),
        early,
        one_step_r2(model, windows),
    )
    zero_errors = window_errors(zero_increment, windows, terrain_fn, horizon, dt=dt)
    zero = _model_record("Zero motion", zero_errors, early, None)
    val_r2 = one_step_r2(model, val)
    doc: dict[str, Any] = {
        "bundle": {"dir": str(bundle_dir), "version": bundle.version, "preset": engine.models.preset.name},
        "data": {"dir": str(data_dir), "vehicle_id": vehicle_id, "config": config.label()},
        "settings": asdict(settings),
        "one_step": asdict(train),
        "model": {
            "kind": "MLP",
            "inputs": f"x_in ({model.state_dim}: x_t with history {model.history}), u (2), fused "
            f"terrain ({train.terrain_dim} linear features of the elevation and semantic maps "
            f"{list(model.feature_shape)})",
            "hidden": [train.hidden, train.hidden],
            "activation": "SiLU",
            "output": "increment x_{t+1} - s0 (6), z-scored",
            "parameters": sum(p.numel() for p in model.parameters()),
        },
        "split": {
            "scratch_trajectories": len(trajectories),
            "fit_trajectories": len(fit),
            "validation_trajectories": len(val),
            "fit_transitions": len(fit) * horizon,
            "heldout_windows": len(windows),
            "shortfalls": split.shortfalls,
        },
        "training": {
            "initial_val_loss": trained.initial_val_loss,
            "best_val_loss": trained.best_val_loss,
            "best_step": trained.best_step,
            "stopped_at": trained.stopped_at,
            "finetune": trained.finetune,
            "validation_one_step_r2": val_r2,
            "history": trained.history,
            "seconds": round(trained.seconds, 2),
        },
        "horizon": horizon,
        "early_horizons": list(early),
        "models": {"mlp": mlp, "zero_motion": zero},
    }
    if results is not None and vehicle is not None:
        check = same_windows(results, vehicle, prep, settings, np.asarray(zero["pose_mse_per_window"]))
        doc["table1"] = {"source": source, **_comparison(results, vehicle, mlp, check, early, settings.seed)}
    doc["wall_s"] = {
        "prepare": round(prepare_s, 2),
        "training": round(trained.seconds, 2),
        "scoring": round(time.perf_counter() - score_start, 2),
        "total": round(time.perf_counter() - start, 2),
    }
    return doc


# --- Report ----------------------------------------------------------------------------------------


def _r2(r2: list[float] | None) -> str:
    return "–" if not r2 else ", ".join(f"{r2[i]:.2f}" for i in (0, 1, 5))


def _paired(d: dict[str, float] | None) -> str:
    return "–" if d is None else f"{d['mean']:+.4f} [{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}]"


def render_report(doc: dict[str, Any]) -> str:
    """``report.md``: the MLP beside the zero-motion reference and, with a Table I run, that run's rows."""
    h, early, train = doc["horizon"], doc["early_horizons"], doc["training"]
    first = early[0] if early else h
    split = doc["split"]
    lines = [
        f"# One-step MLP on {doc['data']['vehicle_id']} {doc['data']['config']}: does the basis family "
        "cap the accuracy?",
        "",
        f"Bundle `{doc['bundle']['version'][:12]}`. An MLP ({doc['model']['parameters']} parameters; "
        f"{doc['model']['inputs']}; two SiLU layers of {doc['model']['hidden'][0]}) predicts the increment "
        f"x_{{t+1}} - s0 from x_t, u_t and the terrain at the pose. Trained on "
        f"{split['fit_trajectories']} of the {split['scratch_trajectories']} From Scratch trajectories "
        f"({split['validation_trajectories']} held back for early stopping): best validation loss "
        f"{train['best_val_loss']:.4f} at step "
        f"{train['best_step']} of {train['stopped_at']} (untrained {train['initial_val_loss']:.4f}), "
        f"{train['seconds']:.0f} s"
        + (
            f"; then {train['finetune']['stopped_at']} steps on {train['finetune']['horizon']}-step "
            f"rollouts (validation {train['finetune']['initial_val_loss']:.4f} -> "
            f"{train['finetune']['best_val_loss']:.4f}, best at step {train['finetune']['best_step']})"
            if train["finetune"]
            else ""
        )
        + f". Scored as Table I scores: {h}-step rollouts from the true start of {split['heldout_windows']} "
        "held-out windows with their recorded controls, terrain re-read at the predicted poses; pose MSE "
        "[x, y, z] m², [roll, pitch, yaw] rad².",
        "",
    ]
    header = (
        f"| Model | Pose MSE ± std ({h} steps) | median | first {first} | travel | "
        "one-step R² (dx, dy, dyaw) |"
    )
    rule = "|---|---|---|---|---|---|"
    t1 = doc.get("table1")
    if t1:
        check = t1["same_windows"]
        header += " MLP - model, paired [95%] |"
        rule += "---|"
        lines += [
            f"Table I run `{t1['source']}`: "
            + (
                f"the same {check['windows']['here']} held-out windows (same split seed "
                f"{check['settings_compared']['seed']['here']} and sizes, the same evaluation episodes, its "
                "zero-motion errors reproduced window by window)."
                if check["same"]
                else "**NOT the same held-out windows** ("
                + ", ".join(
                    k
                    for k in (
                        "settings_equal",
                        "window_count_equal",
                        "evaluation_episodes_equal",
                        "zero_motion_reproduced",
                    )
                    if not check[k]
                )
                + " failed): the rows below are not comparable window by window."
            ),
            "",
        ]
    lines += [header, rule]
    mlp = doc["models"]["mlp"]

    def own(m: dict[str, Any], bold: bool = False) -> str:
        p = m["errors"]["pose"]
        mse = f"**{p['mse']:.4f}** ± {p['std']:.4f}" if bold else f"{p['mse']:.4f} ± {p['std']:.4f}"
        return (
            f"| {'**' + m['label'] + '**' if bold else m['label']} | {mse} | {p['median']:.4f} | "
            f"{m['pose_mse_first'][str(first)] if early else p['mse']:.4f} | "
            f"{m['errors']['forward_travel_ratio']:.2f} | {_r2(m['one_step_r2'])} |"
        )

    lines.append(own(mlp, bold=True) + (" – |" if t1 else ""))
    if t1:
        for row in t1["rows"].values():
            lines.append(
                f"| {row['label']} | {row['pose_mse']:.4f} ± {row['pose_std']:.4f} | "
                f"{row['pose_median']:.4f} | "
                f"{row['pose_mse_first'][str(first)] if early else row['pose_mse']:.4f} | "
                f"{row['forward_travel_ratio']:.2f} | {_r2(row['one_step_r2'])} | "
                f"{_paired(row.get('mlp_minus_this'))} |"
            )
        if t1["scratch_mean_over_seeds"] is not None:
            lines += [
                "",
                f"From Scratch, mean of {t1['scratch_seeds']} training seeds: "
                f"{t1['scratch_mean_over_seeds']:.4f}.",
            ]
    else:
        lines.append(own(doc["models"]["zero_motion"]))
    r2 = mlp["one_step_r2"]
    lines += [
        "",
        "MLP one-step R² on the held-out transitions, per component: "
        + ", ".join(f"{c} {v:.3f}" for c, v in zip(COMPONENTS, r2, strict=True))
        + "; on its validation trajectories: "
        + ", ".join(f"{c} {v:.3f}" for c, v in zip(COMPONENTS, train["validation_one_step_r2"], strict=True))
        + ".",
        "",
        f"Wall time {doc['wall_s']['total']:.0f} s. Every number in `one_step.json`.",
        "",
    ]
    return "\n".join(lines)
