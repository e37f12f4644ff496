"""How much of a one-step increment does the paper's state explain, and how much do the previous steps add?

The paper's state ``x_t = [0, 0, 0, roll, pitch, 0, yaw rate, speed]`` (Sec. IV-A) carries the rates of
the step just taken (in the logs the speed is exactly ``dx_{t-1} / dt``), not how they are changing.
Where the vehicle answers its commands with a lag (motor and tyre dynamics, suspension), the next
increment also depends on that hidden change, which no model of ``(x_t, u_t, e_t)`` can see: the
function encoder's one-step error then has a floor that neither more training nor better coefficients
remove, and 64-step rollouts integrate it.

This probe measures that floor without any trained model. For every log it fits, by ridge regression
on half of the episodes, each increment ``y = x_{t+1} - s0``
(:func:`vertiakd.function_encoder.increment_targets`) on features of the paper's state and control,
and again with the speed, lateral speed, yaw rate and control of the previous 1 .. ``lags`` steps
added, and scores R^2 on the other half. Every feature set is scored on the same transitions (those
with ``lags`` earlier steps in their episode). A linear model bounds from below what a feature set
explains, so a rise with history is a lower bound on what the state leaves out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from vertiakd.config import DT
from vertiakd.experiments.statistics import paired_difference
from vertiakd.fe_training import pose_errors
from vertiakd.frames import compose
from vertiakd.function_encoder import increment_targets, ridge_coefficients
from vertiakd.logs import Log

COMPONENTS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")  # increment_targets' columns (m, rad)
_ROLL, _PITCH, _YAW_RATE, _SPEED = 3, 4, 6, 7  # columns of x_t
RIDGE = 1e-3  # lambda per fitting transition, on z-scored regressors
ZERO_MOTION = "zero motion"  # the rollout rows' reference: the pose held at the start of the window


History = list[
    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
]  # per lag: v, v_lat, yaw rate (W,), u (W, 2)
# Extra regressors of a transition from its start pose: (n, 6) world poses -> (n, E).
PoseRegressors = Callable[[np.ndarray], np.ndarray]


def _columns(
    roll: np.ndarray,
    pitch: np.ndarray,
    yaw_rate: np.ndarray,
    speed: np.ndarray,
    u: np.ndarray,
    history: History,
) -> np.ndarray:
    """(W, 9 + 5 * len(history)) regressors: roll, pitch, yaw rate, speed, u (W, 2), the products of the
    speed with the yaw rate and with each control, then the speed, lateral speed, yaw rate and control of
    each earlier step."""
    columns = [roll, pitch, yaw_rate, speed, *u.T, speed * yaw_rate, *(speed[:, None] * u).T]
    for v, lateral, w, c in history:
        columns += [v, lateral, w, *c.T]
    return np.stack(columns, axis=1)


def _float64(log: Log) -> tuple[np.ndarray, np.ndarray]:
    return log.x.astype(np.float64), log.u.astype(np.float64)


def _history(log: Log, x: np.ndarray, u: np.ndarray, rows: np.ndarray, lags: int) -> History:
    """Per lag k = 1 .. ``lags`` of the rows t: speed, yaw rate and control of step t - k, and the lateral
    speed over the step from t - k to t - k + 1. The paper's state holds no lateral speed, and the
    sideways slip of the step just taken is what tells a car sliding out of a turn from one gripping.
    ``x`` (N, 8) and ``u`` (N, 2): the log's arrays in float64 (:func:`_float64`)."""
    return [
        (x[rows - k, _SPEED], increments(log, rows - k)[:, 1] / DT, x[rows - k, _YAW_RATE], u[rows - k])
        for k in range(1, lags + 1)
    ]


def features(log: Log, rows: np.ndarray, lags: int, terrain: PoseRegressors | None = None) -> np.ndarray:
    """(len(rows), 9 + 5 * lags [+ E]) regressors of the transitions ``rows`` (:func:`_columns` of x_t,
    u_t and steps t - 1 .. t - ``lags``, then ``terrain`` of the start poses). Every row needs ``lags``
    earlier rows in its episode (:func:`usable_rows`)."""
    x, u = _float64(log)
    F = _columns(
        x[rows, _ROLL],
        x[rows, _PITCH],
        x[rows, _YAW_RATE],
        x[rows, _SPEED],
        u[rows],
        _history(log, x, u, rows, lags),
    )
    if terrain is None:
        return F
    return np.concatenate([F, terrain(log.pose[rows].astype(np.float64))], axis=1)


def increments(log: Log, rows: np.ndarray) -> np.ndarray:
    """(len(rows), 6) targets y = x_{t+1} - s0 of the transitions ``rows`` (m, rad; ``COMPONENTS``)."""
    x, x_next = (torch.from_numpy(a[rows].astype(np.float64)) for a in (log.x, log.x_next))
    return increment_targets(x, x_next).numpy()


