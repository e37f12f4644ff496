"""VertiAKD's side of Table II (:func:`vertiakd_alphas`): its prior from the adaptation trajectories and
the ablations the issue names, each an alpha on the fleet basis, timed where obtaining it is the
adaptation:

* ``vertiakd``: the served prior, configuration given (conditional embeddings);
* ``unconditional``: the same prior without the configuration;
* ``plain_mean``: the plain mean of every descriptor's alpha*_k instead of the SWD weights;
* ``nearest_descriptor``: the alpha*_k of the descriptor nearest by SWD alone;
* ``rls_prior_<s>s`` / ``rls_zero_<s>s``: Algorithm 1 (:class:`vertiakd.rls.RLS`, the client's settings)
  over the first ``s`` seconds of the vehicle's streamed driving (its minute of adaptation trajectories,
  in order), from the prior and from alpha = 0;
* ``rls_zero_<n>traj``: RLS from zero over the largest adaptation set, how much data RLS alone needs;
* ``fleet_basis_eqn2``: Eqn. 2 on the largest adaptation set (the fleet basis' best fixed alpha).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch

from vertiakd.config import DT
from vertiakd.experiments.common import OneStep, trajectory_logs
from vertiakd.experiments.prediction import PreparedVehicle
from vertiakd.experiments.prediction.settings import PredictionSettings, minute_trajectories
from vertiakd.fe_training import TrajectorySegments, fit_coefficients
from vertiakd.prior import PriorEngine
from vertiakd.rls import RLS

STREAM_SECONDS = (30, 60)  # s of streamed driving behind the RLS rows (the 30 s and 60 s)


def _timed(make: Callable[[], np.ndarray | torch.Tensor], repeats: int = 1) -> tuple[torch.Tensor, float]:
    """``make()`` as a float tensor and its median wall time over ``repeats`` calls (s)."""
    seconds, value = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = make()
        seconds.append(time.perf_counter() - t0)
    return torch.as_tensor(np.asarray(value, dtype=np.float64)).float(), round(float(np.median(seconds)), 3)


def _rls(alpha0: np.ndarray, stream: OneStep, n: int, engine: PriorEngine) -> np.ndarray:
    """Algorithm 1 from ``alpha0`` (K_b,) over the first ``n`` transitions of ``stream``."""
    rls = RLS.from_config(alpha0, engine.models.preset.rls)
    G, y = stream.G[:n].double().numpy(), stream.y[:n].double().numpy()
    for g, t in zip(G, y, strict=True):
        rls.observe(g, t)
    return rls.alpha


def vertiakd_alphas(
    prep: PreparedVehicle,
    engine: PriorEngine,
    adaptation: dict[int, TrajectorySegments],
    settings: PredictionSettings,
) -> dict[str, tuple[str, torch.Tensor, float | None]]:
    """key -> (the data it used, alpha (K_b,), its wall time in s or None where it is not an adaptation).
    ``adaptation``: trajectories -> the novel vehicle's adaptation segments (the largest set feeds Eqn. 2
    and RLS from zero); the RLS rows stream the ``settings.adapt_minutes`` of Table I's second prior."""
    models = engine.models
    adapt_trajectories = settings.adapt_trajectories
    window = models.preset.encoder.window
    split = prep.split
    logs = trajectory_logs(prep.logs, split.adapt_starts[:adapt_trajectories], window)
    # The first call of a process pays for lazy imports: the median of three.
    prior, prior_s = _timed(lambda: engine.prior(logs, prep.config).alpha_prior, repeats=3)
    unconditional, _ = _timed(lambda: engine.prior(logs, None).alpha_prior)
    scores = engine.prior(logs, prep.config).descriptors
    nearest = min(scores, key=lambda d: d.swd).descriptor
    out: dict[str, tuple[str, torch.Tensor, float | None]] = {
        "vertiakd": (f"{adapt_trajectories} trajectories", prior, prior_s),
        "unconditional": (f"{adapt_trajectories} trajectories", unconditional, None),
        "plain_mean": ("none", models.alphas.mean(0).float(), None),
        "nearest_descriptor": (f"{adapt_trajectories} trajectories", models.alphas[nearest].float(), None),
    }
    n_minute = minute_trajectories(settings, window)
    stream_segments = prep.rows.segments(split.adapt_starts[:n_minute], window)
    stream = OneStep.of(models.basis, stream_segments)
    starts = {"prior": prior.double().numpy(), "zero": np.zeros(models.basis.n_basis)}
    for seconds in STREAM_SECONDS:
        n = min(round(seconds / DT), len(stream.y))
        for name, alpha0 in starts.items():
            alpha, s = _timed(partial(_rls, alpha0, stream, n, engine))
            out[f"rls_{name}_{seconds}s"] = (f"{n * DT:.0f} s stream", alpha, s)
    most = max(adaptation)
    big = OneStep.of(models.basis, adaptation[most])
    alpha, s = _timed(lambda: _rls(np.zeros(models.basis.n_basis), big, len(big.y), engine))
    out[f"rls_zero_{most}traj"] = (f"{most} trajectories", alpha, s)
    lam = models.preset.function_encoder.ridge_lambda
    alpha, s = _timed(lambda: fit_coefficients(models.basis, adaptation[most], lam))
    out["fleet_basis_eqn2"] = (f"{most} trajectories", alpha, s)
    return out
