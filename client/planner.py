"""Planning off the control loop: MPPI on its own thread, each command taken from the newest plan.

A vehicle on Zenoh ticks on its own clock and brakes when no command came for ``WATCHDOG_S``
(sim/process.py). So the navigator hands each state to the :class:`Planner` whenever it is idle and
waits for the plan up to ``wait_s`` (the deadline): a plan on time is applied at once from its first
control, as a synchronous controller would. Past the deadline, and for every state while a plan is
under way, the navigator answers with the control that the newest plan holds for that state's time: a
plan that took three control periods is applied from its fourth control, the vehicle never waits long
for a command, and its watchdog trips only when the client or the link is gone. The next plan is
warm-started from the last one shifted by the periods between their states; when the last plan was
late it keeps as many of its first controls as that plan took periods, those the vehicle executes from
the last plan while the next is computed.

The time budget: on a real-time link a plan should take at most ``deadline_s`` (by default the control
period less a margin for the rest of the loop). :class:`SampleBudget` halves K after a plan over the
deadline and tries twice the K after a few plans on time; a try that comes late goes back down and
doubles the plans to wait before the next (up to ``MAX_WAIT``), so K probes upward ever more rarely
where it does not fit. It keeps a smoothed plan time per K: when halving K saved less than a fifth of
the time, the time is not in the samples (a fixed cost, another process holding the cores) and fewer
samples would only plan worse for no gain in latency, so it goes back up to the larger K. Only the
MPPI update counts against the deadline, not the terrain encoding of a new local map (once a metre or
so). The floor: K never drops below ``min_samples`` (fewer rollouts than that hardly search), and a plan
whose state is older than ``stale_s`` is not followed: the navigator brakes until a fresh one arrives
rather than drive blind.

On a lockstep link the vehicle waits for the client: each state is planned at once with the full K, so
every command comes from a plan of its own state and a run stays deterministic.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from client.costs import NavigationCost
from client.dynamics import FunctionEncoderDynamics
from client.mppi import MPPI
from vertiakd.config import DT
from vertiakd.wire import LocalMapMsg

PROBE_AFTER = 3  # consecutive plans on time before K doubles (one quick plan may be luck)
MAX_WAIT = 64  # plans on time to wait before trying a K that came late, at most (6.4 s at 10 Hz)
SAVING = 0.8  # halving K must bring the plan time below this fraction, or K goes back up
SMOOTHING = 0.7  # weight of the previous smoothed plan time of a K against the newest plan's


@dataclass(frozen=True)
class Plan:
    t: float  # vehicle time (s) of the state it was planned from
    controls: np.ndarray  # (T, m): controls[i] is for i control periods after t

    def at(self, t: float) -> np.ndarray | None:
        """The control for vehicle time ``t``; None past the plan's end."""
        i = max(0, round((t - self.t) / DT))
        return self.controls[i] if i < len(self.controls) else None


@dataclass(frozen=True)
class PlanRequest:
    state: Tensor  # (n,) packed state (client.dynamics), on the dynamics' device
    t: float  # its vehicle time (s)
    alpha: Tensor  # (K_b,) the coefficients to plan with, and their covariance (K_b, K_b)
    covariance: Tensor
    local_map: LocalMapMsg


