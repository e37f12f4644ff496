"""The terrain-conditioned function encoder (paper Secs. III-D and IV-C): basis, least squares, prior
and prediction (its training and evaluation: :mod:`vertiakd.fe_training`).

ODE state and basis outputs
---------------------------
Each basis function i is a neural ODE on the 6-d state ``s = [dx, dy, dz, roll, pitch, dyaw]`` (m, rad)
in the gravity-aligned body frame of step t. It starts from ``s0 = [0, 0, 0, roll_t, pitch_t, 0]``
(:func:`initial_state`) and is integrated over one control period dt = 0.1 s with RK4, holding the
control and the terrain constant (zero-order hold). The basis output is the increment
``G_i = s_i(dt) - s0``, so the model of the paper's Delta x_t = sum_i alpha_i G_i reads

    x_{t+1} = s0 + sum_i alpha_i G_i      (roll', pitch' absolute, as the state contract requires)

and the least-squares targets are ``y = x_{t+1} - s0`` (:func:`increment_targets`), in physical units
(m, rad) everywhere: in Eqn. 2, in RLS and in evaluation. Inside the vector field the ODE state enters
as its translation-invariant part ``[roll, pitch, dyaw]``; position does not.

State input and history
-----------------------
The basis reads the paper's x_t (8) extended by how its ``[yaw rate, speed]`` r changed over each of
the ``history`` steps before it, most recent first: ``x_in = [x_t, r_t - r_{t-1}, ..., r_{t-H+1} -
r_{t-H}]`` (8 + 2H, :func:`with_history`). The paper's state holds no acceleration, and this
simulator's drivetrain and tyres answer a command with a lag that only the previous steps show
(``vertiakd study history``); ``history = 0`` is the paper's state. Changes, not the earlier rates
themselves: z-scored, an earlier speed is all but a copy of v_t (their difference a few percent of
either), while the change is an input of its own scale. A rollout carries the history forward
(:func:`advance`).

Terrain
-------
Elevation and semantic autoencoder features arrive as spatial maps (N, C, H, W) (preset
``autoencoder.feature_shape``). Each goes through its own cross-attention branch: one query per sample
from the state-control features, keys and values from the H*W spatial tokens of C channels, each an
affine map of its token (channel normalisation folded in) plus, for keys, a learnt position embedding.
Because both maps are affine, attention runs on the raw C channels without forming the (N, H*W, D)
keys and values: ``q . k_j = (W_k^T q) . f_j + q . pos_j + const`` (the constant cancels in the
softmax) and ``sum_j a_j v_j = W_v (sum_j a_j f_j) + b_v``. That is exact, and with C = 4 channels
against D = 16 it moves several times less memory, which is what a batched MPPI step pays for.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiakd.config import CONTROL_DIM, DT, NEXT_STATE_DIM, STATE_DIM, FunctionEncoderConfig
from vertiakd.frames import compose, state_vector
from vertiakd.integrators import get_step, integrate

TerrainMaps = tuple[Tensor, Tensor]  # (elevation (N, C, H, W), semantic (N, C, H, W)) feature maps
TerrainFn = Callable[[Tensor], TerrainMaps]  # world poses (N, 6) -> features of patches at those poses
WorldTerrainFn = Callable[[Sequence[str], Tensor], TerrainMaps]  # (world ids (N,), poses (N, 6))
ProgressFn = Callable[[int, int, float], None]  # (steps done, total steps, last loss)

_ROLL, _PITCH, DYAW = 3, 4, 5  # columns of s and x_{t+1}; roll and pitch are also columns 3, 4 of x_t
_YAW_RATE, _SPEED = 6, 7  # columns of x_t


def check_shape(t: Tensor, shape: tuple[int | None, ...], name: str) -> None:
    """Raise a ValueError naming ``name`` unless ``t`` has ``shape`` (None matches any size)."""
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape, strict=True)):
        dims = ", ".join("*" if s is None else str(s) for s in shape)
        want = f"({dims},)" if len(shape) == 1 else f"({dims})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


# --- The ODE state contract -----------------------------------------------------------------------


def initial_state(x: Tensor) -> Tensor:
    """x_t (..., 8) -> s0 = [0, 0, 0, roll_t, pitch_t, 0] (..., 6), the start of every basis ODE."""
    s0 = torch.zeros(*x.shape[:-1], NEXT_STATE_DIM, dtype=x.dtype, device=x.device)
    s0[..., _ROLL] = x[..., _ROLL]
    s0[..., _PITCH] = x[..., _PITCH]
    return s0


def increment_targets(x: Tensor, x_next: Tensor) -> Tensor:
    """Least-squares targets y = x_{t+1} - s0 (..., 6): [dx, dy, dz, droll, dpitch, dyaw] (m, rad)."""
    return x_next - initial_state(x)


def input_dim(history: int) -> int:
    """Width of the basis' state input: x_t (8) and the change of [yaw rate, speed] over ``history``
    earlier steps."""
    if history < 0:
        raise ValueError(f"history must be >= 0 previous steps, got {history}")
    return STATE_DIM + 2 * history


def with_history(x: Tensor, episode: Tensor, history: int) -> Tensor:
    """The basis' state inputs (T, 8 + 2H) of consecutive states x (T, 8) in episodes (T,) (integer ids).

    Row t is x_t followed by r_{t-j+1} - r_{t-j} for j = 1..H, r = [yaw rate, speed] (rad/s, m/s) of
    the states of its own episode; before an episode's first state nothing is known of its
    acceleration, so the rates are taken as constant there (a zero change).
    """
    check_shape(x, (None, STATE_DIM), "x")
    check_shape(episode, (x.shape[0],), "episode")
    input_dim(history)
    t = torch.arange(x.shape[0])
    first = torch.ones_like(episode, dtype=torch.bool)
    first[1:] = episode[1:] != episode[:-1]
    start = torch.cummax(torch.where(first, t, torch.zeros_like(t)), 0).values  # first row of each episode
    rates = [x[torch.maximum(t - j, start)][:, _YAW_RATE:] for j in range(history + 1)]  # r_{t-j}
    return torch.cat([x, *(rates[j] - rates[j + 1] for j in range(history))], -1)


def advance(x_in: Tensor, x_next: Tensor, dt: float = DT) -> Tensor:
    """The next state input (..., 8 + 2H) of a rollout: x_in (..., 8 + 2H) stepped by a predicted
    x_{t+1} (..., 6); the change of the rates over the step just predicted comes first, the oldest
    change is dropped."""
    width = x_in.shape[-1] - STATE_DIM
    x = next_state(x_next, dt)
    change = x[..., _YAW_RATE:] - x_in[..., _YAW_RATE:STATE_DIM].to(x)
    return torch.cat([x, change, x_in[..., STATE_DIM:].to(x)], -1)[..., : STATE_DIM + width]


def next_state(x_next: Tensor, dt: float = DT) -> Tensor:
    """The state x_{t+1} (..., 8) that follows a predicted x_{t+1} (..., 6) in a rollout.

    Roll and pitch are the predicted absolute angles; the yaw rate is dyaw / dt (rad/s) and the speed is
    the forward displacement dx / dt (m/s), i.e. rates averaged over the step just predicted.
    """
    return state_vector(x_next[..., _ROLL], x_next[..., _PITCH], x_next[..., DYAW] / dt, x_next[..., 0] / dt)


# --- The basis ------------------------------------------------------------------------------------


def _stacked(n_basis: int, fan_in: int, fan_out: int) -> nn.Parameter:
    """(K, fan_in, fan_out) weights, each basis initialised like nn.Linear."""
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter(torch.empty(n_basis, fan_in, fan_out).uniform_(-bound, bound))


FoldedWeights = tuple[Tensor, Tensor, Tensor, Tensor]  # see TerrainConditionedBasis.folded_weights


class TerrainConditionedBasis(nn.Module):
    """K_b terrain-conditioned neural-ODE basis functions, evaluated as one batched computation.

    ``forward(x (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> G (N, 6, K_b)`` (m, rad).

    Shared encoders map the state and the control each to ``feature_dim`` features (16); two separate
    cross-attention branches (elevation, semantics) are fused into a ``feature_dim`` terrain feature.
    The concatenation h (N, 3 * feature_dim) feeds every basis vector field
    ``ds/dt = rate_scale * [motion head, attitude head](tanh(A_i h + B_i s_in + b_i))``: a trunk layer,
    then separate heads for [dx, dy, dz, dyaw] and for [roll, pitch]. All basis weights are stacked
    along a leading basis dimension and applied with batched matmuls.
    """

    # Normalisation buffers (see fit_normalization), declared for the type checker.
    x_mean: Tensor
    x_std: Tensor
    ode_mean: Tensor
    ode_std: Tensor
    rate_scale: Tensor
    elev_mean: Tensor
    elev_std: Tensor
    sem_mean: Tensor
    sem_std: Tensor

    def __init__(
        self,
        feature_shape: tuple[int, int, int],
        n_basis: int = 8,
        hidden: int = 64,
        feature_dim: int = 16,
        dt: float = DT,
        integrator: str = "rk4",
        history: int = 0,
    ) -> None:
        super().__init__()
        if len(feature_shape) != 3 or min(feature_shape) < 1:
            raise ValueError(f"feature_shape must be (C, H, W) positive, got {feature_shape}")
        if n_basis < 1 or hidden < 2 or feature_dim < 1:
            raise ValueError(
                f"need n_basis >= 1, hidden >= 2, feature_dim >= 1; got {n_basis}, {hidden}, {feature_dim}"
            )
        get_step(integrator)  # refuse unknown integrators at construction
        self.history, self.state_dim = int(history), input_dim(history)  # x_in (N, 8 + 2H)
        self.feature_shape = tuple(int(v) for v in feature_shape)
        self.n_basis, self.hidden, self.feature_dim = n_basis, hidden, feature_dim
        self.dt, self.integrator = float(dt), integrator
        channels, tokens = self.feature_shape[0], self.feature_shape[1] * self.feature_shape[2]
        d = feature_dim

        self.state_enc = nn.Linear(self.state_dim, d)
        self.control_enc = nn.Linear(CONTROL_DIM, d)
        # One projection to [keys | values] per branch; positions are added to the keys after projection
        # so that the projection stays per-pixel (see the module docstring).
        self.elev_kv = nn.Linear(channels, 2 * d)
        self.sem_kv = nn.Linear(channels, 2 * d)
        self.elev_pos = nn.Parameter(0.1 * torch.randn(tokens, d))
        self.sem_pos = nn.Parameter(0.1 * torch.randn(tokens, d))
        self.elev_query = nn.Linear(2 * d, d)
        self.sem_query = nn.Linear(2 * d, d)
        self.fuse = nn.Linear(2 * d, d)

        half = hidden // 2
        self._half = half
        self.w_in_h = _stacked(n_basis, 3 * d, hidden)
        self.w_in_s = _stacked(n_basis, 3, hidden)  # ODE-state input [roll, pitch, dyaw]
        self.b_in = nn.Parameter(torch.zeros(n_basis, 1, hidden))
        # First layers of both heads in one matmul: columns [:half] motion head, [half:] attitude head.
        self.w_head = _stacked(n_basis, hidden, hidden)
        self.b_head = nn.Parameter(torch.zeros(n_basis, 1, hidden))
        self.w_motion = _stacked(n_basis, half, 4)  # -> d[dx, dy, dz, dyaw]/dt
        self.b_motion = nn.Parameter(torch.zeros(n_basis, 1, 4))
        self.w_attitude = _stacked(n_basis, hidden - half, 2)  # -> d[roll, pitch]/dt
        self.b_attitude = nn.Parameter(torch.zeros(n_basis, 1, 2))

        # Fitted normalisation (fit_normalization); the defaults leave inputs and outputs unscaled.
        self.register_buffer("x_mean", torch.zeros(self.state_dim))
        self.register_buffer("x_std", torch.ones(self.state_dim))
        self.register_buffer("ode_mean", torch.zeros(3))  # rad, [roll, pitch, dyaw]
        self.register_buffer("ode_std", torch.ones(3))
        self.register_buffer("rate_scale", torch.ones(NEXT_STATE_DIM))  # m/s, rad/s per output component
        self.register_buffer("elev_mean", torch.zeros(channels))
        self.register_buffer("elev_std", torch.ones(channels))
        self.register_buffer("sem_mean", torch.zeros(channels))
        self.register_buffer("sem_std", torch.ones(channels))

    # -- construction ---------------------------------------------------------------------------

    @classmethod
    def from_config(
        cls, cfg: FunctionEncoderConfig, feature_shape: tuple[int, int, int]
    ) -> TerrainConditionedBasis:
        return cls(
            feature_shape, cfg.n_basis, cfg.hidden, cfg.feature_dim, cfg.dt, cfg.integrator, cfg.history
        )

    @property
    def spec(self) -> dict[str, Any]:
        """JSON-able constructor arguments: ``TerrainConditionedBasis(**spec)`` rebuilds the architecture."""
        return {
            "feature_shape": list(self.feature_shape),
            "n_basis": self.n_basis,
            "hidden": self.hidden,
            "feature_dim": self.feature_dim,
            "dt": self.dt,
            "integrator": self.integrator,
            "history": self.history,
        }

    @torch.no_grad()
    def fit_normalization(
        self, x: Tensor, x_next: Tensor, elev: Tensor | None = None, sem: Tensor | None = None
    ) -> None:
        """Fit the normalisation buffers from training transitions.

        x (M, 8 + 2H), x_next (M, 6); optional terrain features elev, sem (M, C, H, W) for per-channel
        statistics. Outputs are scaled by the RMS rate of each increment component (m/s, rad/s) so that
        every component starts at a comparable scale; a component that never moves in the data (RMS 0)
        gets a negligible output scale. Constant inputs (the zero columns of x_t) keep unit scale.
        """
        check_shape(x, (None, self.state_dim), "x")
        check_shape(x_next, (x.shape[0], NEXT_STATE_DIM), "x_next")
        if x.shape[0] < 2:
            raise ValueError(f"fit_normalization needs at least 2 transitions, got {x.shape[0]}")

        def safe(std: Tensor) -> Tensor:
            return torch.where(std > 1e-8, std, torch.ones_like(std))

        x, x_next = x.to(self.x_mean), x_next.to(self.x_mean)
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(safe(x.std(0)))
        y = increment_targets(x, x_next)
        rms = y.square().mean(0).sqrt()
        self.rate_scale.copy_(rms.clamp_min(1e-6) / self.dt)
        self.ode_mean.copy_(torch.stack([x[:, _ROLL].mean(), x[:, _PITCH].mean(), x.new_zeros(())]))
        self.ode_std.copy_(safe(torch.stack([x[:, _ROLL].std(), x[:, _PITCH].std(), rms[DYAW]])))
        for feats, mean, std, name in (
            (elev, self.elev_mean, self.elev_std, "elev"),
            (sem, self.sem_mean, self.sem_std, "sem"),
        ):
            if feats is None:
                continue
            check_shape(feats, (None, *self.feature_shape), name)
            flat = feats.to(mean).transpose(0, 1).reshape(self.feature_shape[0], -1)
            mean.copy_(flat.mean(1))
            std.copy_(safe(flat.std(1)))

    # -- evaluation -----------------------------------------------------------------------------

    def features(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """h = [state features, control features, fused terrain feature] (N, 3 * feature_dim).

        x (N, 8 + 2H), u (N, 2), terrain feature maps elev and sem (N, C, H, W) (see the module docstring
        for how the attention runs on their raw channels).
        """
        check_shape(x, (None, self.state_dim), "x")
        n = x.shape[0]
        check_shape(u, (n, CONTROL_DIM), "u")
        c, hh, ww = self.feature_shape
        check_shape(elev, (n, c, hh, ww), "elevation features")
        check_shape(sem, (n, c, hh, ww), "semantic features")
        d = self.feature_dim
        hx = torch.tanh(self.state_enc((x.to(self.x_mean) - self.x_mean) / self.x_std))
        hu = torch.tanh(self.control_enc(u.to(self.x_mean)))
        q_in = torch.cat([hx, hu], -1)
        scale = 1.0 / math.sqrt(d)

        def attend(
            query: nn.Linear, feats: Tensor, mean: Tensor, std: Tensor, proj: nn.Linear, pos: Tensor
        ) -> Tensor:
            weight = proj.weight / std  # (2D, C): channel normalisation folded into the projection
            w_k, w_v = weight[:d], weight[d:]
            b_v = proj.bias[d:] - w_v @ mean
            f = feats.to(mean).flatten(2)  # (N, C, HW) raw tokens
            q = query(q_in) * scale  # (N, D)
            logits = torch.baddbmm((q @ pos.T).unsqueeze(1), (q @ w_k).unsqueeze(1), f)  # (N, 1, HW)
            mixed = torch.bmm(f, torch.softmax(logits, dim=-1).mT).squeeze(-1)  # (N, C) = sum_j a_j f_j
            return F.linear(mixed, w_v, b_v)  # (N, D) = sum_j a_j v_j

        e = attend(self.elev_query, elev, self.elev_mean, self.elev_std, self.elev_kv, self.elev_pos)
        t = attend(self.sem_query, sem, self.sem_mean, self.sem_std, self.sem_kv, self.sem_pos)
        ht = torch.tanh(self.fuse(torch.cat([e, t], -1)))
        return torch.cat([hx, hu, ht], -1)

    def folded_weights(self) -> FoldedWeights:
        """Per-call constants that fold the ODE-state normalisation and output scaling into the weights.

        Returns w_s (K, 6, H) (zero rows for the translation, which must not enter), the trunk bias
        (K, 1, H), and the block-diagonal output layer w_out (K, H, 6), b_out (K, 1, 6) that keeps the
        motion head [dx, dy, dz, dyaw] on columns [:half] and the attitude head [roll, pitch] on [half:].
        """
        k, hid, half = self.n_basis, self.hidden, self._half
        w_ode = self.w_in_s / self.ode_std[:, None]  # (K, 3, H)
        b_trunk = self.b_in - ((self.ode_mean / self.ode_std) @ self.w_in_s).unsqueeze(1)
        w_s = torch.cat([w_ode.new_zeros(k, 3, hid), w_ode], 1)
        motion = [0, 1, 2, DYAW]
        attitude = [_ROLL, _PITCH]
        w_out = self.w_motion.new_zeros(k, hid, NEXT_STATE_DIM)
        w_out[:, :half, motion] = self.w_motion * self.rate_scale[motion]
        w_out[:, half:, attitude] = self.w_attitude * self.rate_scale[attitude]
        b_out = self.b_motion.new_zeros(k, 1, NEXT_STATE_DIM)
        b_out[..., motion] = self.b_motion * self.rate_scale[motion]
        b_out[..., attitude] = self.b_attitude * self.rate_scale[attitude]
        return w_s, b_trunk, w_out, b_out

    def increments(self, x: Tensor, h: Tensor, folded: FoldedWeights | None = None) -> Tensor:
        """Basis outputs G (N, 6, K_b) from x_in (N, 8 + 2H) and features h (N, 3 * feature_dim).

        ``folded``: :meth:`folded_weights` computed once beforehand, for callers that run a fixed model
        many times (MPPI); by default they are computed from the current parameters.
        """
        check_shape(h, (x.shape[0], 3 * self.feature_dim), "h")
        k = self.n_basis
        w_s, b_trunk, w_out, b_out = self.folded_weights() if folded is None else folded
        # The h-part of the trunk is constant over the step: computed once, not at every RK4 stage.
        h_in = torch.baddbmm(b_trunk, h.unsqueeze(0).expand(k, -1, -1), self.w_in_h)  # (K, N, H)

        def rates(s: Tensor) -> Tensor:  # (K, N, 6) -> ds/dt (K, N, 6), m/s and rad/s
            z = torch.tanh(torch.baddbmm(h_in, s, w_s))
            z = torch.tanh(torch.baddbmm(self.b_head, z, self.w_head))
            return torch.baddbmm(b_out, z, w_out)

        s0 = initial_state(x.to(h)).unsqueeze(0).expand(k, -1, -1)
        s1 = integrate(rates, s0, self.dt, self.integrator)
        return (s1 - s0).permute(1, 2, 0)

    def forward(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """x (N, 8 + 2H), u (N, 2), terrain feature maps (N, C, H, W) -> G (N, 6, K_b) (m, rad)."""
        return self.increments(x, self.features(x, u, elev, sem))


# --- Coefficients ---------------------------------------------------------------------------------


def ridge_coefficients(G: Tensor, y: Tensor, lam: float, centre: Tensor | None = None) -> Tensor:
    """Eqn. 2: alpha* = (G^T G + lam I)^{-1} G^T y, by a Cholesky solve in float64.

    G (..., R, K) stacks the basis outputs of R target rows (n transitions x 6 components), y (..., R)
    the true increments; leading dims are batched. Returns alpha* (..., K) in G's dtype, differentiable.
    With ``centre`` (K,), the ridge pulls alpha towards it instead of towards zero:
    alpha* = argmin |G alpha - y|^2 + lam |alpha - centre|^2 = (G^T G + lam I)^{-1} (G^T y + lam centre).
    """
    if G.ndim < 2:
        raise ValueError(f"G must be (..., R, K), got shape {tuple(G.shape)}")
    if y.shape != G.shape[:-1]:
        raise ValueError(
            f"y must have shape {tuple(G.shape[:-1])} to match G {tuple(G.shape)}, got {tuple(y.shape)}"
        )
    if not lam >= 0:
        raise ValueError(f"ridge lambda must be >= 0, got {lam}")
    if centre is not None and centre.shape != G.shape[-1:]:
        raise ValueError(
            f"centre must have shape ({G.shape[-1]},) to match G {tuple(G.shape)}, got {tuple(centre.shape)}"
        )
    Gd, yd = G.double(), y.double()
    A = Gd.mT @ Gd + lam * torch.eye(G.shape[-1], dtype=torch.float64, device=G.device)
    chol, info = torch.linalg.cholesky_ex(A)
    if bool((info != 0).any()):
        raise ValueError("G^T G + lam I is not positive definite: G is rank-deficient and lam too small")
    rhs = Gd.mT @ yd.unsqueeze(-1)
    if centre is not None:
        rhs = rhs + lam * centre.to(device=G.device, dtype=torch.float64).unsqueeze(-1)
    return torch.cholesky_solve(rhs, chol).squeeze(-1).to(G.dtype)


def alpha_prior(weights: Tensor | np.ndarray, alphas: Tensor | np.ndarray) -> Tensor:
    """alpha_prior = sum_k w_k alpha*_k over the retained descriptors (paper Sec. III-D).

    weights (k,) non-negative, alphas (k, K_b) -> (K_b,). The paper normalises w_k over all K
    descriptors and then keeps the top set with cumulative weight > 0.9; the retained weights are
    renormalised to sum to 1 here, since a shortfall would shrink every predicted increment.
    """
    a = torch.as_tensor(alphas)
    w = torch.as_tensor(weights, dtype=a.dtype if a.is_floating_point() else torch.float64)
    if a.ndim != 2 or w.shape != (a.shape[0],):
        raise ValueError(f"need weights (k,) and alphas (k, K_b); got {tuple(w.shape)} and {tuple(a.shape)}")
    if a.shape[0] == 0:
        raise ValueError("alpha_prior needs at least one descriptor")
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or not float(w.sum()) > 0:
        raise ValueError(
            f"descriptor weights must be finite, non-negative and not all zero, got {w.tolist()}"
        )
    return (w / w.sum()) @ a.to(w.dtype)


# --- Prediction -----------------------------------------------------------------------------------


def combine(G: Tensor, alpha: Tensor) -> Tensor:
    """sum_i alpha_i G_i: G (N, 6, K_b) with alpha (K_b,) shared or (N, K_b) per sample -> (N, 6)."""
    check_shape(G, (None, NEXT_STATE_DIM, None), "G")
    n, _, k = G.shape
    alpha = alpha.to(G)
    if alpha.shape == (k,):
        return G @ alpha
    if alpha.shape == (n, k):
        return torch.bmm(G, alpha.unsqueeze(-1)).squeeze(-1)
    raise ValueError(f"alpha must be ({k},) or ({n}, {k}), got {tuple(alpha.shape)}")


def predict(
    basis: TerrainConditionedBasis,
    alpha: Tensor,
    x: Tensor,
    u: Tensor,
    terrain: TerrainMaps,
    folded: FoldedWeights | None = None,
) -> Tensor:
    """One step: x_in (N, 8 + 2H), u_t (N, 2), terrain maps -> x_{t+1} (N, 6) = s0 + sum_i alpha_i G_i.

    ``folded``: the basis' :meth:`~TerrainConditionedBasis.folded_weights`, when the caller steps a model
    whose parameters do not change in between (a rollout)."""
    G = basis.increments(x, basis.features(x, u, *terrain), folded)
    return initial_state(x.to(G)) + combine(G, alpha)


class Rollout(NamedTuple):
    x_next: Tensor  # (N, T, 6) predicted x_{t+1} of every step, each in the body frame of its own step
    poses: Tensor  # (N, T + 1, 6) world poses, poses[:, 0] = pose0 (m, rad)


def rollout(
    basis: TerrainConditionedBasis,
    alpha: Tensor,
    x0: Tensor,
    pose0: Tensor,
    u_seq: Tensor,
    terrain_fn: TerrainFn,
    terrain0: TerrainMaps | None = None,
) -> Rollout:
    """Autoregressive T-step prediction with the terrain re-read at every predicted pose.

    x0 (N, 8 + 2H) (the basis' state input, :func:`with_history`) and pose0 (N, 6) at the start, u_seq
    (N, T, 2); ``terrain_fn(poses (N, 6))`` returns the feature maps of patches cropped at those poses
    (``terrain0`` may supply the first step's). Each step predicts x_{t+1}, composes the world pose with
    :func:`vertiakd.frames.compose`, and forms the next state input with :func:`advance`. Poses reach
    ``terrain_fn`` detached: the map lookup is an observation.
    """
    check_shape(x0, (None, basis.state_dim), "x0")
    n = x0.shape[0]
    check_shape(pose0, (n, 6), "pose0")
    check_shape(u_seq, (n, None, CONTROL_DIM), "u_seq")
    if u_seq.shape[1] < 1:
        raise ValueError("u_seq must hold at least one step")
    x, pose = x0, pose0
    preds, poses = [], [pose0]
    folded = basis.folded_weights()  # once per rollout: one autograd node instead of one per step
    for t in range(u_seq.shape[1]):
        terrain = terrain0 if t == 0 and terrain0 is not None else terrain_fn(pose.detach())
        x_next = predict(basis, alpha, x, u_seq[:, t], terrain, folded)
        pose = compose(pose, x_next)
        x = advance(x, x_next, basis.dt)
        preds.append(x_next)
        poses.append(pose)
    return Rollout(torch.stack(preds, 1), torch.stack(poses, 1))
