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
and again with the speed, yaw rate and control of the previous 1 .. ``lags`` steps added, and scores
R^2 on the other half. Every feature set is scored on the same transitions (those with ``lags``
earlier steps in their episode). A linear model bounds from below what a feature set explains, so a
rise with history is a lower bound on what the state leaves out.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from vertiakd.function_encoder import ridge_coefficients
from vertiakd.logs import Log

COMPONENTS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")  # increment_targets' columns (m, rad)
_ROLL, _PITCH, _YAW_RATE, _SPEED = 3, 4, 6, 7  # columns of x_t
RIDGE = 1e-3  # lambda per fitting transition, on z-scored regressors


def _targets(log: Log) -> np.ndarray:
    """(N, 6) float64 increments x_{t+1} - s0 (the numpy twin of ``increment_targets``)."""
    y = log.x_next.astype(np.float64)
    y[:, 3] -= log.x[:, _ROLL]
    y[:, 4] -= log.x[:, _PITCH]
    return y


def features(log: Log, rows: np.ndarray, lags: int) -> np.ndarray:
    """(len(rows), 9 + 4 * lags) regressors of the transitions ``rows``: roll, pitch, yaw rate and speed
    of x_t, u_t, the products of the speed with the yaw rate and with each control, then for each lag
    k = 1 .. ``lags`` the speed, yaw rate and control of step t - k. Every row needs ``lags`` earlier
    rows in its episode (:func:`usable_rows`)."""
    x, u = log.x.astype(np.float64), log.u.astype(np.float64)
    v, w = x[rows, _SPEED], x[rows, _YAW_RATE]
    columns = [x[rows, _ROLL], x[rows, _PITCH], w, v, *u[rows].T, v * w, *(v[:, None] * u[rows]).T]
    for k in range(1, lags + 1):
        columns += [x[rows - k, _SPEED], x[rows - k, _YAW_RATE], *u[rows - k].T]
    return np.stack(columns, axis=1)


def usable_rows(log: Log, lags: int) -> np.ndarray:
    """Rows t whose episode also holds rows t - 1 .. t - ``lags``."""
    slices = list(log.episode_slices())
    first = np.repeat([s.start for s in slices], [s.stop - s.start for s in slices])
    return np.flatnonzero(np.arange(len(log)) - first >= lags)


def episode_halves(log: Log, rows: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(fit, score) boolean masks over ``rows``: the episodes in two seeded halves, so no episode is in
    both. ValueError when the log has fewer than two episodes."""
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


def fit_and_predict(
    F_fit: np.ndarray, y_fit: np.ndarray, F_score: np.ndarray, lam: float = RIDGE
) -> np.ndarray:
    """Ridge regression of y_fit (n, C) on F_fit (n, P), applied to F_score (m, P) -> (m, C).

    The regressors are z-scored and the targets centred on the fitting rows, then every component is
    solved by Eqn. 2's solver (:func:`vertiakd.function_encoder.ridge_coefficients`) with ``lam`` per
    fitting row: the controls of consecutive steps are nearly collinear, and plain least squares
    extrapolated them wildly on the other episodes."""
    mean, std = F_fit.mean(axis=0), F_fit.std(axis=0)
    std[std == 0] = 1.0  # a constant regressor stays at 0
    y_mean = y_fit.mean(axis=0)
    G = torch.from_numpy((F_fit - mean) / std)
    y = torch.from_numpy(y_fit - y_mean).T  # (C, n)
    coef = ridge_coefficients(G.expand(y.shape[0], *G.shape), y, lam * len(F_fit))  # (C, P)
    return ((F_score - mean) / std) @ coef.numpy().T + y_mean


def probe_log(log: Log, lags: int = 2, seed: int = 0) -> dict[str, Any]:
    """Held-out R^2 of every increment component for history 0 .. ``lags``: the log's row of the study."""
    if lags < 0:
        raise ValueError(f"lags must be >= 0, got {lags}")
    rows = usable_rows(log, lags)
    if not len(rows):
        raise ValueError(
            f"log {log.meta.vehicle_id or '?'} in world {log.meta.world_id}: no transition has {lags} "
            "earlier steps in its episode"
        )
    n_features = features(log, rows[:1], lags).shape[1]
    fit, score = episode_halves(log, rows, seed)
    if min(fit.sum(), score.sum()) <= n_features:
        raise ValueError(
            f"log {log.meta.vehicle_id or '?'} in world {log.meta.world_id}: {int(fit.sum())} fitting and "
            f"{int(score.sum())} scoring transitions; each half needs more than the {n_features} regressors"
        )
    y = _targets(log)[rows]
    r2 = {}
    for history in range(lags + 1):
        F = features(log, rows, history)
        predicted = fit_and_predict(F[fit], y[fit], F[score])
        r2[str(history)] = dict(
            zip(COMPONENTS, r_squared(y[score], predicted).round(4).tolist(), strict=True)
        )
    return {
        "vehicle": log.meta.vehicle_id or "?",
        "world": log.meta.world_id,
        "transitions": {"fit": int(fit.sum()), "score": int(score.sum())},
        "r2": r2,
    }


def history_study(logs: Sequence[Log], lags: int = 2, seed: int = 0) -> list[dict[str, Any]]:
    """:func:`probe_log` of every log."""
    if not logs:
        raise ValueError("no logs to probe")
    return [probe_log(log, lags, seed) for log in logs]


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per history length and component: median, min and max of the held-out R^2 over the logs."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for history in rows[0]["r2"]:
        out[history] = {}
        for c in COMPONENTS:
            values = np.array([r["r2"][history][c] for r in rows])
            out[history][c] = {
                "median": round(float(np.median(values)), 4),
                "min": round(float(values.min()), 4),
                "max": round(float(values.max()), 4),
            }
    return out


def plot(
    rows: Sequence[dict[str, Any]], path: Path, components: Sequence[str] = ("dx", "dy", "dyaw")
) -> None:
    """One panel per component: each log's held-out R^2 against the number of previous steps added."""
    histories = [int(h) for h in rows[0]["r2"]]
    fig, axes = plt.subplots(1, len(components), figsize=(4.2 * len(components), 3.6), squeeze=False)
    for ax, c in zip(axes[0], components, strict=True):
        for r in rows:
            ax.plot(histories, [r["r2"][str(h)][c] for h in histories], color="0.6", lw=0.8, marker=".")
        median = [np.median([r["r2"][str(h)][c] for r in rows]) for h in histories]
        ax.plot(histories, median, color="C0", lw=2.2, marker="o", label="median over logs")
        ax.set_xticks(histories)
        ax.set_xlabel("previous steps in the features")
        ax.set_title(f"{c}: held-out one-step R$^2$")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
