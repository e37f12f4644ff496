"""The navigation cost for MPPI: follow a planar reference path to its end without tipping over.

As in the paper (Sec. V-A.2) only the desired path in x-y is given. The cost reads the sampled states
the vehicle client packs as ``[world pose (6), x_t (8), ...]``, of which only the pose columns
``[x, y, z, roll, pitch, yaw]`` (m, rad; see :mod:`vertiakd.frames`) are used; further columns pass
through, so a model may carry e.g. a predictive variance for the optional ``uncertainty`` term.

Per step: squared distance to the path, the arc length still to drive to the goal (without it a
receding horizon keeps postponing the arrival), a quadratic penalty on roll and pitch beyond soft
limits, a large constant once either exceeds its hard limit (rollover), a small control effort and the
optional uncertainty term. At the horizon end: the arc length still to drive, weighted more; progress
is measured along the path, so it rewards following the path rather than a shortcut to the goal.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import Tensor

# Columns of the packed sample state (the world pose comes first).
X, Y, ROLL, PITCH = 0, 1, 3, 4
POSE_DIM = 6

UncertaintyFn = Callable[[Tensor, Tensor, int], Tensor]  # (state (K, n), u (K, m), t) -> (K,), >= 0

NAMED_PATHS = ("straight", "s-curve", "loop")


def _check_points(points: Tensor, name: str = "points") -> None:
    if points.ndim < 1 or points.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2), got {tuple(points.shape)}")


class ReferencePath:
    """A planar polyline through waypoints (M, 2) (m), with arc-length queries.

    Consecutive duplicate waypoints are dropped; at least two distinct ones must remain. ``window``
    arguments ``(s_min, s_max)`` (m of arc length) restrict a query to the segments overlapping that
    interval (modulo the length on a closed path), which keeps the answer local where the path passes
    near itself.
    """

    def __init__(self, waypoints: Tensor) -> None:
        pts = torch.as_tensor(waypoints, dtype=torch.float32)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"waypoints must have shape (M, 2), got {tuple(pts.shape)}")
        if not bool(torch.isfinite(pts).all()):
            raise ValueError("waypoints must be finite")
        if pts.shape[0] > 1:
            keep = torch.ones(pts.shape[0], dtype=torch.bool, device=pts.device)
            keep[1:] = (pts[1:] - pts[:-1]).norm(dim=1) > 1e-9
            pts = pts[keep]
        if pts.shape[0] < 2:
            raise ValueError("a reference path needs at least 2 distinct waypoints")
        self.waypoints = pts
        self._start = pts[:-1]  # (S, 2) segment starts
        self._delta = pts[1:] - pts[:-1]  # (S, 2) segment vectors
        self._seg_len = self._delta.norm(dim=1)  # (S,) m
        self.arc_length = torch.cat([pts.new_zeros(1), self._seg_len.cumsum(0)])  # (M,) m at each waypoint

    def to(self, device: torch.device | str) -> ReferencePath:
        """The same path with its tensors on ``device`` (queries then take points there)."""
        return ReferencePath(self.waypoints.to(device))

    @property
    def length(self) -> float:
        """Total arc length (m)."""
        return float(self.arc_length[-1])

    @property
    def closed(self) -> bool:
        """Whether the path ends where it starts (within half a mean segment length)."""
        gap = float((self.waypoints[-1] - self.waypoints[0]).norm())
        return gap < 0.5 * self.length / self._seg_len.shape[0]

    @property
    def goal(self) -> Tensor:
        """The last waypoint (2,) (m)."""
        return self.waypoints[-1].clone()

    def _segments(self, window: tuple[float, float] | None) -> Tensor:
        """Indices of the segments overlapping ``window``; on a closed path the window wraps around."""
        n_seg = self._seg_len.shape[0]
        if window is None:
            return torch.arange(n_seg, device=self.waypoints.device)
        s_min, s_max = window
        if not s_min <= s_max:
            raise ValueError(f"window must have s_min <= s_max, got {window}")
        a, b = self.arc_length[:-1], self.arc_length[1:]  # (S,) arc length at each segment's ends
        if self.closed:
            shifts = torch.tensor([-self.length, 0.0, self.length], device=self.waypoints.device)[:, None]
            hit = ((a <= s_max + shifts) & (b >= s_min + shifts)).any(0)
        else:
            # Clamped into [0, length], a window always overlaps at least one segment.
            lo, hi = min(max(s_min, 0.0), self.length), min(max(s_max, 0.0), self.length)
            hit = (a <= hi) & (b >= lo)
        return hit.nonzero().squeeze(1)

    def closest(self, points: Tensor, window: tuple[float, float] | None = None) -> tuple[Tensor, Tensor]:
        """Closest point on the path to each of ``points`` (..., 2) (m).

        Returns ``(distance (...), progress (...))``: the Euclidean distance (m) and the arc length (m),
        in [0, length], of the closest point, from one vectorised point-to-segment computation over all
        segments (those overlapping ``window``).
        """
        _check_points(points)
        seg = self._segments(window)  # (S,)
        a = self._start[seg].to(points.dtype)  # (S, 2)
        d = self._delta[seg].to(points.dtype)
        seg_len = self._seg_len[seg].to(points.dtype)
        # x and y kept apart: plain (N, S) elementwise ops, no reductions over a trailing pair.
        rx = points[..., 0].reshape(-1, 1) - a[:, 0]  # (N, S)
        ry = points[..., 1].reshape(-1, 1) - a[:, 1]
        frac = ((rx * d[:, 0] + ry * d[:, 1]) / seg_len.square()).clamp_(0.0, 1.0)  # along each segment
        ex, ey = rx - frac * d[:, 0], ry - frac * d[:, 1]
        dist2 = ex * ex + ey * ey
        # argmin + gather: Tensor.min(dim) with indices is orders of magnitude slower on CPU threads.
        idx = dist2.argmin(1, keepdim=True)  # (N, 1)
        best = dist2.gather(1, idx).squeeze(1).sqrt()
        start_s = self.arc_length[:-1][seg].to(points.dtype)
        progress = (start_s + frac * seg_len).gather(1, idx).squeeze(1)
        shape = points.shape[:-1]
        return best.reshape(shape), progress.reshape(shape)

    def distance(self, points: Tensor, window: tuple[float, float] | None = None) -> Tensor:
        """Distance (m) from each of ``points`` (..., 2) to the path -> (...)."""
        return self.closest(points, window)[0]

    def progress(self, points: Tensor, window: tuple[float, float] | None = None) -> Tensor:
        """Arc length (m) of the closest path point to each of ``points`` (..., 2) -> (...)."""
        return self.closest(points, window)[1]

    def point_at(self, s: Tensor) -> Tensor:
        """Path points (..., 2) (m) at arc lengths ``s`` (...) (m), clamped to [0, length]."""
        s = torch.as_tensor(s).to(self.waypoints).clamp(0.0, self.length)
        idx = (torch.searchsorted(self.arc_length, s, right=True) - 1).clamp(0, self._seg_len.shape[0] - 1)
        frac = ((s - self.arc_length[idx]) / self._seg_len[idx]).unsqueeze(-1)
        return self._start[idx] + frac * self._delta[idx]

    def resample(self, spacing: float) -> ReferencePath:
        """The same polyline through points every ``spacing`` m of arc length, both ends kept."""
        if not spacing > 0:
            raise ValueError(f"spacing must be positive, got {spacing}")
        n = max(math.ceil(self.length / spacing), 1) + 1
        return ReferencePath(self.point_at(torch.linspace(0.0, self.length, n)))

    @classmethod
    def named(cls, name: str, length: float = 20.0, spacing: float = 0.5) -> ReferencePath:
        """A polyline of arc length ``length`` (m) from the origin, heading +x, waypoints about every
        ``spacing`` m (the chords of a curve are stretched a little to keep the length).

        ``straight``: along +x. ``s-curve``: a smooth lane change to the left by a quarter of the forward
        extent, heading +x at both ends. ``loop``: a circle turning left, back to the start (closed).
        """
        if not length > 0:
            raise ValueError(f"length must be positive, got {length}")
        u = torch.linspace(0.0, 1.0, 2001, dtype=torch.float64)
        if name == "straight":
            shape = torch.stack([u, torch.zeros_like(u)], 1)
        elif name == "s-curve":
            shape = torch.stack([u, (u - torch.sin(2 * math.pi * u) / (2 * math.pi)) / 4], 1)
        elif name == "loop":
            theta = 2 * math.pi * u
            shape = torch.stack([torch.sin(theta), 1 - torch.cos(theta)], 1)
        else:
            raise ValueError(f"unknown path {name!r}; choose one of {', '.join(NAMED_PATHS)} or give a file")
        dense = shape.diff(dim=0).norm(dim=1).sum()
        coarse = cls((shape * (length / dense)).float()).resample(spacing)
        return cls(coarse.waypoints * (length / coarse.length))

    @classmethod
    def from_file(cls, path: str | Path) -> ReferencePath:
        """Waypoints from a ``.csv`` (columns x, y in m; an optional header row) or a ``.json`` file.

        JSON holds a list of ``[x, y]`` pairs, or an object whose ``"waypoints"`` entry is one.
        """
        path = Path(path)
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            rows = data.get("waypoints") if isinstance(data, dict) else data
            if not isinstance(rows, list):
                raise ValueError(f"{path}: expected a list of [x, y] pairs or an object with 'waypoints'")
        elif path.suffix.lower() == ".csv":
            with path.open(newline="") as f:
                rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
            if rows and rows[0][:2] and not _is_number(rows[0][0]):
                rows = rows[1:]  # header
        else:
            raise ValueError(f"{path}: reference paths are read from .csv or .json, got {path.suffix!r}")
        try:
            pts = [[float(v) for v in row] for row in rows]
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: every waypoint must be two numbers x, y (m): {err}") from None
        if any(len(p) != 2 for p in pts):
            raise ValueError(f"{path}: every waypoint must be two numbers x, y (m)")
        try:
            return cls(torch.tensor(pts, dtype=torch.float32).reshape(-1, 2))
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    @classmethod
    def load(cls, spec: str | Path, length: float = 20.0) -> ReferencePath:
        """A named path (see :meth:`named`, of arc length ``length`` m) or a waypoint file."""
        if str(spec) in NAMED_PATHS:
            return cls.named(str(spec), length)
        if not Path(spec).is_file():
            raise ValueError(
                f"path {str(spec)!r} is neither a named path ({', '.join(NAMED_PATHS)}) nor a waypoint file"
            )
        return cls.from_file(spec)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class ControlRateCost:
    """A penalty on how fast the controls change, for MPPI's ``control_cost``: ``(controls (K, T, m),
    previous (m,)) -> (K,)``, the sum over the horizon of ``weight_j (u_t,j - u_(t-1),j)^2`` with
    ``u_(-1) = previous``, so that a plan's first control does not jump from the one applied either."""

    def __init__(self, weight: tuple[float, ...]):
        self.weight = torch.tensor(weight)

    def __call__(self, controls: Tensor, previous: Tensor) -> Tensor:
        k, _, m = controls.shape
        du = torch.diff(controls, dim=1, prepend=previous.expand(k, 1, m))
        return (du.square() * self.weight.to(controls)).sum((1, 2))


