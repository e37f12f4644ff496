"""One vehicle in one world: explore, compute the prior, run every trial in every mode, and record the
trials and Table III's cells of each mode."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from client.costs import ReferencePath
from client.explore import explore
from client.vehicle_client import NavigationResult, Navigator
from sim.collect import job_seed
from sim.inprocess import InProcessLink
from sim.terrain import World, WorldSpec, generate
from sim.vehicle import DEFAULT_PLATFORM, platform
from vertiakd.bundle import Bundle
from vertiakd.experiments.common import NovelVehicle
from vertiakd.experiments.navigation.settings import NavigationSettings, TrialPlan, trial_plans
from vertiakd.experiments.navigation.study import one_step_study
from vertiakd.experiments.statistics import wilson_interval
from vertiakd.exploration import exploration_for
from vertiakd.function_encoder import ProgressFn
from vertiakd.logs import write_log
from vertiakd.prior import PriorEngine


@dataclass
class Trial:
    """One trial of one mode: its plan, the Navigator's result and its online one-step errors."""

    plan: TrialPlan
    mode: str
    result: NavigationResult
    online_errors: np.ndarray  # (n,) m, OnlineAdaptation.errors: one per transition of result.log
    log_file: str | None  # relative to the output folder


@dataclass
class WorldRun:
    """One vehicle in one world: ``record`` (JSON) and the arrays behind the plots."""

    record: dict[str, Any]
    paths: dict[str, list[np.ndarray]]  # mode -> per trial, (N, 2) executed x, y (m)
    outcomes: dict[str, list[bool]]  # mode -> per trial, success


def _stats(values: Sequence[float]) -> dict[str, float] | None:
    """Mean and (population) std, None without values."""
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std())}


