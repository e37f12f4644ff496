"""Online refinement of the function-encoder coefficients by recursive least squares (paper Algorithm 1).

The basis is fixed on the vehicle; only alpha (K_b,) and its covariance P (K_b, K_b) change, so the
cost of an update depends on the buffer size B and K_b only, never on how long the vehicle has driven.
Everything is float64 numpy. Rows and targets are those of :mod:`vertiakd.function_encoder`: the basis
outputs G (6, K_b) of one transition and its increments y = x_{t+1} - s0 (6,) in m and rad.

Beyond the paper, for a vehicle (each documented where it acts):

* transitions with NaN/Inf rows or targets, or whose innovation is implausible under the current
  model (chi-square gate), are rejected and counted instead of entering the buffer;
* the covariance update uses the Joseph form, which equals line 10 of Algorithm 1 for the optimal gain
  but keeps P symmetric positive semi-definite under rounding; P is re-symmetrised and, if a Cholesky
  check fails, its eigenvalues are floored;
* forgetting (P / gamma) with uninformative data grows P without bound ("covariance wind-up"), so the
  discounted P is scaled down whenever its trace would exceed ``p_max``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from vertiakd.config import NEXT_STATE_DIM, RLSConfig


def _f64(a: Any) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


class RLS:
    """Algorithm 1: alpha_0 = alpha_prior, P_0 = lam^-1 I; every B accepted transitions one update.

    Args:
        alpha_prior: (K_b,) initial coefficients.
        lam: lambda of P_0 = I / lam, the trust in the prior (preset ``rls.prior_lambda``).
        gamma: forgetting factor in (0, 1].
        noise: Q, the variance of one target row: a scalar (Q = noise I) or (6,) per component
            [dx, dy, dz, droll, dpitch, dyaw] (m^2, rad^2), repeated over the B transitions.
        buffer: B, transitions per update.
        p_max: bound on trace(P) after forgetting.
        outlier_chi2: reject a transition whose innovation r = y - G alpha has
            r^T (G P G^T + Q)^-1 r above this (chi-square, 6 degrees of freedom); ``math.inf`` disables.
    """

    def __init__(
        self,
        alpha_prior: Any,
        lam: float,
        gamma: float = 0.98,
        noise: float | Any = 1e-2,
        buffer: int = 10,
        p_max: float = 1e6,
        outlier_chi2: float = 50.0,
    ) -> None:
        alpha = _f64(alpha_prior)
        if alpha.ndim != 1 or alpha.size == 0 or not np.isfinite(alpha).all():
            raise ValueError(f"alpha_prior must be a finite (K_b,) vector, got shape {alpha.shape}")
        if not lam > 0:
            raise ValueError(f"lam must be positive (P_0 = I / lam), got {lam}")
        if not 0 < gamma <= 1:
            raise ValueError(f"forgetting factor gamma must be in (0, 1], got {gamma}")
        if buffer < 1:
            raise ValueError(f"buffer size B must be at least 1, got {buffer}")
        q = _f64(noise)
        q = np.full(NEXT_STATE_DIM, float(q)) if q.ndim == 0 else q
        if q.shape != (NEXT_STATE_DIM,) or not (np.isfinite(q).all() and (q > 0).all()):
            raise ValueError(f"noise Q must be positive: a scalar or ({NEXT_STATE_DIM},), got {noise!r}")
        k = alpha.size
        if not p_max >= k / lam:
            raise ValueError(f"p_max={p_max:g} must be at least trace(P_0) = K_b / lam = {k / lam:g}")
        if not outlier_chi2 > 0:
            raise ValueError(
                f"outlier_chi2 must be positive (math.inf disables the gate), got {outlier_chi2}"
            )
        self.n_basis, self.gamma, self.buffer_size = k, float(gamma), int(buffer)
        self.p_max, self.outlier_chi2 = float(p_max), float(outlier_chi2)
        self._q6 = q
        self._q = np.tile(self._q6, buffer)  # diagonal of Q for the stacked B * 6 rows
        self._alpha = alpha.copy()
        self._P = np.eye(k) / lam
        self._G = np.empty((buffer, NEXT_STATE_DIM, k))
        self._y = np.empty((buffer, NEXT_STATE_DIM))
        self._n = 0
        self.updates = 0
        self.rejected_nonfinite = 0
        self.rejected_outliers = 0
        self.failed_updates = 0  # numerically failed updates, skipped with alpha and P unchanged
        self.capped = 0  # updates whose discounted covariance hit the trace bound

    @classmethod
    def from_config(cls, alpha_prior: Any, cfg: RLSConfig) -> RLS:
        """From the preset's ``rls`` section (P_0 = I / ``cfg.prior_lambda``)."""
        return cls(
            alpha_prior, cfg.prior_lambda, cfg.forgetting, cfg.noise, cfg.buffer, cfg.p_max, cfg.outlier_chi2
        )

    @property
    def alpha(self) -> np.ndarray:
        """Current coefficients (K_b,), a copy."""
        return self._alpha.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Current coefficient covariance P (K_b, K_b), a copy (symmetric positive definite)."""
        return self._P.copy()

    @property
    def buffered(self) -> int:
        """Transitions waiting in the buffer."""
        return self._n

    def prediction_covariance(self, G: Any) -> np.ndarray:
        """Covariance G P G^T (..., 6, 6) of the predicted increments for basis outputs G (..., 6, K_b)."""
        g = _f64(G)
        if g.shape[-2:] != (NEXT_STATE_DIM, self.n_basis):
            raise ValueError(f"G must be (..., {NEXT_STATE_DIM}, {self.n_basis}), got {g.shape}")
        return g @ self._P @ np.swapaxes(g, -1, -2)

    def stats(self) -> dict[str, int]:
        return {
            "updates": self.updates,
            "rejected_nonfinite": self.rejected_nonfinite,
            "rejected_outliers": self.rejected_outliers,
            "failed_updates": self.failed_updates,
            "capped": self.capped,
            "buffered": self._n,
        }

    def observe(self, G_row: Any, y: Any) -> bool:
        """Lines 3-13: append one transition's G (6, K_b) and y (6,); update when B are buffered.

        Returns True when this call ran an update. Bad data is rejected and counted, never raised;
        wrong shapes are programming errors and raise ValueError.
        """
        g, t = _f64(G_row), _f64(y)
        if g.shape != (NEXT_STATE_DIM, self.n_basis) or t.shape != (NEXT_STATE_DIM,):
            raise ValueError(
                f"need G_row ({NEXT_STATE_DIM}, {self.n_basis}) and y ({NEXT_STATE_DIM},), "
                f"got {g.shape} and {t.shape}"
            )
        if not (np.isfinite(g).all() and np.isfinite(t).all()):
            self.rejected_nonfinite += 1
            return False
        if math.isfinite(self.outlier_chi2):
            r = t - g @ self._alpha
            s = g @ self._P @ g.T + np.diag(self._q6)
            try:
                d2 = float(r @ np.linalg.solve(s, r))
            except np.linalg.LinAlgError:
                d2 = math.inf
            if not d2 <= self.outlier_chi2:
                self.rejected_outliers += 1
                return False
        self._G[self._n], self._y[self._n] = g, t
        self._n += 1
        if self._n < self.buffer_size:
            return False
        self._n = 0  # line 11: the buffer is cleared whether or not the update succeeds
        return self._update(self._G.reshape(-1, self.n_basis), self._y.reshape(-1))

    def _update(self, G: np.ndarray, y: np.ndarray) -> bool:
        """Lines 5-10 on the stacked G_t (B*6, K_b) and y_t (B*6,)."""
        P = self._P / self.gamma  # line 6
        trace = float(np.trace(P))
        if trace > self.p_max:  # wind-up bound: scale the discounted covariance back to the cap
            P *= self.p_max / trace
            self.capped += 1
        GP = G @ P
        S = GP @ G.T + np.diag(self._q)  # line 7
        try:
            K = np.linalg.solve(S, GP).T  # line 8: P G^T S^-1 (S and P symmetric)
        except np.linalg.LinAlgError:
            self.failed_updates += 1
            return False
        alpha = self._alpha + K @ (y - G @ self._alpha)  # line 9
        A = np.eye(self.n_basis) - K @ G
        P_new = A @ P @ A.T + (K * self._q) @ K.T  # line 10 in Joseph form
        P_new = 0.5 * (P_new + P_new.T)
        if not (np.isfinite(alpha).all() and np.isfinite(P_new).all()):
            self.failed_updates += 1
            return False
        try:
            np.linalg.cholesky(P_new)
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(P_new)
            P_new = (v * np.maximum(w, 1e-12 * max(1.0, float(w.max())))) @ v.T
        self._alpha, self._P = alpha, P_new
        self.updates += 1
        return True
