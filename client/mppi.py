"""Model predictive path integral control (Williams et al., 2017), batched over samples.

The controller knows nothing of the vehicle model: the dynamics and the costs are plain callables on
batched tensors, in the spirit of ``pytorch_mppi``. With K samples, horizon T, state size n and control
size m (m = 2 for the vehicle, ``u = [steer, speed]`` normalised to [-1, 1]):

* ``dynamics(state (K, n), u (K, m), t) -> state (K, n)`` advances every sample by one control period,
* ``running_cost(state (K, n), u (K, m), t) -> (K,)`` scores the state reached by applying ``u`` at step t
  (with ``time_invariant_cost``, once per rollout on all K T steps: ``(K T, n), (K T, m), -1 -> (K T,)``),
* ``terminal_cost(state (K, n)) -> (K,)`` (optional) scores the state at the end of the horizon,
* ``control_cost(controls (K, T, m), previous (m,)) -> (K,)`` (optional) scores whole control sequences,
  ``previous`` being the control applied in the period before the plan's first (e.g.
  :class:`client.costs.ControlRateCost`, a penalty on the change of the controls).

The state is whatever the dynamics carries (the vehicle client packs ``[world pose (6), x_t (8)]``; a
model may append columns, e.g. a per-sample predictive variance that the cost turns into caution).
Callables must not modify their inputs in place: the initial state is shared across samples.

Each :meth:`MPPI.plan` samples K control sequences around the warm-started nominal plan (sample 0 is
the nominal itself), clamps them to the bounds, rolls all samples out together (one batched call per
step, no loop over samples), adds the optional control cost of information-theoretic MPPI
(``MPPIConfig.control_cost``), weights them by ``softmax(-(cost - min) / lambda)`` and replaces the nominal
by the weighted mean of the sampled sequences. :meth:`MPPI.command` plans, returns the plan's first
control and shifts the plan by one step; a caller whose plans take longer than a control period shifts
by the periods that passed instead (:meth:`MPPI.shift`), and may plan with fewer samples than K to meet
a deadline (``plan(state, samples=k)``).

With ``workers > 1`` the samples are split into that many contiguous chunks, each rolled out on its own
thread (torch releases the GIL inside its ops, and a traced model runs without it). The rollouts of a
model this size are bound by per-op work that one intra-op thread does best, so run with
``torch.set_num_threads(1)`` and one worker per core. The callables are then called concurrently on
their chunks (``(K_i, n)`` batches) and must be thread-safe; the result does not depend on ``workers``
(up to the floating-point rounding of a batch's size).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import Tensor

Dynamics = Callable[[Tensor, Tensor, int], Tensor]  # (state (K, n), u (K, m), t) -> next state (K, n)
RunningCost = Callable[[Tensor, Tensor, int], Tensor]  # (state (K, n) after step t, u (K, m), t) -> (K,)
TerminalCost = Callable[[Tensor], Tensor]  # state at the horizon end (K, n) -> (K,)
ControlCost = Callable[[Tensor, Tensor], Tensor]  # (controls (K, T, m), previous control (m,)) -> (K,)


class MPPIConfig(BaseModel):
    """All MPPI parameters in one place; the defaults are the vehicle client's (u = [steer, speed])."""

    model_config = ConfigDict(frozen=True)

    samples: int = Field(default=256, ge=2, description="K, sampled control sequences per command")
    horizon: int = Field(default=20, ge=1, description="T, control periods per rollout (2 s at dt = 0.1 s)")
    temperature: float = Field(default=1.0, gt=0, description="lambda, in cost units; smaller is greedier")
    noise_sigma: tuple[float, ...] = Field(
        default=(0.4, 0.3),
        description="standard deviation of the sampling noise per control (normalised units)",
    )
    u_min: tuple[float, ...] = Field(
        default=(-1.0, -1.0), description="lower control bounds (normalised units)"
    )
    u_max: tuple[float, ...] = Field(
        default=(1.0, 1.0), description="upper control bounds (normalised units)"
    )
    noise_smoothing: float = Field(
        default=0.5,
        ge=0,
        lt=1,
        description="beta of AR(1) sampling noise along the horizon, 0 for white noise; the per-step "
        "standard deviation stays noise_sigma while consecutive controls of a sample correlate by beta",
    )
    control_cost: float = Field(
        default=0.0,
        ge=0,
        description="gamma of information-theoretic MPPI's control cost (Williams et al., 2017): each "
        "sample pays gamma * lambda * sum_t u_t^T Sigma^-1 eps_t for its perturbation eps_t (after "
        "clamping) of the nominal u_t, Sigma = diag(noise_sigma^2); 0 leaves the term out (the default, "
        "from Table III: reports/README.md)",
    )
    seed: int = Field(default=0, description="seed of the controller's own random generator")
    time_invariant_cost: bool = Field(
        default=False,
        description="the running cost does not depend on t: it is then called once per rollout on every "
        "step's states and controls, (K T, n) and (K T, m), with t = -1, instead of T times, which leaves "
        "the rollout loop to the dynamics alone (no Python between steps to contend for the GIL)",
    )
    workers: int = Field(
        default=1,
        ge=1,
        description="threads that roll out disjoint chunks of the samples concurrently (see the module "
        "docstring); 1 rolls out every sample in the calling thread",
    )

    @model_validator(mode="after")
    def _consistent(self) -> MPPIConfig:
        m = len(self.noise_sigma)
        if m == 0 or len(self.u_min) != m or len(self.u_max) != m:
            raise ValueError(
                "noise_sigma, u_min and u_max need one entry per control, got lengths "
                f"{len(self.noise_sigma)}, {len(self.u_min)}, {len(self.u_max)}"
            )
        if not all(s > 0 for s in self.noise_sigma):
            raise ValueError(f"noise_sigma must be positive, got {self.noise_sigma}")
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ValueError(f"need u_min < u_max for every control, got {self.u_min} and {self.u_max}")
        if self.workers > self.samples:
            raise ValueError(f"workers ({self.workers}) cannot exceed samples ({self.samples})")
        return self

    @property
    def control_dim(self) -> int:
        """m, the number of controls."""
        return len(self.noise_sigma)