class SampleBudget:
    """K for the next plan, from the measured time of the last ones (module docstring)."""

    def __init__(self, samples: int, min_samples: int, deadline_s: float):
        self.deadline_s = deadline_s
        self.levels = [samples]  # K, K/2, ... down to the floor
        while self.levels[-1] // 2 >= min_samples:
            self.levels.append(self.levels[-1] // 2)
        self._seconds: list[float | None] = [None] * len(self.levels)  # smoothed plan time per level
        self._level = 0
        self._on_time = 0  # consecutive plans on time at this level
        self._wait = PROBE_AFTER  # plans on time before trying twice the K
        self._trying = False  # K just doubled: the next plan tells whether it fits

    @property
    def samples(self) -> int:
        return self.levels[self._level]

    def record(self, seconds: float) -> None:
        """Take the time of a plan made with :attr:`samples`."""
        level, last = self._level, self._seconds[self._level]
        self._seconds[level] = seconds if last is None else SMOOTHING * last + (1 - SMOOTHING) * seconds
        trying, self._trying = self._trying, False
        if seconds > self.deadline_s:
            self._on_time = 0
            if trying:  # it does not fit: back down, and wait longer before the next try
                self._level, self._wait = level + 1, min(2 * self._wait, MAX_WAIT)
            elif level + 1 < len(self.levels) and not self._no_faster(level + 1):
                self._level = level + 1
            elif level > 0 and self._no_faster(level):
                self._level = level - 1
            return
        if trying:
            self._wait = PROBE_AFTER
        self._on_time += 1
        if level > 0 and self._on_time >= self._wait:
            self._level, self._on_time, self._trying = level - 1, 0, True

    def _no_faster(self, level: int) -> bool:
        """Whether plans at ``level`` measured no real saving over the level above (twice its K)."""
        below, above = self._seconds[level], self._seconds[level - 1]
        return below is not None and above is not None and below > SAVING * above


class Planner:
    """Plans on its own thread (``realtime``), or at once in :meth:`submit`; see the module docstring.

    Only the planner touches ``controller``, ``dynamics`` and ``cost`` once it started, so the caller
    passes alpha and the map with each request. A planning error is raised by the next :meth:`submit`.
    """

    def __init__(
        self,
        controller: MPPI,
        dynamics: FunctionEncoderDynamics,
        cost: NavigationCost,
        *,
        field_refresh_m: float,
        budget: SampleBudget | None,
        realtime: bool,
        wait_s: float | None = None,
    ):
        self.controller, self.dynamics, self.cost, self.budget = controller, dynamics, cost, budget
        self.field_refresh_m, self.wait_s = field_refresh_m, wait_s
        self.latest: Plan | None = None
        self.plan_s: list[float] = []  # wall time of every plan
        # (t, (T, 2) world x, y): each plan's MPPI-weighted mean rollout, what a drive log shows as planned
        self.rollouts: list[tuple[float, np.ndarray]] = []
        self.samples: list[int] = []  # and its K
        self._previous_t: float | None = None
        self._request: PlanRequest | None = None
        self._error: BaseException | None = None
        self._idle, self._wake = threading.Event(), threading.Event()
        self._idle.set()
        self._thread: threading.Thread | None = None
        if realtime:
            self._thread = threading.Thread(target=self._serve, name="mppi-planner", daemon=True)
            self._thread.start()

    @property
    def idle(self) -> bool:
        return self._idle.is_set()

    def submit(self, request: PlanRequest) -> None:
        """Plan from ``request`` (call only when :attr:`idle`); :attr:`latest` is the plan once done."""
        if self._error is not None:
            raise self._error
        if self._thread is None:
            self._plan(request)
            return
        self._idle.clear()
        self._request = request
        self._wake.set()

    def wait(self) -> bool:
        """Wait up to ``wait_s`` for the plan under way (forever without one); whether it is done."""
        return self._idle.wait(self.wait_s)

    def reset(self) -> None:
        """Forget the plans (a fresh start after a stream gap), once the one under way is done."""
        self._idle.wait()
        self.controller.reset()
        self.latest, self._previous_t = None, None

    def close(self) -> None:
        """Stop the thread once the plan under way is done."""
        if self._thread is not None:
            self._idle.wait()
            self._request = None
            self._wake.set()
            self._thread.join()
            self._thread = None

    def _serve(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            request = self._request
            if request is None:
                return
            try:
                self._plan(request)
            except BaseException as exc:  # raised on the caller's thread by the next submit
                self._error = exc
            finally:
                self._idle.set()

    def _plan(self, request: PlanRequest) -> None:
        started = time.perf_counter()
        if self._previous_t is not None:
            self.controller.shift(round((request.t - self._previous_t) / DT))
        self.dynamics.alpha, self.dynamics.covariance = request.alpha, request.covariance
        field = self.dynamics.field
        if field is None or float((request.state[:2] - field.centre).norm()) > self.field_refresh_m:
            self.dynamics.set_map(request.local_map.grid_map(), request.state[:6])
        self.cost.anchor(request.state)
        k = self.budget.samples if self.budget is not None else self.controller.config.samples
        committed = 0  # the plan's own first control is sent when it comes on time, as it did last
        if self._thread is not None and self.latest is not None and self.plan_s[-1] > (self.wait_s or 0.0):
            committed = math.ceil(self.plan_s[-1] / DT)
        planning = time.perf_counter()
        controls = self.controller.plan(request.state, k, committed).cpu().numpy()
        done = time.perf_counter()
        if self.budget is not None:
            self.budget.record(done - planning)  # K changes the MPPI update's time only
        seconds = done - started
        self.plan_s.append(seconds)
        self.samples.append(k)
        self._previous_t = request.t
        last = self.controller.last
        if last is not None:
            xy = torch.einsum("k,ktd->td", last.weights, last.states[:, :, :2])
            self.rollouts.append((request.t, xy.cpu().numpy()))
        self.latest = Plan(request.t, controls)