def usable_rows(log: Log, lags: int) -> np.ndarray:
    """Rows t whose episode also holds rows t - 1 .. t - ``lags``."""
    slices = list(log.episode_slices())
    first = np.repeat([s.start for s in slices], [s.stop - s.start for s in slices])
    return np.flatnonzero(np.arange(len(log)) - first >= lags)


def episode_halves(
    log: Log, rows: np.ndarray, seed: int, episodes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(fit, score) boolean masks over ``rows``: the episode ids ``episodes`` (default those of ``rows``)
    in two seeded halves, so no episode is in both; logs split over the same ids get the same halves.
    ValueError when there are fewer than two episodes."""
    if episodes is None:
        episodes = np.unique(log.episode[rows])
    if len(episodes) < 2:
        raise ValueError(
            f"log {log.meta.vehicle_id or '?'} in world {log.meta.world_id} has {len(episodes)} usable "
            "episode(s); fitting on some episodes and scoring on others needs at least 2"
        )
    shuffled = np.random.default_rng(seed).permutation(episodes)
    fit = np.isin(log.episode[rows], shuffled[: len(shuffled) // 2])
    return fit, ~fit


def r_squared(y: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """(C,) 1 - MSE / variance per column of y (n, C) against ``predicted`` (n, C)."""
    if y.shape != predicted.shape or y.ndim != 2:
        raise ValueError(
            f"y and predicted must be the same (n, C) shape, got {y.shape} and {predicted.shape}"
        )
    return 1.0 - np.square(y - predicted).mean(axis=0) / y.var(axis=0)


def polynomial(F: np.ndarray, degree: int) -> np.ndarray:
    """F (m, K) with, for degree 2, every product of two of its columns appended: (m, K + K (K + 1) / 2)."""
    if degree == 1:
        return F
    if degree != 2:
        raise ValueError(f"polynomial features of degree 1 or 2, got {degree}")
    i, j = np.triu_indices(F.shape[1])
    return np.concatenate([F, F[:, i] * F[:, j]], axis=1)


@dataclass(frozen=True)
class LinearModel:
    """A ridge regression of the 6 increments on one feature set (:func:`fit_ridge`)."""

    mean: np.ndarray  # (P,) regressor means on the fitting rows
    std: np.ndarray  # (P,) their standard deviations (1 for a constant regressor)
    y_mean: np.ndarray  # (C,) target means
    coef: np.ndarray  # (C, P) coefficients on the z-scored regressors
    degree: int = 1  # of the polynomial features of F the regressors are (:func:`polynomial`)
    bounds: tuple[np.ndarray, np.ndarray] | None = None  # (K,) each: F is clipped to these first

    def predict(self, F: np.ndarray) -> np.ndarray:
        """F (m, K) -> (m, C)."""
        if self.bounds is not None:
            F = np.clip(F, *self.bounds)
        return ((polynomial(F, self.degree) - self.mean) / self.std) @ self.coef.T + self.y_mean


def fit_ridge(
    F: np.ndarray, y: np.ndarray, lam: float = RIDGE, degree: int = 1, clip: bool = False
) -> LinearModel:
    """Ridge regression of y (n, C) on the polynomial features of F (n, K) up to ``degree``; with
    ``clip``, the model clips F to the range it was fitted on, so that a rollout that leaves its data
    saturates instead of growing without bound.

    The regressors are z-scored and the targets centred, then every component is solved by Eqn. 2's
    solver (:func:`vertiakd.function_encoder.ridge_coefficients`) with ``lam`` per row: the controls of
    consecutive steps are nearly collinear, and plain least squares extrapolated them wildly on the
    other episodes."""
    bounds = (F.min(axis=0), F.max(axis=0)) if clip else None
    F = polynomial(F, degree)
    mean, std = F.mean(axis=0), F.std(axis=0)
    std[std == 0] = 1.0  # a constant regressor stays at 0
    y_mean = y.mean(axis=0)
    G = torch.from_numpy((F - mean) / std)
    targets = torch.from_numpy(y - y_mean).T  # (C, n)
    coef = ridge_coefficients(G.expand(targets.shape[0], *G.shape), targets, lam * len(F))
    return LinearModel(mean, std, y_mean, coef.numpy(), degree, bounds)


def rollout_starts(
    log: Log, rows: np.ndarray, horizon: int, lags: int, stride: int | None = None
) -> np.ndarray:
    """Starts of windows of ``horizon`` transitions, ``stride`` apart (default ``horizon``: not
    overlapping), among ``rows``, each with ``lags`` earlier steps in its episode."""
    usable = np.intersect1d(usable_rows(log, lags), rows)
    return np.intersect1d(log.window_starts(horizon, stride or horizon), usable).astype(np.int64)


def linear_rollout(
    model: LinearModel,
    log: Log,
    starts: np.ndarray,
    horizon: int,
    lags: int,
    terrain: PoseRegressors | None = None,
) -> np.ndarray:
    """Table I's pose errors (W, horizon, 6) of ``model`` rolled out from the true state (and ``lags``
    earlier steps) at each start with the recorded controls: each predicted increment gives the next
    state as a function encoder's rollout does (:func:`vertiakd.function_encoder.next_state`: roll and
    pitch absolute, yaw rate dyaw / dt, speed dx / dt), and the pose is composed step by step. A model
    fitted with ``terrain`` regressors gets them at each predicted pose, as a function encoder gets the
    terrain patch under it."""
    x, u = _float64(log)
    roll, pitch, w, v = (x[starts, c] for c in (_ROLL, _PITCH, _YAW_RATE, _SPEED))
    history = _history(log, x, u, starts, lags)
    pose = torch.from_numpy(log.pose[starts].astype(np.float64))
    predicted = []
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging rollout may overflow: _window_mse
        for t in range(horizon):
            ut = u[starts + t]
            F = _columns(roll, pitch, w, v, ut, history)
            if terrain is not None:
                F = np.concatenate([F, terrain(pose.numpy())], axis=1)
            step = model.predict(F)
            lateral = step[:, 1] / DT
            step[:, 3] += roll
            step[:, 4] += pitch
            pose = compose(pose, torch.from_numpy(step))
            predicted.append(pose)
            history = [(v, lateral, w, ut), *history[:-1]] if lags else []
            roll, pitch, w, v = step[:, 3], step[:, 4], step[:, 5] / DT, step[:, 0] / DT
    return pose_errors(*_true_path(log, starts, horizon), torch.stack(predicted, 1)).numpy()


def _true_path(log: Log, starts: np.ndarray, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The recorded world poses (W, horizon, 6) and x_{t+1} (W, horizon, 6) of the windows at ``starts``."""
    window = starts[:, None] + np.arange(horizon)
    return torch.from_numpy(log.pose[window]), torch.from_numpy(log.x_next[window].astype(np.float64))


