"""From the vehicle's state stream to transitions, logs and online coefficient updates.

:class:`TransitionRecorder` turns consecutive :class:`~vertiakd.wire.StateMsg` (seq ``n`` and ``n + 1`` of
one episode) into transitions of the state contract, ``x_{t+1} = relative_motion(pose_t, pose_{t+1})``
with ``u_t`` the control the vehicle applied during the step (``StateMsg.u`` of state ``n + 1``), and the
terrain patches cropped at ``pose_t`` from the newest local map, so that a run is recorded in the log
format the server and the trainer read. A missing state (a stopped stream) starts a new log episode.

:func:`state_input` is the basis' state input of the newest state received, with the change of its
rates over the states before it (:func:`vertiakd.function_encoder.with_history`), what MPPI starts
its rollouts from.

:class:`OnlineAdaptation` is Algorithm 1 on the vehicle: every transition's basis outputs G (6, K_b) on
its own recorded patch (the exact terrain of training) and targets y go to :class:`vertiakd.rls.RLS`,
which updates alpha every B accepted transitions. With ``enabled=False`` the prior stays fixed and
only the one-step prediction error is tracked, so the two can be compared on the same stream.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from vertiakd.autoencoder import TerrainEncoder
from vertiakd.config import DT, PatchConfig
from vertiakd.frames import relative_motion
from vertiakd.function_encoder import TerrainConditionedBasis, combine, increment_targets, with_history
from vertiakd.library import TrainedModels
from vertiakd.logs import Log, LogMeta
from vertiakd.patches import GridMap, crop_patches
from vertiakd.recording import Transition, transitions_log
from vertiakd.rls import RLS
from vertiakd.wire import LocalMapMsg, StateMsg


def state_input(states: Sequence[StateMsg], history: int) -> np.ndarray:
    """The basis' state input (8 + 2H,) float32 of ``states[-1]``, its history from the states received
    before it; a gap in seq or a new episode ends the history (as a new log episode does)."""
    if not states:
        raise ValueError("state_input needs at least one state")
    tail = [states[-1]]
    for state in reversed(states[:-1]):
        if len(tail) > history or state.seq != tail[-1].seq - 1 or state.episode != tail[-1].episode:
            break
        tail.append(state)
    return _newest_input([s.x for s in reversed(tail)], history).numpy()


def _newest_input(xs: Sequence[np.ndarray], history: int) -> torch.Tensor:
    """The state input (8 + 2H,) float32 of the last of consecutive states x (8,) of one episode."""
    x = torch.from_numpy(np.stack(xs).astype(np.float32))
    return with_history(x, torch.zeros(len(xs), dtype=torch.long), history)[-1]


class TransitionRecorder:
    """Consecutive states -> transitions (kept for :meth:`log`); see the module docstring."""

    def __init__(self, patch: PatchConfig):
        self.patch = patch
        self.transitions: list[Transition] = []
        self._previous: tuple[StateMsg, np.ndarray, np.ndarray] | None = None  # state, its patches
        self._episode = -1
        self._last_seq: int | None = None  # seq of the state that ended the last transition
        self._map_seq: int | None = None
        self._grid: GridMap | None = None

    def push(self, state: StateMsg, local_map: LocalMapMsg | None) -> Transition | None:
        """Take the next state received; returns the transition it ends, if its predecessor was the
        previous state pushed (None for the first state, after a gap, a reset or a rollover)."""
        previous = self._previous
        self._previous = None
        if local_map is not None and not state.rolled_over:
            if self._grid is None or local_map.seq != self._map_seq:
                self._map_seq, self._grid = local_map.seq, local_map.grid_map()
            e, c = crop_patches(
                self._grid, torch.tensor(state.pose[None]), self.patch.size, self.patch.resolution
            )
            rgb_u8 = np.clip(np.rint(c[0].numpy()), 0, 255).astype(np.uint8)
            self._previous = (state, e[0].numpy(), rgb_u8)
        if previous is None:
            return None
        before, elev, rgb = previous
        if state.seq != before.seq + 1 or state.episode != before.episode or state.rolled_over:
            return None
        if before.seq != self._last_seq:  # not continuing the last transition: a new log episode
            self._episode += 1
        self._last_seq = state.seq
        transition = Transition(
            x=before.x.astype(np.float32),
            u=state.u.astype(np.float32),
            x_next=relative_motion(before.pose, state.pose).astype(np.float32),
            pose=before.pose.copy(),
            elev_patch=elev,
            rgb_patch=rgb,
            episode=self._episode,
            t=before.t,
        )
        self.transitions.append(transition)
        return transition

    def __len__(self) -> int:
        return len(self.transitions)

    @property
    def episodes(self) -> int:
        """Log episodes so far."""
        return self._episode + 1

    def log(self, meta: LogMeta) -> Log:
        """Every transition so far as a log (``meta`` gives the world, vehicle and source)."""
        if not self.transitions:
            raise ValueError("no transitions recorded: the vehicle streamed no consecutive states")
        return transitions_log(
            meta.model_copy(
                update={"patch_size": self.patch.size, "patch_resolution": self.patch.resolution}
            ),
            self.transitions,
        )


class OnlineAdaptation:
    """RLS on the function-encoder coefficients from streamed transitions (Algorithm 1).

    Args:
        basis, terrain: the library's function encoder and terrain encoders.
        rls: the estimator, holding alpha (from the prior) and its covariance.
        enabled: False keeps alpha at the prior (only the prediction error is tracked).
    """

    def __init__(
        self, basis: TerrainConditionedBasis, terrain: TerrainEncoder, rls: RLS, enabled: bool = True
    ):
        self.basis, self.terrain, self.rls, self.enabled = basis, terrain, rls, enabled
        self.errors: list[float] = []  # m, one-step position error of each transition before it is used
        # x_t of the latest transitions of the current log episode, whose rates are the next one's history
        self._recent: deque[Transition] = deque(maxlen=basis.history + 1)

    @classmethod
    def from_models(cls, models: TrainedModels, alpha_prior: Any, enabled: bool = True) -> OnlineAdaptation:
        """With the preset's ``rls`` settings (P_0 = I / ``rls.prior_lambda``)."""
        cfg = models.preset
        rls = RLS.from_config(alpha_prior, cfg.rls)
        return cls(models.basis, models.terrain, rls, enabled)

    @property
    def alpha(self) -> np.ndarray:
        """Current coefficients (K_b,) float64."""
        return self.rls.alpha

    @property
    def covariance(self) -> np.ndarray:
        """Current covariance of alpha (K_b, K_b) float64."""
        return self.rls.covariance

    @torch.no_grad()
    def observe(self, transition: Transition) -> bool:
        """Score and (when enabled) learn from one transition; True when alpha changed."""
        feats = self.terrain.embed_raw(transition.elev_patch[None], transition.rgb_patch[None])
        if self._recent and self._recent[-1].episode != transition.episode:
            self._recent.clear()
        self._recent.append(transition)
        x = _newest_input([r.x for r in self._recent], self.basis.history)[None]
        G = self.basis(x, torch.from_numpy(transition.u)[None], feats.elev, feats.sem)  # (1, 6, K_b)
        y = increment_targets(x.to(G), torch.from_numpy(transition.x_next)[None].to(G))
        residual = combine(G, torch.from_numpy(self.rls.alpha)) - y
        self.errors.append(float(residual[0, :3].norm()))
        return self.enabled and self.rls.observe(G[0].numpy(), y[0].numpy())

    def summary(self) -> dict[str, Any]:
        """RLS counters and the one-step position error (m) over the first and last 10 s of the stream."""
        window = round(10 / DT)
        errors = np.asarray(self.errors)

        def mean(a: np.ndarray) -> float | None:
            return round(float(a.mean()), 4) if a.size else None

        return {
            "enabled": self.enabled,
            **self.rls.stats(),
            "one_step_error_m": {"first_10s": mean(errors[:window]), "last_10s": mean(errors[-window:])},
            "alpha": [round(float(a), 6) for a in self.rls.alpha],
        }