def mode_metrics(trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Table III's cells for one mode: the success rate with its 95% Wilson interval
    (:func:`~vertiakd.experiments.statistics.wilson_interval`), traversal time and Hausdorff distance over
    the successful trials, roll and pitch (mean |angle| of each trial, deg) over all trials."""
    ok = [t for t in trials if t["success"]]
    control = [t["summary"]["control"] for t in trials]
    return {
        "trials": len(trials),
        "successes": len(ok),
        "success_rate": len(ok) / len(trials),
        "success_rate_ci95": list(wilson_interval(len(ok), len(trials))),
        "time_s": _stats([t["time_s"] for t in ok]),
        "hausdorff_m": _stats([t["hausdorff_m"] for t in ok]),
        "roll_deg": _stats([t["roll_deg"] for t in trials]),
        "pitch_deg": _stats([t["pitch_deg"] for t in trials]),
        "ends": dict(Counter(t["end"] for t in trials)),
        "control": {
            "steps": sum(c["steps"] for c in control),
            "steps_over_dt": sum(c["steps_over_dt"] for c in control),
            "step_ms_p50": _stats([c["step_ms"]["p50"] for c in control if c["step_ms"]]),
        },
    }


def _trial_record(t: Trial) -> dict[str, Any]:
    s = t.result.summary
    return {
        "trial": t.plan.trial,
        "mode": t.mode,
        "start": list(t.plan.start),
        "start_pose": t.result.poses[0].tolist(),  # the first state received after the reset
        "mppi_seed": t.plan.mppi_seed,
        "success": t.result.success,
        "end": t.result.end,
        "time_s": s["time_s"],
        "hausdorff_m": s["path"]["hausdorff_m"],
        "roll_deg": s["roll_deg"]["mean_abs"],
        "pitch_deg": s["pitch_deg"]["mean_abs"],
        "log": t.log_file,
        "summary": s,
    }


def navigate_world(
    engine: PriorEngine,
    vehicle_id: str,
    vehicle: NovelVehicle,
    role: str,
    world: World,
    path: ReferencePath,
    plans: Sequence[TrialPlan],
    settings: NavigationSettings,
    out: Path,
    on_trial: ProgressFn | None = None,
) -> WorldRun:
    """Explore, prior, then every trial in every mode, for one vehicle in one world; logs under
    ``out/logs/<vehicle>/<world>/``. ``on_trial(done, total, NaN)`` after each trial."""
    models = engine.models
    modes = settings.modes()
    quiet = Console(quiet=True)  # the progress bar speaks for the runs
    world_id = world.spec.world_id
    logs = out / "logs" / vehicle_id / world_id

    seconds: dict[str, float] = {}
    began = time.perf_counter()
    patch = models.preset.patch
    params = platform(vehicle.platform)
    link = InProcessLink.simulate(vehicle.config, world, vehicle_id, patch, console=quiet, params=params)
    explored = explore(
        link,
        patch,
        settings.explore_s,
        seed=job_seed(settings.seed, vehicle_id, world_id),
        world_id=world_id,
        vehicle_config=vehicle.given_config,
        console=quiet,
        exploration=exploration_for(params.steering),
        platform=None if vehicle.platform == DEFAULT_PLATFORM else vehicle.platform,
    )
    write_log(logs / "explore.npz", explored)
    seconds["explore"] = round(time.perf_counter() - began, 2)
    began = time.perf_counter()
    prior = engine.prior(explored, vehicle.given_config)
    seconds["prior"] = round(time.perf_counter() - began, 2)

    began = time.perf_counter()
    trials: list[Trial] = []
    for plan in plans:
        for mode, spec in modes.items():
            navigator = Navigator(
                link,
                models,
                prior.alpha_prior,
                adapt=spec.adapt,
                config=settings.navigation(path, plan.mppi_seed, spec, pivots=params.pivots),
                console=quiet,
                device=settings.device,
            )
            result = navigator.run(path, start=plan.start, world_id=world_id)
            log_file = None
            if result.log is not None:
                name = logs / f"{mode}-{plan.trial}.npz"
                log_file = str(write_log(name, result.log).relative_to(out))
            errors = np.asarray(navigator.adaptation.errors)
            trials.append(Trial(plan, mode, result, errors, log_file))
            if on_trial is not None:
                on_trial(len(trials), len(plans) * len(modes), math.nan)
    seconds["trials"] = round(time.perf_counter() - began, 2)

    records = [_trial_record(t) for t in trials]
    record: dict[str, Any] = {
        "role": role,
        "world_id": world_id,
        "exploration": {
            "transitions": len(explored),
            "episodes": len(np.unique(explored.episode)),
            "log": str((logs / "explore.npz").relative_to(out)),
        },
        "prior": prior.record(),
        "modes": {
            mode: {"metrics": mode_metrics([r for r in records if r["mode"] == mode])} for mode in modes
        },
        "trials": records,
        "wall_s": seconds,
    }
    run = WorldRun(
        record,
        paths={m: [t.result.poses[:, :2] for t in trials if t.mode == m] for m in modes},
        outcomes={m: [t.result.success for t in trials if t.mode == m] for m in modes},
    )
    if settings.study:
        began = time.perf_counter()
        record["study"] = one_step_study(models, prior.alpha_prior, trials, settings.study_bin_s)
        seconds["study"] = round(time.perf_counter() - began, 2)
    return run


@dataclass(frozen=True)
class WorldJob:
    """:func:`navigate_world` for one vehicle in one world, from what a spawned worker process can unpickle
    (a job of :func:`~vertiakd.experiments.workers.run_jobs`): the library is opened from its folder and
    the world generated from its spec where the job runs. The vehicle waits while MPPI plans, so a trial
    does not depend on how fast the process that runs it is."""

    bundle_dir: str
    vehicle_id: str
    vehicle: NovelVehicle
    role: str
    spec: WorldSpec
    settings: NavigationSettings
    out: Path

    @property
    def name(self) -> str:
        return f"{self.vehicle_id} {self.spec.world_id} ({self.role})"

    def run(self, progress: ProgressFn | None = None) -> WorldRun:
        engine = PriorEngine.from_bundle(Bundle.open(self.bundle_dir), self.settings.device)
        path = self.settings.reference()
        plans = trial_plans(path, self.settings)
        world = generate(self.spec)
        args = (self.vehicle_id, self.vehicle, self.role, world, path, plans, self.settings, self.out)
        return navigate_world(engine, *args, progress)