def _window_mse(errors: np.ndarray, short: int) -> dict[str, list[float | None]]:
    """Per window, Table I's pose MSE of errors (W, T, 6) over all T steps and over the first ``short``;
    None for a window whose rollout diverged (a linear model of an unstable recursion overflows)."""
    with np.errstate(over="ignore", invalid="ignore"):
        sq = np.square(errors)
        horizon, first = sq.mean(axis=(1, 2)), sq[:, :short].mean(axis=(1, 2))

    def listed(mse: np.ndarray) -> list[float | None]:  # None: the rollout diverged (JSON has no inf)
        return [float(v) if np.isfinite(v) else None for v in mse.round(6)]

    return {"horizon": listed(horizon), "short": listed(first)}


def probe_log(log: Log, lags: int = 2, seed: int = 0, horizon: int = 64, short: int = 16) -> dict[str, Any]:
    """The log's row of the study, for history 0 .. ``lags``: the held-out R^2 of every increment
    component, and Table I's pose MSE over ``horizon`` steps and their first ``short`` of the linear
    models rolled out on the scoring episodes' windows (with the zero-motion error beside them)."""
    if lags < 0:
        raise ValueError(f"lags must be >= 0, got {lags}")
    if not 1 <= short <= horizon:
        raise ValueError(f"need 1 <= short <= horizon, got short={short}, horizon={horizon}")
    name = f"log {log.meta.vehicle_id or '?'} in world {log.meta.world_id}"
    rows = usable_rows(log, lags)
    if not len(rows):
        raise ValueError(f"{name}: no transition has {lags} earlier steps in its episode")
    n_features = features(log, rows[:1], lags).shape[1]
    fit, score = episode_halves(log, rows, seed)
    if min(fit.sum(), score.sum()) <= n_features:
        raise ValueError(
            f"{name}: {int(fit.sum())} fitting and {int(score.sum())} scoring transitions; each half needs "
            f"more than the {n_features} regressors"
        )
    starts = rollout_starts(log, rows[score], horizon, lags)
    y = increments(log, rows)
    r2: dict[str, Any] = {}
    pose: dict[str, Any] = {}
    for history in range(lags + 1):
        F = features(log, rows, history)
        model = fit_ridge(F[fit], y[fit])
        r2[str(history)] = dict(
            zip(COMPONENTS, r_squared(y[score], model.predict(F[score])).round(4).tolist(), strict=True)
        )
        if len(starts):
            pose[str(history)] = _window_mse(linear_rollout(model, log, starts, horizon, history), short)
    if len(starts):
        true_poses, truth = _true_path(log, starts, horizon)
        still = pose_errors(true_poses, truth, true_poses[:, :1].expand_as(true_poses)).numpy()
        pose[ZERO_MOTION] = _window_mse(still, short)
    return {
        "vehicle": log.meta.vehicle_id or "?",
        "world": log.meta.world_id,
        "transitions": {"fit": int(fit.sum()), "score": int(score.sum())},
        "windows": len(starts),
        "r2": r2,
        "window_pose_mse": pose,
    }