class MPPIStep(NamedTuple):
    """What one :meth:`MPPI.command` sampled and decided, for plotting and diagnostics."""

    states: Tensor  # (K, T, n) state after each step of every sample
    controls: Tensor  # (K, T, m) sampled control sequences, clamped to the bounds
    costs: Tensor  # (K,) total cost of every sample (+inf where it was not finite)
    weights: Tensor  # (K,) softmax weights, summing to 1
    nominal: Tensor  # (T, m) the updated plan (before command's shift; nominal[0] is its control)


class MPPI:
    """Sampling-based model predictive control around a warm-started nominal control sequence.

    ``command(state (n,)) -> u (m,)``. Deterministic for ``config.seed``: the controller owns its
    random generator, and :meth:`reset` restores the state right after construction. It computes on the
    state's device and dtype (the plan and :attr:`last` live there), so a state on a GPU plans on it;
    the callables must accept tensors there.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        running_cost: RunningCost,
        terminal_cost: TerminalCost | None = None,
        config: MPPIConfig | None = None,
        control_cost: ControlCost | None = None,
    ) -> None:
        self.config = config or MPPIConfig()
        self.dynamics = dynamics
        self.running_cost = running_cost
        self.terminal_cost = terminal_cost
        self.control_cost = control_cost
        self._sigma = torch.tensor(self.config.noise_sigma)
        self._u_min = torch.tensor(self.config.u_min)
        self._u_max = torch.tensor(self.config.u_max)
        self._filter = _ar1_filter(self.config.horizon, self.config.noise_smoothing)
        self._generator = torch.Generator()
        self._pool: ThreadPoolExecutor | None = None
        if self.config.workers > 1:
            self._pool = ThreadPoolExecutor(self.config.workers, thread_name_prefix="mppi-rollout")
            weakref.finalize(self, self._pool.shutdown, wait=False)
        self.last: MPPIStep | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the plan (start from zero controls, clamped to the bounds) and reseed the generator."""
        self._generator.manual_seed(self.config.seed)
        rest = torch.zeros(self.config.control_dim).clamp(self._u_min, self._u_max)
        self._nominal = rest.expand(self.config.horizon, -1).clone()
        self._previous = rest  # the control applied before the nominal's first
        self.last = None

    @property
    def nominal(self) -> Tensor:
        """The warm start of the next command (T, m): the last plan shifted by one step."""
        return self._nominal.clone()

    def shift(self, steps: int) -> None:
        """Advance the nominal by ``steps`` control periods; the last control repeats rather than zero,
        which would plan a stop."""
        steps = min(steps, self.config.horizon - 1)
        if steps > 0:
            self._previous = self._nominal[steps - 1]
            self._nominal = torch.cat([self._nominal[steps:], self._nominal[-1:].expand(steps, -1)])

    def command(self, state: Tensor) -> Tensor:
        """One control step from the current state (n,) -> the control to apply now (m,), within bounds."""
        u = self.plan(state)[0].clone()
        self.shift(1)
        return u

    @torch.inference_mode()
    def plan(self, state: Tensor, samples: int | None = None, committed: int = 0) -> Tensor:
        """Update the plan from the state (n,) with ``samples`` (default K, at least 2) rollouts; returns it
        (T, m), ``plan[i]`` for i control periods after the state, and keeps it as the nominal.

        The first ``committed`` controls stay the nominal's: those the vehicle executes anyway while a
        plan slower than the control period is computed."""
        k = self.config.samples if samples is None else samples
        if not 2 <= k <= self.config.samples:
            raise ValueError(f"samples must be in [2, {self.config.samples}], got {k}")
        state = torch.as_tensor(state)
        if state.ndim != 1 or state.shape[0] == 0:
            raise ValueError(f"state must have shape (n,), got {tuple(state.shape)}")
        if not state.is_floating_point():
            state = state.float()
        if not bool(torch.isfinite(state).all()):
            raise ValueError(f"state must be finite, got {state.tolist()}")
        horizon, m = self.config.horizon, self.config.control_dim
        nominal = self._nominal.to(state)
        u_min, u_max = self._u_min.to(state), self._u_max.to(state)

        # Drawn on the CPU from the controller's own generator, then moved: the same seed gives the same
        # samples on every device the state may live on.
        noise = torch.randn(k, horizon, m, generator=self._generator, dtype=state.dtype).to(state.device)
        if self.config.noise_smoothing > 0:
            noise = torch.einsum("ts,ksm->ktm", self._filter.to(state), noise)
        noise = noise * self._sigma.to(state)
        noise[0] = 0.0  # the current plan always competes, so an update never discards it for worse
        noise[:, :committed] = 0.0
        controls = (nominal + noise).clamp(u_min, u_max)

        states = state.new_empty(k, horizon, state.shape[0])
        costs = state.new_zeros(k)
        if self._pool is None:
            self._rollout(state, controls, states, costs)
        else:
            # Contiguous chunks, one per worker, write disjoint rows of states and costs; result()
            # re-raises a chunk's error here.
            chunks = [
                slice(int(b[0]), int(b[-1]) + 1)
                for b in torch.arange(k).tensor_split(min(self.config.workers, k))
            ]
            futures = [
                self._pool.submit(self._rollout, state, controls[c], states[c], costs[c]) for c in chunks
            ]
            for f in futures:
                f.result()

        if self.config.control_cost > 0:
            # eps after clamping: the perturbation the sample really applied; sample 0 pays nothing.
            precision = self._sigma.to(state) ** -2
            eps = controls - nominal
            costs += (
                self.config.control_cost * self.config.temperature * (nominal * precision * eps).sum((1, 2))
            )
        if self.control_cost is not None:
            c = self.control_cost(controls, self._previous.to(state))
            if c.shape != (k,):
                raise ValueError(f"control_cost must return ({k},), got {tuple(c.shape)}")
            costs += c
        costs = torch.nan_to_num(costs, nan=torch.inf, posinf=torch.inf)
        if not bool(torch.isfinite(costs).any()):
            raise ValueError("every sampled rollout has a non-finite cost: check the dynamics and costs")
        weights = torch.softmax(-(costs - costs.min()) / self.config.temperature, 0)
        # The weighted mean of clamped sequences is a convex combination, hence within bounds; the
        # clamp only removes rounding.
        plan = torch.einsum("k,ktm->tm", weights, controls).clamp(u_min, u_max)

        self.last = MPPIStep(states, controls, costs, weights, plan)
        self._nominal = plan
        return plan.clone()

    @torch.inference_mode()
    def _rollout(self, state: Tensor, controls: Tensor, states: Tensor, costs: Tensor) -> None:
        """Roll ``state`` (n,) out under ``controls`` (k, T, m), filling ``states`` (k, T, n) and adding each
        sample's total cost to ``costs`` (k,) in place."""
        (k, horizon, m), n = controls.shape, state.shape[0]
        per_step = not self.config.time_invariant_cost
        x = state.expand(k, -1)
        for t in range(horizon):
            x = self.dynamics(x, controls[:, t], t)
            if x.shape != (k, n):
                raise ValueError(f"dynamics must return ({k}, {n}) at step {t}, got {tuple(x.shape)}")
            states[:, t] = x
            if per_step:
                c = self.running_cost(x, controls[:, t], t)
                if c.shape != (k,):
                    raise ValueError(f"running_cost must return ({k},) at step {t}, got {tuple(c.shape)}")
                costs += c
        if not per_step:
            c = self.running_cost(states.reshape(k * horizon, n), controls.reshape(k * horizon, m), -1)
            if c.shape != (k * horizon,):
                raise ValueError(
                    f"running_cost must return ({k * horizon},) over the whole horizon, got {tuple(c.shape)}"
                )
            costs += c.reshape(k, horizon).sum(1)
        if self.terminal_cost is not None:
            c = self.terminal_cost(x)
            if c.shape != (k,):
                raise ValueError(f"terminal_cost must return ({k},), got {tuple(c.shape)}")
            costs += c


def _ar1_filter(horizon: int, beta: float) -> Tensor:
    """Lower-triangular L (T, T) such that L @ z, z white with unit variance, is AR(1) noise with
    coefficient beta and unit variance at every step: e_0 = z_0, e_t = beta e_(t-1) + sqrt(1 - beta^2) z_t.
    """
    t = torch.arange(horizon)
    lag = (t[:, None] - t[None, :]).clamp(min=0)
    gain = torch.full((horizon,), (1.0 - beta**2) ** 0.5)
    gain[0] = 1.0
    return (beta**lag).tril() * gain