class NavigationCostConfig(BaseModel):
    """Weights and limits of the navigation cost; costs are unitless, the units below are the inputs'."""

    model_config = ConfigDict(frozen=True)

    path_weight: float = Field(default=2.0, ge=0, description="per m^2 of distance to the path, per step")
    progress_weight: float = Field(
        default=3.0, ge=0, description="per m of arc length left to the goal (terminal)"
    )
    arrival_weight: float = Field(
        default=0.3,
        ge=0,
        description="per m of arc length left to the goal, per step: arriving sooner is cheaper",
    )
    roll_soft: float = Field(default=0.2, gt=0, description="rad, |roll| penalised quadratically beyond this")
    pitch_soft: float = Field(
        default=0.26, gt=0, description="rad, |pitch| penalised quadratically beyond this"
    )
    tilt_weight: float = Field(
        default=50.0, ge=0, description="per rad^2 of roll or pitch beyond its soft limit"
    )
    roll_hard: float = Field(default=0.6, gt=0, description="rad, |roll| beyond this counts as rollover")
    pitch_hard: float = Field(default=0.6, gt=0, description="rad, |pitch| beyond this counts as rollover")
    rollover_cost: float = Field(default=1e4, ge=0, description="per step spent beyond a hard limit")
    effort_weight: float = Field(default=0.01, ge=0, description="per squared normalised control, per step")
    rate_weight: tuple[float, float] = Field(
        default=(0.0, 0.0),
        description="[steer, speed] per squared change of the normalised control from one period to the "
        "next, per step (client.costs.ControlRateCost; 0 leaves it out)",
    )
    # With client.dynamics.planar_variance the term is var(dx) + var(dy) in m^2 per step: about 0.004 m^2
    # at the prior's P_0 and a typical speed on the quick bundle (a novel vehicle's one-minute log), so
    # 30 makes it cost about what 0.25 m off the path does (2 * 0.25^2) until RLS shrinks P.
    uncertainty_weight: float = Field(
        default=30.0, ge=0, description="per unit of the uncertainty term, per step"
    )
    lookahead: float = Field(
        default=12.0,
        gt=0,
        description="m of arc length searched ahead of the vehicle (2 s at 5 m/s, and some)",
    )
    lookbehind: float = Field(default=2.0, ge=0, description="m of arc length behind the vehicle searched")

    @model_validator(mode="after")
    def _ordered(self) -> NavigationCostConfig:
        if not (self.roll_soft < self.roll_hard and self.pitch_soft < self.pitch_hard):
            raise ValueError("soft roll and pitch limits must lie below the hard (rollover) limits")
        return self


