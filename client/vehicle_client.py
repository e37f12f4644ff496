"""The vehicle client: adaptation drive, prior from the fleet server, then MPPI with RLS along a path.

:func:`drive` is what ``vertiakd drive`` runs, in four steps that are also usable on their own:

1. :func:`client.explore.explore`: about one minute of the paper's sinusoidal exploration, answering
   every state of the vehicle with the exploration command and recording the transitions as a log.
2. :func:`client.prior.acquire_prior`: POST that log to the fleet server for ``alpha_prior``
   (registering the vehicle if the server does not know it) and download the library bundle (cached by
   version). The answer is kept in a :class:`~client.prior.PriorCache`; when the server cannot be
   reached (or fails, 5xx) the client uses the cached prior of the vehicle for that library, or else
   the bundle's fleet mean, and says which.
3. :class:`Navigator`: MPPI (:mod:`client.mppi`) over the function encoder (:mod:`client.dynamics`) and
   the navigation cost (:mod:`client.costs`), one command per state received, taken from the newest
   plan while the next is planned (:mod:`client.planner`, within a time budget), RLS refining alpha
   from the streamed transitions (:mod:`client.adapt`). When the stream stops it stops commanding (the
   vehicle's watchdog brakes), and resumes with a fresh plan when the stream returns.
4. The run is recorded as a log of the usual format and summarised as JSON.

Everything but planning runs on the caller's thread, over a :class:`~client.link.Link`:
:class:`~client.link.VehicleLink` queues what Zenoh delivers, :class:`sim.inprocess.InProcessLink` steps
a simulated vehicle in lockstep.
Times in results are the vehicle's (``StateMsg.t``), so they do not depend on the simulator's rate.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from rich.console import Console

from client.adapt import OnlineAdaptation, TransitionRecorder, state_input
from client.costs import ControlRateCost, NavigationCost, NavigationCostConfig, ReferencePath
from client.dynamics import FunctionEncoderDynamics, planar_variance
from client.explore import EXPLORE_S, explore
from client.link import BRAKE, WAIT_S, Link, VehicleLink
from client.mppi import MPPI, MPPIConfig
from client.planner import Planner, PlanRequest, SampleBudget
from client.prior import PriorCache, PriorChoice, acquire_prior
from vertiakd.bundle import Bundle
from vertiakd.config import DT, MAX_SPEED_MPS, StuckRule, VehicleConfig, preset
from vertiakd.exploration import SinusoidalExploration
from vertiakd.foxglove import PLAN_FILE, DrivePlan
from vertiakd.frames import wrap_angle
from vertiakd.library import TrainedModels
from vertiakd.logs import Log, LogMeta, read_log, write_log
from vertiakd.wire import DEFAULT_ENDPOINT, StateMsg


class NavigationConfig(BaseModel):
    """What the navigator does and when a run ends; times are vehicle seconds."""

    model_config = ConfigDict(frozen=True)

    mppi: MPPIConfig = MPPIConfig()
    cost: NavigationCostConfig = NavigationCostConfig()
    yaw_bins: int = Field(default=4, ge=1, description="orientations of the terrain field (client.dynamics)")
    field_refresh_m: float = Field(
        default=1.0,
        ge=0,
        description="m the vehicle moves before the local map is encoded again around it (the field "
        "covers the whole 12.8 m map; encoding it costs about 15 ms on one core)",
    )
    cautious: bool = Field(
        default=False,
        description="carry the predictive variance diag(G P G^T) and add the cost's uncertainty term on "
        "the planar part (client.dynamics.planar_variance)",
    )
    time_limit_s: float = Field(default=60.0, gt=0, description="s from the start to reach the goal")
    goal_tolerance_m: float = Field(default=1.0, gt=0, description="m from the goal that counts as there")
    stuck: StuckRule = Field(default_factory=StuckRule, description="when the run ends stuck")
    pivots: bool = Field(
        default=False,
        description="the vehicle turns on the spot (skid steering): its rotation counts as progress to the "
        "stuck rule, as it does when its data is collected",
    )
    lost_after_s: float = Field(default=30.0, gt=0, description="wall s without a state before giving up")
    plan_deadline_s: float | None = Field(
        default=DT - 0.02,
        gt=0,
        description="s a plan may take on a real-time link: K adapts to it (client.planner); None plans "
        "with mppi.samples always, as on a lockstep link",
    )
    min_samples: int = Field(default=16, ge=2, description="the floor of K under the deadline")
    plan_stale_s: float = Field(
        default=1.0,
        gt=0,
        description="s of vehicle time after its state that a plan is followed; past it the client brakes "
        "until a fresh plan arrives",
    )


def stuck(
    rule: StuckRule,
    history: deque[tuple[float, float, float, float, float]],
    t: float,
    pose: np.ndarray,
    *,
    pivots: bool = False,
) -> bool:
    """Whether the vehicle at time ``t`` (s) and ``pose`` (6,) is stuck by ``rule`` over the control steps
    ``history`` ((t s, x m, y m, yaw rad, commanded speed m/s) each, oldest first; the steps older than
    the rule's window are dropped from it). ``pivots``: the summed |yaw change| counts as progress."""
    while len(history) > 1 and history[1][0] <= t - rule.window_s:
        history.popleft()
    if not history or t - history[0][0] < rule.window_s:
        return False
    moved = math.hypot(pose[0] - history[0][1], pose[1] - history[0][2])
    turned = 0.0
    if pivots:
        yaws = np.array([h[3] for h in history] + [float(pose[5])])
        turned = float(np.abs(wrap_angle(np.diff(yaws))).sum())
    return rule.is_stuck(moved, sum(h[4] for h in history) / len(history), turned)


@dataclass(frozen=True)
class NavigationResult:
    success: bool
    end: str  # goal, time_limit, rollover, stuck, vehicle_lost, vehicle_reset
    summary: dict[str, Any]  # JSON-able (see Navigator.run)
    log: Log | None  # the run's transitions (None when none were recorded)
    poses: np.ndarray  # (N, 6) world pose of every state received, in order
    plan: DrivePlan | None = None  # the reference path and MPPI's plans (None when nothing was planned)


def path_start(path: ReferencePath) -> tuple[float, float, float]:
    """(x m, y m, yaw rad) of the path's first waypoint, heading along its first segment."""
    a, b = path.waypoints[0], path.waypoints[1]
    return float(a[0]), float(a[1]), math.atan2(float(b[1] - a[1]), float(b[0] - a[0]))


def hausdorff(points: np.ndarray, path: ReferencePath, spacing: float = 0.05) -> float:
    """Hausdorff distance (m) between planar points (N, 2) and the path (resampled every ``spacing`` m)."""
    ref = path.resample(spacing).waypoints.double()
    d = torch.cdist(torch.from_numpy(points).double(), ref)
    return float(max(d.min(1).values.max(), d.min(0).values.max()))


class Navigator:
    """MPPI with the function encoder along a path, RLS adapting alpha from the stream (module docstring).

    Args:
        link: an open link to the vehicle (Zenoh or in-process).
        models: the library.
        alpha_prior: (K_b,) starting coefficients.
        adapt: False keeps alpha at the prior (``--no-adapt``).
        device: where MPPI's rollouts and costs compute (``drive --device``); RLS stays on the CPU.

    RLS goes on from run to run of one navigator; a new one starts again from ``alpha_prior``. On a
    machine whose cores the vehicle shares, run with ``torch.set_num_threads(1)``: with every core
    busy, two intra-op threads make these small tensor ops many times slower.
    """

    def __init__(
        self,
        link: Link,
        models: TrainedModels,
        alpha_prior: Any,
        *,
        adapt: bool = True,
        config: NavigationConfig | None = None,
        console: Console | None = None,
        device: torch.device | str = "cpu",
    ):
        self.link, self.models, self.config = link, models, config or NavigationConfig()
        self.device = torch.device(device)
        self.console = console or Console(stderr=True)
        self.adaptation = OnlineAdaptation.from_models(models, alpha_prior, enabled=adapt)
        self.dynamics = FunctionEncoderDynamics(
            models.basis,
            models.terrain,
            models.preset.patch,
            torch.from_numpy(self.adaptation.alpha),
            variance=self.config.cautious,
            yaw_bins=self.config.yaw_bins,
            device=self.device,
        )
        # P_0 of Algorithm 1 from the first step: a cautious plan before RLS's first update weighs the
        # prior's uncertainty, not none at all. Later plans get RLS's alpha and covariance with their
        # PlanRequest.
        self.dynamics.covariance = torch.from_numpy(self.adaptation.covariance)
        self.steps = 0  # control steps of the current run, readable from another thread

    def run(
        self,
        path: ReferencePath,
        *,
        reset: bool = True,
        start: tuple[float, float, float] | None = None,
        world_id: str = "unknown",
    ) -> NavigationResult:
        """Drive ``path`` until the goal or another end of the run; when ``reset``, from ``start``
        (x m, y m, yaw rad; default :func:`path_start`), else from wherever the vehicle is."""
        cfg, link = self.config, self.link
        uncertainty = planar_variance if cfg.cautious else None
        cost = NavigationCost(path, cfg.cost, uncertainty=uncertainty, device=self.device)
        progress = NavigationCost(path, cfg.cost)  # the loop's own, for the end of the run
        # The navigation cost is the same at every step of the horizon: one call scores a whole rollout.
        mppi = cfg.mppi.model_copy(update={"time_invariant_cost": True})
        rate = ControlRateCost(cfg.cost.rate_weight) if any(cfg.cost.rate_weight) else None
        controller = MPPI(self.dynamics, cost.running, cost.terminal, mppi, rate)
        budget = None
        if link.realtime and cfg.plan_deadline_s is not None:
            budget = SampleBudget(mppi.samples, cfg.min_samples, cfg.plan_deadline_s)
        recorder = TransitionRecorder(self.models.preset.patch)
        self._warm_up(controller, budget.levels if budget is not None else [mppi.samples])
        episode = None
        if reset:
            reply = link.reset(start or path_start(path))
            if not reply.ok:
                raise RuntimeError(f"the vehicle refused to reset to the run's start: {reply.reason}")
            episode = reply.episode
        first = self._first_state(episode)
        recorder.push(first, link.local_map)
        received = [first]
        commands: list[np.ndarray] = []
        braked = 0  # commands that braked for want of a fresh plan
        gaps: list[float] = []
        history: deque[tuple[float, float, float, float, float]] = deque()  # (t, x, y, yaw, commanded m/s)
        lost_since: float | None = None
        end = ""
        self.steps = 0
        self.console.print(f"navigating {path.length:.1f} m (adapt={self.adaptation.enabled})")
        planner = Planner(
            controller,
            self.dynamics,
            cost,
            field_refresh_m=cfg.field_refresh_m,
            budget=budget,
            realtime=link.realtime,
            wait_s=budget.deadline_s if budget is not None else None,
        )
        try:
            while not end:
                states = link.states(timeout=link.stale_s)
                if not states:
                    if lost_since is None:
                        lost_since = time.monotonic() - link.stream_age
                        self.console.print("[yellow]vehicle stream stopped: holding commands[/yellow]")
                    if time.monotonic() - lost_since > cfg.lost_after_s:
                        end = "vehicle_lost"
                    continue
                if lost_since is not None:
                    gaps.append(time.monotonic() - lost_since)
                    self.console.print(
                        f"vehicle stream back after {gaps[-1]:.1f} s: resuming with a fresh plan"
                    )
                    planner.reset()
                    lost_since = None
                for state in states:
                    if state.episode != first.episode:
                        end = "vehicle_reset"
                        break
                    received.append(state)
                    transition = recorder.push(state, link.local_map)
                    if transition is not None:
                        self.adaptation.observe(transition)
                newest = received[-1]
                x_in = state_input(received, self.models.basis.history)
                packed = self.dynamics.pack(torch.tensor(newest.pose), torch.from_numpy(x_in))
                progress.anchor(packed.cpu())
                end = end or self._end(newest, first, progress, history)
                local_map = link.local_map
                if end or local_map is None:
                    continue
                if planner.idle:
                    alpha, covariance = self.adaptation.alpha.copy(), self.adaptation.covariance.copy()
                    planner.submit(
                        PlanRequest(
                            packed, newest.t, torch.from_numpy(alpha), torch.from_numpy(covariance), local_map
                        )
                    )
                    planner.wait()
                plan = planner.latest
                u = plan.at(newest.t) if plan is not None and newest.t - plan.t <= cfg.plan_stale_s else None
                if u is None:
                    u, braked = BRAKE, braked + 1
                link.command(u, newest.seq)
                commands.append(u)
                x, y, yaw = (float(newest.pose[i]) for i in (0, 1, 5))
                history.append((newest.t, x, y, yaw, float(u[1]) * MAX_SPEED_MPS))
                self.steps += 1
        finally:
            planner.close()
        link.command(BRAKE, None)
        poses = np.stack([s.pose for s in received])
        summary = self._summary(end, path, received, gaps)
        summary["control"] |= self._control(planner, commands, braked, budget)
        meta = LogMeta(
            world_id=world_id,
            patch_size=self.models.preset.patch.size,
            patch_resolution=self.models.preset.patch.resolution,
            vehicle_id=link.vehicle_id,
            source="client-navigation",
            episode_end={str(e): "stream_gap" for e in range(recorder.episodes - 1)}
            | {str(recorder.episodes - 1): end},
            extra={
                "path_length_m": path.length,
                "adapt": self.adaptation.enabled,
                "uncertainty_weight": cfg.cost.uncertainty_weight if cfg.cautious else None,
            },
        )
        log = recorder.log(meta) if len(recorder) else None
        drive_plan = None
        if planner.rollouts:
            drive_plan = DrivePlan(
                path.waypoints.cpu().numpy().astype(np.float64),
                np.array([t for t, _ in planner.rollouts], dtype=np.float64),
                np.stack([xy for _, xy in planner.rollouts]).astype(np.float32),
            )
        return NavigationResult(end == "goal", end, summary, log, poses, drive_plan)

    def _warm_up(self, controller: MPPI, samples: list[int]) -> None:
        """One plan on the current state with each K of ``samples``, not sent, so that no real one is the
        one that traces the dynamics for its batch size (seconds on a busy CPU)."""
        state, local_map = self._first_state(None), self.link.local_map
        if local_map is None:
            return
        x_in = state_input([state], self.models.basis.history)
        packed = self.dynamics.pack(torch.tensor(state.pose), torch.from_numpy(x_in))
        self.dynamics.set_map(local_map.grid_map(), packed[:6])
        for k in samples:
            controller.plan(packed, k)
        controller.reset()

    def _first_state(self, episode: int | None) -> StateMsg:
        """The first state (of ``episode``, when given) after the queue is cleared."""
        deadline = time.monotonic() + WAIT_S
        self.link.states(timeout=0)
        while time.monotonic() < deadline:
            for state in self.link.states(timeout=self.link.stale_s):
                if episode is None or state.episode == episode:
                    return state
        raise TimeoutError(f"no state from vehicle {self.link.vehicle_id!r} within {WAIT_S:g} s")

    def _end(
        self,
        state: StateMsg,
        first: StateMsg,
        cost: NavigationCost,
        history: deque[tuple[float, float, float, float, float]],
    ) -> str:
        """Why the run ends at ``state`` ("" while it goes on); ``history`` holds the control steps."""
        cfg, limits = self.config, self.config.cost
        goal = float(np.hypot(*(state.pose[:2] - cost.path.goal.numpy())))
        if cost.remaining <= cfg.goal_tolerance_m and goal <= cfg.goal_tolerance_m:
            return "goal"
        if (
            state.rolled_over
            or abs(state.pose[3]) > limits.roll_hard
            or abs(state.pose[4]) > limits.pitch_hard
        ):
            return "rollover"
        if state.t - first.t > cfg.time_limit_s:
            return "time_limit"
        return "stuck" if stuck(cfg.stuck, history, state.t, state.pose, pivots=cfg.pivots) else ""

    def _summary(
        self, end: str, path: ReferencePath, states: list[StateMsg], gaps: list[float]
    ) -> dict[str, Any]:
        poses = np.stack([s.pose for s in states])
        xy = poses[:, :2]
        distance = path.distance(torch.from_numpy(xy).float()).numpy()
        latency = [s.command_latency for s in states if s.command_latency is not None]

        def angles(a: np.ndarray) -> dict[str, float]:
            deg = np.degrees(np.abs(a))
            return {"mean_abs": round(float(deg.mean()), 3), "max_abs": round(float(deg.max()), 3)}

        return {
            "success": end == "goal",
            "end": end,
            "time_s": round(float(states[-1].t - states[0].t), 2),
            "path": {
                "length_m": round(path.length, 3),
                "mean_error_m": round(float(distance.mean()), 4),
                "max_error_m": round(float(distance.max()), 4),
                "hausdorff_m": round(hausdorff(xy, path), 4),
                "final_distance_to_goal_m": round(float(np.hypot(*(xy[-1] - path.goal.numpy()))), 3),
            },
            "roll_deg": angles(poses[:, 3]),
            "pitch_deg": angles(poses[:, 4]),
            "rls": self.adaptation.summary(),
            "stream": {"gaps": len(gaps), "gap_s": [round(g, 2) for g in gaps]},
            "control": {
                "command_latency_ms": _percentiles(latency, 1e3),
                "samples": self.config.mppi.samples,
                "horizon": self.config.mppi.horizon,
            },
        }

    def _control(
        self, planner: Planner, commands: list[np.ndarray], braked: int, budget: SampleBudget | None
    ) -> dict[str, Any]:
        """The summary's figures of the commands and of the plans they came from."""
        k = planner.samples
        # Normalised units per second, [steer, speed]: how fast the commands sent changed.
        rate = np.abs(np.diff(np.stack(commands), axis=0)) / DT if len(commands) > 1 else None
        return {
            "steps": len(commands),
            "braked_steps": braked,  # no fresh plan to follow (the first steps wait for the first plan)
            "plans": len(planner.plan_s),
            "step_ms": _percentiles(planner.plan_s, 1e3),  # plan time
            # Plans that took longer than a control period: their first controls were applied late.
            "steps_over_dt": sum(s > DT for s in planner.plan_s),
            "plan_deadline_ms": None if budget is None else round(budget.deadline_s * 1e3, 1),
            "samples_achieved": {"min": min(k), "p50": float(np.median(k))} if k else None,
            "command_rate_per_s": None
            if rate is None
            else {
                "mean": [round(float(r), 3) for r in rate.mean(0)],
                "p99": [round(float(r), 3) for r in np.percentile(rate, 99, axis=0)],
            },
        }


def _percentiles(values: list[float], scale: float = 1.0) -> dict[str, float] | None:
    """p50 and p99 of ``values`` times ``scale``; None without values."""
    if not values:
        return None
    a = np.asarray(values) * scale
    return {f"p{q}": round(float(np.percentile(a, q)), 2) for q in (50, 99)}


# --- 4. The whole run ----------------------------------------------------------------------------------


def drive(
    server: str,
    vehicle_id: str,
    path: ReferencePath,
    out: Path,
    cache: PriorCache,
    *,
    api_key: str | None,
    endpoint: str = DEFAULT_ENDPOINT,
    adapt: bool = True,
    log: Path | None = None,
    config: VehicleConfig | None = None,
    bundle_dir: Path | None = None,
    preset_name: str = "quick",
    explore_s: float = EXPLORE_S,
    navigation: NavigationConfig | None = None,
    console: Console | None = None,
    on_prior: Callable[[PriorChoice], None] | None = None,
    device: torch.device | str = "cpu",
    exploration: type[SinusoidalExploration] = SinusoidalExploration,
) -> dict[str, Any]:
    """``vertiakd drive``: find the vehicle, get a prior (exploring ``explore_s`` unless ``log`` is
    given; ``on_prior`` is called with it before the run), drive ``path``; writes ``out/explore.npz``
    (when explored), ``out/run.npz``, ``out/plan.npz`` (:class:`vertiakd.foxglove.DrivePlan`) and
    ``out/summary.json``, and returns the summary.

    The exploration log's patches follow the given bundle's preset, else the preset ``preset_name``
    (they must match the server's library, which refuses other patch sizes). ``exploration``: the
    signals that suit the vehicle's steering (:func:`vertiakd.exploration.exploration_for`). MPPI computes
    on ``device``.
    """
    console = console or Console(stderr=True)
    models = TrainedModels.from_bundle(Bundle.open(bundle_dir)) if bundle_dir is not None else None
    patch = models.preset.patch if models is not None else preset(preset_name).patch
    files: dict[str, str] = {}
    with VehicleLink(vehicle_id, endpoint) as link:
        link.wait_for_vehicle(WAIT_S)
        console.print(f"found vehicle [bold]{vehicle_id}[/bold] via {endpoint}")

        def adaptation_log() -> Log:
            if log is not None:
                return read_log(log)
            drive_log = explore(
                link, patch, explore_s, vehicle_config=config, console=console, exploration=exploration
            )
            files["explore"] = str(write_log(out / "explore.npz", drive_log))
            return drive_log

        choice, _ = acquire_prior(
            server,
            api_key,
            vehicle_id,
            adaptation_log,
            cache,
            config=config,
            bundle_dir=bundle_dir,
            console=console,
        )
        if models is None or models.version != choice.library_version:
            models = TrainedModels.from_bundle(Bundle.open(choice.bundle_dir))
        console.print(f"prior: {choice.source} (library {choice.library_version[:12]})")
        if on_prior is not None:
            on_prior(choice)
        navigator = Navigator(
            link, models, choice.alpha, adapt=adapt, config=navigation, console=console, device=device
        )
        result = navigator.run(path)
    if result.log is not None:
        files["run"] = str(write_log(out / "run.npz", result.log))
    if result.plan is not None:  # beside run.npz, where `vertiakd log export` finds it
        out.mkdir(parents=True, exist_ok=True)
        files["plan"] = str(result.plan.save(out / PLAN_FILE))
    summary = {"vehicle_id": vehicle_id, **result.summary, "prior": choice.summary(), "files": files}
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
