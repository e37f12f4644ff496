"""Beyond the paper: the one-step position error on the adapted trials' own streams of the fixed prior,
the RLS alpha at each moment and a hindsight ridge alpha, binned over run time (the package docstring)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from vertiakd.experiments.common import OneStep
from vertiakd.function_encoder import ridge_coefficients
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.training_data import Rows, log_features

if TYPE_CHECKING:  # for the annotation only: world imports this module to run the study
    from vertiakd.experiments.navigation.world import Trial

SERIES = {"fixed": "fixed prior", "adapted": "RLS alpha at that moment", "hindsight": "hindsight ridge alpha"}


def stream_rows(models: TrainedModels, log: Log) -> OneStep:
    """Basis outputs G (n, 6, K_b) and targets y (n, 6) of every transition of a run's log, on its
    recorded patches (as the vehicle saw them, stored at float16)."""
    rows = Rows.build([log], log_features(models.terrain, [log]), models.basis.history)
    return OneStep.of(models.basis, rows.segments(np.arange(len(log)), 1))


def _bin_means(t: np.ndarray, errors: np.ndarray, edges: np.ndarray) -> list[float | None]:
    index = np.digitize(t, edges) - 1
    return [float(errors[index == b].mean()) if (index == b).any() else None for b in range(len(edges) - 1)]


def one_step_study(
    models: TrainedModels, alpha_prior: np.ndarray, trials: Sequence[Trial], bin_s: float
) -> dict[str, Any]:
    """One-step position errors (m) on the adapted trials' streams of the fixed prior, of the RLS alpha
    at each moment and of the hindsight ridge alpha (every trial's transitions, both modes), binned by
    ``bin_s`` s of run time; see the package docstring."""
    runs = [(t, t.result.log, stream_rows(models, t.result.log)) for t in trials if t.result.log is not None]
    if not runs:
        return {"transitions": 0, "bins": []}
    k = models.basis.n_basis
    G = torch.cat([rows.G for _, _, rows in runs]).reshape(-1, k)
    y = torch.cat([rows.y for _, _, rows in runs]).reshape(-1)
    lam = models.preset.function_encoder.ridge_lambda
    hindsight = ridge_coefficients(G.double(), y.double(), lam)
    prior = torch.from_numpy(alpha_prior)
    # The fixed trials tracked the prior's error online, on float32 patches: the batch recomputation on
    # the logged float16 patches must agree with it (the figure says how closely).
    recompute = [
        float(np.abs(rows.position_errors(prior) - t.online_errors).max())
        for t, _, rows in runs
        if t.mode == "fixed" and len(t.online_errors)
    ]

    adapted = [(t, log, rows) for t, log, rows in runs if t.mode == "adapted" and len(t.online_errors)]
    if not adapted:
        return {"transitions": 0, "bins": [], "hindsight_alpha": hindsight.tolist()}
    t_all = np.concatenate([log.t for _, log, _ in adapted]).astype(np.float64)
    series = {
        "fixed": np.concatenate([rows.position_errors(prior) for _, _, rows in adapted]),
        "adapted": np.concatenate([t.online_errors for t, _, _ in adapted]),
        "hindsight": np.concatenate([rows.position_errors(hindsight) for _, _, rows in adapted]),
    }
    # Half-open bins [a, b) whose last edge lies beyond the latest time: every transition falls in one.
    edges = bin_s * np.arange(int(np.floor(t_all.max() / bin_s)) + 2)
    per_bin = {name: _bin_means(t_all, e, edges) for name, e in series.items()}
    counts = np.bincount(np.digitize(t_all, edges) - 1, minlength=len(edges) - 1)
    first = t_all < edges[1]

    def means(mask: np.ndarray) -> dict[str, float | None]:
        return {n: float(e[mask].mean()) if mask.any() else None for n, e in series.items()}

    early, late = means(first), means(~first)

    def ratio(m: dict[str, float | None]) -> float | None:
        a, f = m["adapted"], m["fixed"]
        return None if a is None or not f else a / f

    falls = None
    if early["adapted"] is not None and late["adapted"] is not None:
        falls = late["adapted"] < early["adapted"]
    return {
        "series": SERIES,
        "bin_s": bin_s,
        "transitions": len(t_all),
        "bins": [
            {
                "t0_s": float(a),
                "t1_s": float(b),
                "transitions": int(n),
                **{f"{s}_m": per_bin[s][i] for s in series},
            }
            for i, (a, b, n) in enumerate(zip(edges[:-1], edges[1:], counts, strict=True))
        ],
        "mean_m": means(np.ones_like(first)),
        "first_bin_m": early,
        "after_first_bin_m": late,
        # Paired on the same transitions: the RLS alpha's error over the fixed prior's.
        "adapted_over_fixed": {"first_bin": ratio(early), "after_first_bin": ratio(late)},
        "adapted_error_falls": falls,
        "hindsight_alpha": hindsight.tolist(),
        "hindsight_transitions": int(G.shape[0] // 6),
        "recompute_max_abs_m": max(recompute) if recompute else None,
        "per_trial": [
            {
                "trial": t.plan.trial,
                "transitions": len(t.online_errors),
                "fixed_m": float(rows.position_errors(prior).mean()),
                "adapted_m": float(t.online_errors.mean()),
                "hindsight_m": float(rows.position_errors(hindsight).mean()),
            }
            for t, _, rows in adapted
        ],
    }