class NavigationCost:
    """Running and terminal cost of following ``path``, for :class:`client.mppi.MPPI`.

    ``running(state (K, n), u (K, m), t) -> (K,)`` and ``terminal(state (K, n)) -> (K,)`` with
    ``n >= 6`` (pose first). Call :meth:`anchor` with the vehicle's state before each control step: it
    advances the vehicle's progress along the path (from 0, the path start; see :meth:`reset`), which
    bounds every closest-point search to ``[progress - lookbehind, progress + lookahead]``.
    ``uncertainty(state, u, t) -> (K,)``, if given, adds ``uncertainty_weight`` times its value per
    step, to keep the vehicle away from where the model is unsure. ``device``: where the states to score
    live (the path is copied there; default: the path's own).
    """

    def __init__(
        self,
        path: ReferencePath,
        config: NavigationCostConfig | None = None,
        uncertainty: UncertaintyFn | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        self.path = path if device is None else path.to(device)
        self.config = config or NavigationCostConfig()
        self.uncertainty = uncertainty
        self._progress = 0.0

    @property
    def progress(self) -> float:
        """The vehicle's arc length along the path (m) at the last :meth:`anchor` (0 before any)."""
        return self._progress

    @property
    def remaining(self) -> float:
        """Arc length (m) from the last anchored position to the goal."""
        return self.path.length - self._progress

    def reset(self, progress: float = 0.0) -> None:
        """Restart at arc length ``progress`` (m); the default assumes the vehicle is at the path start."""
        if not 0.0 <= progress <= self.path.length:
            raise ValueError(f"progress must lie in [0, {self.path.length:.3f}] m, got {progress}")
        self._progress = float(progress)

    def anchor(self, state: Tensor) -> float:
        """Update the progress from the vehicle's current state (n,) (pose first); returns it (m)."""
        state = torch.as_tensor(state)
        if state.ndim != 1 or state.shape[0] < POSE_DIM:
            raise ValueError(f"state must have shape (n,) with n >= {POSE_DIM}, got {tuple(state.shape)}")
        progress = self._closest(state[[X, Y]].float())[1]
        self._progress = min(max(float(progress), 0.0), self.path.length)
        return self._progress

    def _window(self) -> tuple[float, float]:
        return (self._progress - self.config.lookbehind, self._progress + self.config.lookahead)

    def _closest(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """Distance to the path and progress (m), at most the path length, of points (..., 2) near the
        vehicle."""
        dist, s = self.path.closest(xy, self._window())
        if self.path.closed:
            # A loop's start is also its goal: take the arc offset from the vehicle's progress within
            # half a loop, so reversing from the start counts as going back, not as arriving.
            half = 0.5 * self.path.length
            s = self._progress + torch.remainder(s - self._progress + half, self.path.length) - half
        return dist, s.clamp(max=self.path.length)

    def _check(self, state: Tensor, u: Tensor | None = None) -> None:
        if state.ndim != 2 or state.shape[1] < POSE_DIM:
            raise ValueError(f"state must have shape (K, n) with n >= {POSE_DIM}, got {tuple(state.shape)}")
        if u is not None and (u.ndim != 2 or u.shape[0] != state.shape[0]):
            raise ValueError(f"u must have shape ({state.shape[0]}, m), got {tuple(u.shape)}")

    def attitude(self, roll: Tensor, pitch: Tensor) -> Tensor:
        """Tilt penalty for roll and pitch (...) (rad) -> (...): quadratic beyond the soft limits, plus
        ``rollover_cost`` where either is beyond its hard limit."""
        cfg = self.config
        over_roll = (roll.abs() - cfg.roll_soft).clamp(min=0.0)
        over_pitch = (pitch.abs() - cfg.pitch_soft).clamp(min=0.0)
        tilt = cfg.tilt_weight * (over_roll.square() + over_pitch.square())
        rolled = (roll.abs() > cfg.roll_hard) | (pitch.abs() > cfg.pitch_hard)
        return tilt + cfg.rollover_cost * rolled.to(tilt.dtype)

    def running(self, state: Tensor, u: Tensor, t: int) -> Tensor:
        """Cost (K,) of the states (K, n) reached by applying controls u (K, m) at step t."""
        self._check(state, u)
        cfg = self.config
        dist, s = self._closest(state[:, [X, Y]])
        cost = cfg.path_weight * dist.square() + cfg.arrival_weight * (self.path.length - s)
        cost = cost + self.attitude(state[:, ROLL], state[:, PITCH])
        cost = cost + cfg.effort_weight * u.square().sum(1)
        if self.uncertainty is not None:
            extra = self.uncertainty(state, u, t)
            if extra.shape != cost.shape:
                raise ValueError(f"uncertainty must return {tuple(cost.shape)}, got {tuple(extra.shape)}")
            cost = cost + cfg.uncertainty_weight * extra
        return cost

    def terminal(self, state: Tensor) -> Tensor:
        """Arc length still to drive (m) from the states (K, n) at the horizon end, weighted -> (K,)."""
        self._check(state)
        return self.config.progress_weight * (self.path.length - self._closest(state[:, [X, Y]])[1])