def history_study(
    logs: Sequence[Log], lags: int = 2, seed: int = 0, horizon: int = 64, short: int = 16
) -> list[dict[str, Any]]:
    """:func:`probe_log` of every log."""
    if not logs:
        raise ValueError("no logs to probe")
    return [probe_log(log, lags, seed, horizon, short) for log in logs]


def summarize(rows: Sequence[dict[str, Any]], seed: int = 0) -> dict[str, Any]:
    """``r2``: per history length and component, median, min and max of the held-out R^2 over the logs.
    ``rollout``: the windows of every log pooled (those where every model's rollout stayed finite); per
    history length (and zero motion) the mean pose MSE over the horizon and its first steps, and for each
    history length above 0 the paired difference from the paper's state (mean and 95% bootstrap
    interval, :func:`paired_difference`)."""
    r2: dict[str, dict[str, dict[str, float]]] = {}
    for history in rows[0]["r2"]:
        r2[history] = {}
        for c in COMPONENTS:
            values = np.array([r["r2"][history][c] for r in rows])
            r2[history][c] = {
                "median": round(float(np.median(values)), 4),
                "min": round(float(values.min()), 4),
                "max": round(float(values.max()), 4),
            }
    scored = [r for r in rows if r["windows"]]
    models = list(scored[0]["window_pose_mse"]) if scored else []
    pooled = {
        (model, part): np.concatenate(
            [np.array(r["window_pose_mse"][model][part], dtype=np.float64) for r in scored]
        )
        for model in models
        for part in ("horizon", "short")
    }
    finite = np.logical_and.reduce([np.isfinite(v) for v in pooled.values()]) if pooled else np.zeros(0, bool)
    rollout: dict[str, Any] = {
        "windows": int(finite.sum()),
        # windows left out of the pooled figures because this model's rollout diverged there
        "diverged": {m: int((~np.isfinite(pooled[m, "horizon"])).sum()) for m in models},
    }
    if rollout["windows"] >= 2:
        for part in ("horizon", "short"):
            kept = {m: pooled[m, part][finite] for m in models}
            rollout[part] = {m: round(float(v.mean()), 4) for m, v in kept.items()}
            rollout[f"{part}_paired_vs_0"] = {
                m: {k: round(d, 4) for k, d in paired_difference(v, kept["0"], seed).items()}
                for m, v in kept.items()
                if m not in ("0", ZERO_MOTION)
            }
    return {"r2": r2, "rollout": rollout}


def plot(
    rows: Sequence[dict[str, Any]],
    summary: dict[str, Any],
    path: Path,
    components: Sequence[str] = ("dx", "dy", "dyaw"),
) -> None:
    """One panel per component, each log's held-out R^2 against the number of previous steps added; a
    last panel with the pooled rollout pose MSE relative to the paper's state (:func:`summarize`)."""
    histories = [int(h) for h in rows[0]["r2"]]
    fig, axes = plt.subplots(1, len(components) + 1, figsize=(4.2 * (len(components) + 1), 3.6))
    for ax, c in zip(axes, components, strict=False):
        for r in rows:
            ax.plot(histories, [r["r2"][str(h)][c] for h in histories], color="0.6", lw=0.8, marker=".")
        median = [np.median([r["r2"][str(h)][c] for r in rows]) for h in histories]
        ax.plot(histories, median, color="C0", lw=2.2, marker="o", label="median over logs")
        ax.set_title(f"{c}: held-out one-step R$^2$")
    axes[0].legend(loc="lower right")
    ax = axes[-1]
    rollout = summary["rollout"]
    for i, part in enumerate(p for p in ("short", "horizon") if p in rollout):
        base = rollout[part]["0"]
        ax.plot(
            histories,
            [100 * (rollout[part][str(h)] / base - 1) for h in histories],
            color=f"C{i + 1}",
            lw=2.2,
            marker="o",
            label=f"{'first steps' if part == 'short' else 'whole horizon'} (paper's state: {base:.3f})",
        )
    ax.axhline(0, color="0.4", lw=0.8)
    ax.set_ylabel("% change of the pooled mean")
    ax.set_title(f"linear rollouts, pose MSE ({rollout['windows']} windows)")
    ax.legend(loc="lower left", fontsize=8)
    for ax in axes:
        ax.set_xticks(histories)
        ax.set_xlabel("previous steps in the features")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
