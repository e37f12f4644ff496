"""Training and evaluation of the function encoder (paper Sec. IV-C): its trajectory segments, each
descriptor's alpha*_k by Eqn. 2 on them, basis training, the coefficients refined on rollouts, and the
multi-step prediction errors of Table I. The model itself is :mod:`vertiakd.function_encoder`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vertiakd.config import CONTROL_DIM, NEXT_STATE_DIM, STATE_DIM, FunctionEncoderConfig
from vertiakd.devices import autocast, check_precision
from vertiakd.distributed import mean_over_processes, shard_rows, world, wrap
from vertiakd.frames import compose, relative_motion, wrap_angle
from vertiakd.function_encoder import (
    DYAW,
    ProgressFn,
    TerrainConditionedBasis,
    TerrainFn,
    TerrainMaps,
    WorldTerrainFn,
    check_shape,
    increment_targets,
    input_dim,
    ridge_coefficients,
    rollout,
)

# --- Training data --------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrajectorySegments:
    """M segments of T consecutive transitions (one descriptor's data, or evaluation windows).

    Terrain features are those of the patches recorded at the true poses.
    """

    x: Tensor  # (M, T, 8 + 2H) the basis' state input at t (:func:`with_history`)
    u: Tensor  # (M, T, 2) u_t, normalised
    x_next: Tensor  # (M, T, 6) x_{t+1} (m, rad)
    poses: Tensor  # (M, T, 6) world pose at t (m, rad)
    world_ids: tuple[str, ...]  # (M,) world each segment was driven in
    elev: Tensor  # (M, T, C, H, W) elevation features at the true poses
    sem: Tensor  # (M, T, C, H, W) semantic features at the true poses

    def __post_init__(self) -> None:
        check_shape(self.x, (None, None, None), "segments.x")
        m, t, width = self.x.shape
        if width < STATE_DIM or (width - STATE_DIM) % 2:
            raise ValueError(f"segments.x must be (M, T, 8 + 2H) state inputs, got {tuple(self.x.shape)}")
        check_shape(self.u, (m, t, CONTROL_DIM), "segments.u")
        check_shape(self.x_next, (m, t, NEXT_STATE_DIM), "segments.x_next")
        check_shape(self.poses, (m, t, 6), "segments.poses")
        check_shape(self.elev, (m, t, None, None, None), "segments.elev")
        check_shape(self.sem, tuple(self.elev.shape), "segments.sem")
        if len(self.world_ids) != m:
            raise ValueError(f"segments.world_ids must have {m} entries, got {len(self.world_ids)}")
        if t < 1:
            raise ValueError("segments must hold at least one transition each")

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def horizon(self) -> int:
        """T, transitions per segment."""
        return int(self.x.shape[1])

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        c, h, w = self.elev.shape[2:]
        return int(c), int(h), int(w)

    def to(self, device: str | torch.device) -> TrajectorySegments:
        """The segments with every tensor on ``device`` (these, when they are there already)."""
        return TrajectorySegments(
            self.x.to(device),
            self.u.to(device),
            self.x_next.to(device),
            self.poses.to(device),
            self.world_ids,
            self.elev.to(device),
            self.sem.to(device),
        )

    def select(self, rows: Tensor | slice) -> TrajectorySegments:
        idx = torch.arange(len(self))[rows]
        ids = tuple(self.world_ids[i] for i in idx.reshape(-1).tolist())
        return TrajectorySegments(
            self.x[idx], self.u[idx], self.x_next[idx], self.poses[idx], ids, self.elev[idx], self.sem[idx]
        )


def _concat(parts: Sequence[TrajectorySegments]) -> TrajectorySegments:
    """Segments of several sets in order (equal T and feature shapes)."""
    fields = ("x", "u", "x_next", "poses")
    x, u, x_next, poses = (torch.cat([getattr(p, f) for p in parts]) for f in fields)
    ids = tuple(w for p in parts for w in p.world_ids)
    return TrajectorySegments(
        x, u, x_next, poses, ids, torch.cat([p.elev for p in parts]), torch.cat([p.sem for p in parts])
    )


def _one_step_outputs(
    basis: TerrainConditionedBasis, seg: TrajectorySegments, batch: int
) -> tuple[Tensor, Tensor]:
    """Basis outputs (M*T, 6, K_b) on the true transitions of ``seg`` and their targets y (M*T, 6)."""
    x, u = seg.x.flatten(0, 1), seg.u.reshape(-1, CONTROL_DIM)
    elev, sem = seg.elev.flatten(0, 1), seg.sem.flatten(0, 1)
    G = torch.cat(
        [
            basis(x[i : i + batch], u[i : i + batch], elev[i : i + batch], sem[i : i + batch])
            for i in range(0, x.shape[0], batch)
        ]
    )
    return G, increment_targets(x.to(G), seg.x_next.reshape(-1, NEXT_STATE_DIM).to(G))


def fit_coefficients(
    basis: TerrainConditionedBasis,
    segments: TrajectorySegments,
    lam: float,
    batch: int = 4096,
    centre: Tensor | None = None,
) -> Tensor:
    """alpha*_k (K_b,) of one descriptor: one-step basis outputs over all its transitions, then Eqn. 2
    (its ridge centred on ``centre`` (K_b,) when given)."""
    with torch.no_grad():
        G, y = _one_step_outputs(basis, segments, batch)
    return ridge_coefficients(G.reshape(-1, basis.n_basis), y.reshape(-1), lam, centre)


@dataclass
class TrainResult:
    basis: TerrainConditionedBasis
    losses: list[float]  # rollout loss of every step (dimensionless, per-component normalised MSE)
    seconds: float  # wall time of the training loop, s


def _bind_worlds(terrain_fn: WorldTerrainFn, world_ids: tuple[str, ...]) -> TerrainFn:
    """The poses-only terrain function of a batch whose samples live in ``world_ids`` (no gradients). The
    maps are cropped and encoded on the CPU and handed back on the poses' device."""

    def fn(poses: Tensor) -> TerrainMaps:
        with torch.no_grad():
            elev, sem = terrain_fn(world_ids, poses.cpu())
        return elev.to(poses.device), sem.to(poses.device)

    return fn


def _normalization_sample(
    groups: Mapping[str, TrajectorySegments], limit: int, gen: torch.Generator
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Up to ``limit`` random transitions of all groups: x (n, 8 + 2H), x_next (n, 6), elev and sem
    (n, C, H, W)."""
    per_group = max(1, limit // len(groups))
    parts: list[list[Tensor]] = [[], [], [], []]
    for seg in groups.values():
        rows = torch.randperm(len(seg) * seg.horizon, generator=gen)[:per_group]
        for part, t in zip(parts, (seg.x, seg.x_next, seg.elev, seg.sem), strict=True):
            part.append(t.flatten(0, 1)[rows])
    x, x_next, elev, sem = (torch.cat(p) for p in parts)
    return x, x_next, elev, sem


class _RolloutLoss(nn.Module):
    """One training step's loss on some descriptors' draws (each ``traj_per_descriptor`` segments): Eqn. 2
    alpha from the first ``example_traj`` of each, then the normalised MSE of the others' rollouts. A
    module's forward, so that DistributedDataParallel can wrap it."""

    def __init__(
        self,
        basis: TerrainConditionedBasis,
        terrain_fn: WorldTerrainFn,
        cfg: FunctionEncoderConfig,
        scale: Tensor,
    ):
        super().__init__()
        self.basis, self.terrain_fn, self.cfg = basis, terrain_fn, cfg
        self.scale: Tensor
        self.register_buffer("scale", scale, persistent=False)  # m, rad per x_{t+1} component

    def forward(self, batches: list[TrajectorySegments]) -> Tensor:
        cfg, basis, n = self.cfg, self.basis, len(batches)
        n_ex, steps = cfg.example_traj, cfg.rollout_steps
        n_q = cfg.traj_per_descriptor - n_ex
        # Example sets of all the descriptors in one basis call, then Eqn. 2 batched per descriptor.
        examples = [seg.select(slice(0, n_ex)) for seg in batches]
        G, y = _one_step_outputs(basis, _concat(examples), batch=1 << 30)
        alphas = ridge_coefficients(G.reshape(n, -1, basis.n_basis), y.reshape(n, -1), cfg.ridge_lambda)
        q = _concat([seg.select(slice(n_ex, None)) for seg in batches])
        pred = rollout(
            basis,
            alphas.repeat_interleave(n_q, 0),
            q.x[:, 0],
            q.poses[:, 0],
            q.u[:, :steps],
            _bind_worlds(self.terrain_fn, q.world_ids),
            (q.elev[:, 0], q.sem[:, 0]),
        ).x_next
        return ((pred - q.x_next[:, :steps].to(pred)) / self.scale).square().mean()


def train_function_encoder(
    groups: Mapping[str, TrajectorySegments],
    terrain_fn: WorldTerrainFn,
    cfg: FunctionEncoderConfig,
    seed: int,
    progress: ProgressFn | None = None,
    basis: TerrainConditionedBasis | None = None,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
) -> TrainResult:
    """Train the basis as in the paper (Sec. IV-C).

    Every step samples ``cfg.descriptors_per_step`` descriptors (all, if fewer exist) and
    ``cfg.traj_per_descriptor`` segments from each; the first ``cfg.example_traj`` give alpha by Eqn. 2
    on their one-step basis outputs, the rest are rolled out for ``cfg.rollout_steps`` steps with the
    terrain re-cropped and re-encoded at the predicted poses by ``terrain_fn(world_ids, poses)`` (called
    without gradients). The loss is the MSE of the predicted x_{t+1} over the rollout, each component
    divided by its standard deviation in the data. Adam from ``cfg.lr`` for ``cfg.steps`` steps, with cosine
    decay to ``cfg.lr / 10``.
    ``basis`` continues training a given model; otherwise one is built and its normalisation fitted.
    ``device``: where the steps run; the segments stay on the CPU, each step's draw is moved there, and
    the basis is returned on the CPU. ``precision``: ``fp32`` or ``bf16``, the rollout under
    :func:`vertiakd.devices.autocast` (Eqn. 2 is solved in float64 either way).
    """
    check_precision(precision)
    if not groups:
        raise ValueError("train_function_encoder needs at least one descriptor group")
    for name, seg in groups.items():
        if seg.x.shape[-1] != input_dim(cfg.history):
            raise ValueError(
                f"descriptor {name!r} segments hold state inputs of width {seg.x.shape[-1]}, the basis "
                f"with history={cfg.history} reads {input_dim(cfg.history)}"
            )
        if len(seg) < cfg.traj_per_descriptor:
            raise ValueError(
                f"descriptor {name!r} has {len(seg)} segments, fewer than traj_per_descriptor="
                f"{cfg.traj_per_descriptor}"
            )
        if seg.horizon < cfg.rollout_steps:
            raise ValueError(
                f"descriptor {name!r} segments hold {seg.horizon} steps < rollout_steps={cfg.rollout_steps}"
            )
    if cfg.example_traj >= cfg.traj_per_descriptor:
        raise ValueError(f"example_traj={cfg.example_traj} leaves no trajectory for the rollout loss")
    shapes = {seg.feature_shape for seg in groups.values()}
    if len(shapes) != 1:
        raise ValueError(f"descriptor groups disagree on the terrain feature shape: {sorted(shapes)}")

    (feature_shape,) = shapes
    names = sorted(groups)
    gen = torch.Generator().manual_seed(seed)
    if basis is None:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            basis = TerrainConditionedBasis.from_config(cfg, feature_shape)
        basis.fit_normalization(*_normalization_sample(groups, 20000, gen))
    elif basis.feature_shape != feature_shape:
        raise ValueError(
            f"basis expects terrain features {basis.feature_shape}, the data hold {feature_shape}"
        )
    basis.to(device)
    all_next = torch.cat([seg.x_next.flatten(0, 1) for seg in groups.values()])
    loss_scale = all_next.std(0).clamp_min(1e-4).to(basis.x_mean)  # m, rad per x_{t+1} component
    optimizer = torch.optim.Adam(basis.parameters(), lr=cfg.lr)
    # Cosine decay to lr / 10: a fixed, short budget (quick preset) ends on small steps instead of noise.
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=max(1, cfg.steps), eta_min=cfg.lr / 10
    )
    n_desc = min(cfg.descriptors_per_step, len(names))
    _, processes = world()
    if n_desc % processes:
        raise ValueError(f"{n_desc} descriptors per step do not split evenly over {processes} processes")
    step_loss = _RolloutLoss(basis, terrain_fn, cfg, loss_scale)
    runner = wrap(step_loss)

    losses: list[float] = []
    basis.train()
    start = time.perf_counter()
    for step in range(cfg.steps):
        chosen = [names[i] for i in torch.randperm(len(names), generator=gen)[:n_desc].tolist()]
        batches = [
            groups[c].select(torch.randperm(len(groups[c]), generator=gen)[: cfg.traj_per_descriptor])
            for c in chosen
        ]
        # Every process drew the same descriptors; each rolls out its share of them (all when alone).
        with autocast(device, precision):
            loss = runner([seg.to(device) for seg in batches[shard_rows(n_desc)]]).float()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(float(mean_over_processes(loss.detach())))
        if progress is not None:
            progress(step + 1, cfg.steps, losses[-1])
    basis.eval()
    return TrainResult(basis.cpu(), losses, time.perf_counter() - start)


# --- Evaluation -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PredictionErrors:
    """Squared errors of an autoregressive prediction over W windows of T steps.

    ``step_sq`` (W, T, 6): the predicted x_{t+1} = [dx, dy, dz (m^2), roll', pitch', dyaw (rad^2)] of
    each step against the truth. ``pose_sq`` (W, T, 6): the predicted pose after each step relative to
    the window's start pose, [x, y, z (m^2) in the start frame, roll, pitch, yaw (rad^2)]. ``travel``
    (W, 2): the forward travel over the T steps (sum of dx, m), predicted and true.
    """

    step_sq: np.ndarray
    pose_sq: np.ndarray
    travel: np.ndarray

    def pose_per_window(self) -> np.ndarray:
        """(W,) each window's pose MSE over the 6 components and T steps: Table I's headline per window."""
        return self.pose_sq.mean(axis=(1, 2))

    def summary(self) -> dict[str, Any]:
        """JSON-able MSE +- std over windows: overall, per component (6,), per horizon step (T, 6)."""

        def stats(sq: np.ndarray) -> dict[str, Any]:
            per_window = sq.mean(axis=(1, 2))
            per_comp = sq.mean(axis=1)  # (W, 6)
            return {
                "mse": float(per_window.mean()),
                "std": float(per_window.std()),
                # The worst tenth of the windows holds about a third of the mean: the median says how a
                # model does on a typical window.
                "median": float(np.median(per_window)),
                "component_mse": per_comp.mean(0).tolist(),
                "component_std": per_comp.std(0).tolist(),
                "step_mse": sq.mean(0).tolist(),
                "step_std": sq.std(0).tolist(),
            }

        true = float(self.travel[:, 1].sum())
        return {
            "windows": int(self.step_sq.shape[0]),
            "step": stats(self.step_sq),
            "pose": stats(self.pose_sq),
            # Below 1, the model predicts the vehicle covers less ground than it does: a shrunk prediction
            # scores a lower far-horizon pose MSE when the heading is uncertain, but misleads a planner.
            "forward_travel_ratio": float(self.travel[:, 0].sum()) / true if true else float("nan"),
        }


def _rollout_errors(
    basis: TerrainConditionedBasis,
    alpha: Tensor,
    w: TrajectorySegments,
    terrain_fn: WorldTerrainFn,
    horizon: int,
) -> tuple[Tensor, Tensor]:
    """Errors (N, horizon, 6) of a rollout from the true start of each segment with its recorded controls:
    x_{t+1} against the truth, and the pose after each step relative to the start pose (angles wrapped)."""
    out = rollout(
        basis,
        alpha,
        w.x[:, 0],
        w.poses[:, 0],
        w.u[:, :horizon],
        _bind_worlds(terrain_fn, w.world_ids),
        (w.elev[:, 0], w.sem[:, 0]),
    )
    truth = w.x_next[:, :horizon].to(out.x_next)
    step_err = out.x_next - truth
    step_err = torch.cat([step_err[..., :DYAW], wrap_angle(step_err[..., DYAW:])], -1)
    return step_err, pose_errors(w.poses[:, :horizon].to(out.poses), truth, out.poses[:, 1:])


def pose_errors(poses: Tensor, x_next: Tensor, predicted: Tensor) -> Tensor:
    """Table I's pose errors (N, T, 6): the predicted pose after each step against the true one, both
    relative to the start pose, [x, y, z (m) in the start frame, roll, pitch, yaw (rad, wrapped)].

    poses (N, T, 6) the true world pose at each step (poses[:, 0] is the start), x_next (N, T, 6) the true
    x_{t+1} of each step, predicted (N, T, 6) the predicted world pose after each step."""
    check_shape(poses, (None, None, 6), "poses")
    check_shape(x_next, tuple(poses.shape), "x_next")
    check_shape(predicted, tuple(poses.shape), "predicted")
    true_pose = compose(poses, x_next)  # (N, T, 6) pose at t+1
    start = poses[:, :1].expand_as(true_pose)
    err = relative_motion(start, predicted) - relative_motion(start, true_pose)
    return torch.cat([err[..., :5], wrap_angle(err[..., 5:])], -1)


class _TerrainReplay:
    """A terrain function that records the maps an exact rollout reads and replays them, call by call,
    in the rollouts that follow until the next recording."""

    def __init__(self, terrain_fn: WorldTerrainFn):
        self.terrain_fn, self.maps, self.calls, self.recording = terrain_fn, list[TerrainMaps](), 0, True

    def start(self, record: bool) -> None:
        self.recording, self.calls = record, 0
        if record:
            self.maps = []

    def __call__(self, world_ids: Sequence[str], poses: Tensor) -> TerrainMaps:
        if self.recording:
            self.maps.append(self.terrain_fn(world_ids, poses))
            return self.maps[-1]
        self.calls += 1
        return self.maps[self.calls - 1]


def refine_coefficients(
    basis: TerrainConditionedBasis,
    alpha0: Tensor,
    segments: TrajectorySegments,
    terrain_fn: WorldTerrainFn,
    steps: int,
    lr: float,
    terrain_every: int = 1,
) -> tuple[Tensor, list[float]]:
    """alpha*_k refined on the multi-step pose error of its own trajectories, the basis frozen.

    Eqn. 2 fits alpha to one-step increments; the planner uses T-step rollouts, where small one-step
    biases compound (the least-squares alpha of a vehicle's own data predicted 64-step poses worse than
    other descriptors' alphas did). Starting from ``alpha0`` (K_b,), Adam with step ``lr`` takes ``steps``
    steps on the pose MSE of rollouts over all ``segments`` (M, T), so only the K_b coefficients move.
    Terrain is re-read at the predicted poses, as in evaluation, every ``terrain_every`` steps and at the
    end; the steps between reuse those maps (the re-encoding is most of a step's cost, and a few steps
    move the poses little). Returns the alpha of the lowest exact loss (K_b,) and the exact losses (m^2
    and rad^2, mean over components and steps), the first that of ``alpha0``.
    """
    check_shape(alpha0, (basis.n_basis,), "alpha0")
    if steps < 0 or not lr > 0 or terrain_every < 1:
        raise ValueError(
            f"refine_coefficients needs steps >= 0, lr > 0 and terrain_every >= 1, got {steps}, {lr} "
            f"and {terrain_every}"
        )
    alpha = alpha0.detach().to(basis.x_mean).clone().requires_grad_(True)
    optimizer = torch.optim.Adam([alpha], lr=lr)
    was_training, grads = basis.training, [p.requires_grad for p in basis.parameters()]
    basis.eval().requires_grad_(False)
    terrain = _TerrainReplay(terrain_fn)
    best, losses = alpha.detach().clone(), list[float]()
    try:
        for step in range(steps + 1):
            exact = step % terrain_every == 0 or step == steps
            terrain.start(record=exact)
            with torch.set_grad_enabled(step < steps):
                pose_err = _rollout_errors(basis, alpha, segments, terrain, segments.horizon)[1]
                loss = pose_err.square().mean()
            if exact:
                losses.append(float(loss.detach()))
                if losses[-1] <= min(losses):
                    best = alpha.detach().clone()
            if step < steps:
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
    finally:
        for p, g in zip(basis.parameters(), grads, strict=True):
            p.requires_grad_(g)
        basis.train(was_training)
    return best.to(alpha0.dtype), losses


def prediction_errors(
    basis: TerrainConditionedBasis,
    alpha: Tensor,
    windows: TrajectorySegments,
    terrain_fn: WorldTerrainFn,
    horizon: int | None = None,
    batch: int = 256,
) -> PredictionErrors:
    """Roll out ``horizon`` steps (default: the windows' length; preset ``eval.horizon``) from the true
    start of every window with its recorded controls, re-reading terrain at predicted poses.

    alpha (K_b,) for all windows or (W, K_b) per window.
    """
    horizon = windows.horizon if horizon is None else horizon
    if not 1 <= horizon <= windows.horizon:
        raise ValueError(f"horizon must be in [1, {windows.horizon}] (the window length), got {horizon}")
    per_window = alpha.ndim == 2
    if per_window and alpha.shape[0] != len(windows):
        raise ValueError(f"alpha (W, K_b) must have W={len(windows)} rows, got {tuple(alpha.shape)}")
    step_sq, pose_sq, travel = [], [], []
    with torch.no_grad():
        for i in range(0, len(windows), batch):
            w = windows.select(slice(i, i + batch))
            a = alpha[i : i + batch] if per_window else alpha
            step_err, pose_err = _rollout_errors(basis, a, w, terrain_fn, horizon)
            step_sq.append(step_err.square().cpu().numpy())
            pose_sq.append(pose_err.square().cpu().numpy())
            true_dx = w.x_next[:, :horizon, 0].to(step_err)  # dx is never wrapped: pred = err + truth
            travel.append(
                torch.stack([(step_err[..., 0] + true_dx).sum(1), true_dx.sum(1)], -1).cpu().numpy()
            )
    return PredictionErrors(*(np.concatenate(a).astype(np.float64) for a in (step_sq, pose_sq, travel)))
