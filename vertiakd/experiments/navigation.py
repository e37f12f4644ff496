"""``vertiakd eval navigation``: the paper's Table III (Sec. V-A.2, closed-loop trajectory tracking) on our
simulator, and a study of the model's one-step error under RLS.

For every vehicle configuration, in a *seen* world (default: the bundle's first training world) and an
*unseen* one (default: :func:`vertiakd.experiments.worlds.unseen_world`):

1. the vehicle explores for ``explore_s`` of vehicle time (the paper's minute) with the client's own
   drive (:func:`client.explore.explore`), and :class:`vertiakd.prior.PriorEngine` computes its
   ``alpha_prior`` from that log with the configuration given (conditional embeddings);
2. ``trials`` trials follow the reference path with the client's
   :class:`~client.vehicle_client.Navigator` in two modes, **adapted** (RLS refines alpha from the
   streamed transitions) and **fixed** (alpha stays at the prior). Trial i starts both modes from the
   same pose, the path start moved sideways and turned by a draw of seed ``(seed, i)``, with the same
   MPPI seed, so the two modes are compared pair by pair. Optional **cautious** modes (one per weight
   in ``NavigationSettings.cautious``) are adapted trials whose MPPI cost also charges the model's
   predictive variance from the RLS covariance (:func:`client.dynamics.planar_variance`): does making
   MPPI careful where the model is unsure help?

The vehicle runs in this process (:class:`sim.inprocess.InProcessLink`) in lockstep with the client:
MPPI plans once per 0.1 s simulated step on that step's state, as in real time, and the runs are
deterministic. The plans' wall times are reported, with the number that took longer than a step (they
would have been a step late in real time on this machine). Success is :func:`success_definition`.

Beyond the paper (``study``): on every adapted trial's own stream, the one-step position error
``|[dx, dy, dz] predicted - true|`` (m) of the fixed prior, of the RLS alpha at that moment (before it
learnt from that transition: the error :class:`client.adapt.OnlineAdaptation` tracks) and of a hindsight
reference like From Scratch's alpha: ridge regression (Eqn. 2) on all of the vehicle's navigation
transitions in that world, the floor the RLS alpha should approach. Errors are binned over the run's
time.
"""

from __future__ import annotations

import itertools
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from client.costs import NAMED_PATHS, NavigationCostConfig, ReferencePath
from client.explore import EXPLORE_S, explore
from client.mppi import MPPIConfig
from client.vehicle_client import NavigationConfig, NavigationResult, Navigator, path_start
from sim.collect import job_seed
from sim.env import START_MARGIN_M
from sim.inprocess import InProcessLink
from sim.terrain import World, WorldSpec, generate
from vertiakd.bundle import Bundle
from vertiakd.config import DT, VehicleConfig
from vertiakd.experiments import write_report
from vertiakd.experiments.common import OneStep
from vertiakd.experiments.worlds import require_this_simulator, trained_on, training_worlds, unseen_world
from vertiakd.function_encoder import ridge_coefficients
from vertiakd.library import TrainedModels
from vertiakd.logs import Log, write_log
from vertiakd.pipeline import progress_display
from vertiakd.prior import PriorEngine
from vertiakd.training_data import Rows, log_features


@dataclass(frozen=True)
class Mode:
    """How the trials of one mode drive."""

    adapt: bool  # RLS refines alpha online
    uncertainty_weight: float | None = None  # of the cost's predictive-variance term; None: no such term

    @property
    def label(self) -> str:
        if self.uncertainty_weight is not None:
            return f"Cautious (w {self.uncertainty_weight:g})"
        return "Adapted prior" if self.adapt else "Fixed prior"


MODES = {"adapted": Mode(adapt=True), "fixed": Mode(adapt=False)}  # Table III's two
ROLES = ("seen", "unseen")
SERIES = {"fixed": "fixed prior", "adapted": "RLS alpha at that moment", "hindsight": "hindsight ridge alpha"}


# --- Settings --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavigationSettings:
    """Sizes of one Table III run."""

    trials: int = 5  # per vehicle, world and mode (paper: five)
    path: str = "s-curve"  # a named path (client.costs.NAMED_PATHS), centred on the map, or a waypoint file
    path_length_m: float = 20.0  # m, length of a named path
    nominal_speed_mps: float = 1.0  # m/s; the time limit is the path length at this speed
    explore_s: float = EXPLORE_S  # s of vehicle time explored for the prior in each world
    samples: int = 256  # MPPI K
    horizon: int = 20  # MPPI T (steps of 0.1 s)
    control_cost: float = 0.0  # gamma of MPPI's information-theoretic control cost (client.mppi); 0: none
    workers: int = 1  # MPPI rollout threads (client.mppi); the in-process vehicle waits while MPPI plans
    start_offset_m: float = 0.3  # m, trial starts are moved sideways off the path by up to this
    start_yaw_rad: float = 0.1  # rad, and turned by up to this
    seed: int = 0
    study: bool = True  # the one-step error study (module docstring)
    study_bin_s: float = 2.0  # s, width of its time bins
    # Weights of the cost's uncertainty term (client.costs, per m^2 of predicted planar variance per
    # step); each adds a cautious mode: RLS on, and MPPI charged for where the model is unsure.
    cautious: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        least = {"trials": 1, "samples": 2, "horizon": 1, "workers": 1, "seed": 0}
        bad = [f"{n} >= {m}" for n, m in least.items() if getattr(self, n) < m]
        positive = ("path_length_m", "nominal_speed_mps", "explore_s", "study_bin_s")
        bad += [
            f"{n} > 0" for n in positive if not (math.isfinite(getattr(self, n)) and getattr(self, n) > 0)
        ]
        bad += [f"{n} >= 0" for n in ("start_offset_m", "start_yaw_rad") if not getattr(self, n) >= 0]
        if not all(math.isfinite(w) and w > 0 for w in self.cautious):
            bad.append("every cautious weight > 0")
        if len(set(self.cautious)) != len(self.cautious):
            bad.append("distinct cautious weights")
        if bad:
            raise ValueError(f"navigation settings need {', '.join(bad)}")

    def reference(self) -> ReferencePath:
        """The reference path: a named one of ``path_length_m`` centred on the map (whose centre is the
        world origin), or the waypoints of a file, in world coordinates."""
        path = ReferencePath.load(self.path, self.path_length_m)
        if self.path not in NAMED_PATHS:
            return path
        points = path.waypoints
        return ReferencePath(points - (points.min(0).values + points.max(0).values) / 2)

    def time_limit_s(self, path: ReferencePath) -> float:
        """s of vehicle time to reach the goal: the path at ``nominal_speed_mps``."""
        return path.length / self.nominal_speed_mps

    def modes(self) -> dict[str, Mode]:
        """Adapted and fixed, then one ``cautious-<weight>`` mode per cautious weight."""
        return MODES | {f"cautious-{w:g}": Mode(adapt=True, uncertainty_weight=w) for w in self.cautious}

    def navigation(
        self, path: ReferencePath, mppi_seed: int, mode: Mode = MODES["adapted"]
    ) -> NavigationConfig:
        mppi = MPPIConfig(
            samples=self.samples,
            horizon=self.horizon,
            control_cost=self.control_cost,
            seed=mppi_seed,
            workers=self.workers,
        )
        weight = mode.uncertainty_weight
        cost = NavigationCostConfig() if weight is None else NavigationCostConfig(uncertainty_weight=weight)
        return NavigationConfig(
            mppi=mppi, cost=cost, cautious=weight is not None, time_limit_s=self.time_limit_s(path)
        )


@dataclass(frozen=True)
class TrialPlan:
    """What both modes of one trial share."""

    trial: int
    start: tuple[float, float, float]  # (x m, y m, yaw rad) the vehicle is reset to
    mppi_seed: int


def trial_plans(path: ReferencePath, settings: NavigationSettings) -> list[TrialPlan]:
    """Per trial, the path start moved sideways and turned by uniform draws of seed (seed, trial)."""
    x, y, yaw = path_start(path)
    plans = []
    for trial in range(settings.trials):
        rng = np.random.default_rng([settings.seed, trial])
        side, turn = rng.uniform(-1.0, 1.0, 2)
        offset = float(side) * settings.start_offset_m
        start = (
            x - math.sin(yaw) * offset,
            y + math.cos(yaw) * offset,
            yaw + float(turn) * settings.start_yaw_rad,
        )
        plans.append(TrialPlan(trial, start, int(rng.integers(2**31))))
    return plans


def success_definition(path: ReferencePath, settings: NavigationSettings) -> str:
    """The success criterion in words, with its numbers (those of the Navigator's ends)."""
    nav = settings.navigation(path, mppi_seed=0)
    cost = nav.cost
    return (
        f"the vehicle gets within {nav.goal_tolerance_m:g} m of the goal, with at most that much of the path "
        f"left, within {settings.time_limit_s(path):.1f} s of vehicle time (the {path.length:.1f} m path at "
        f"a nominal {settings.nominal_speed_mps:g} m/s), without rolling over (the simulator's rollover "
        f"flag, or |roll| > {math.degrees(cost.roll_hard):.0f}° or |pitch| > "
        f"{math.degrees(cost.pitch_hard):.0f}°) and without getting stuck (moving less than "
        f"{nav.stuck.distance_m:g} m over {nav.stuck.window_s:g} s while commanded at least "
        f"{nav.stuck.command_mps:g} m/s on average)"
    )


# --- One vehicle in one world ----------------------------------------------------------------------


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
    """Table III's cells for one mode: traversal time and Hausdorff distance over the successful trials,
    roll and pitch (mean |angle| of each trial, deg) over all trials."""
    ok = [t for t in trials if t["success"]]
    control = [t["summary"]["control"] for t in trials]
    return {
        "trials": len(trials),
        "successes": len(ok),
        "success_rate": len(ok) / len(trials),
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
    config: VehicleConfig,
    role: str,
    world: World,
    path: ReferencePath,
    plans: Sequence[TrialPlan],
    settings: NavigationSettings,
    out: Path,
    progress: Progress | None = None,
    task: Any = None,
) -> WorldRun:
    """Explore, prior, then every trial in every mode, for one vehicle in one world; logs under
    ``out/logs/<vehicle>/<world>/``."""
    models = engine.models
    modes = settings.modes()
    quiet = Console(quiet=True)  # the progress bar speaks for the runs
    world_id = world.spec.world_id
    logs = out / "logs" / vehicle_id / world_id

    def status(what: str) -> None:
        if progress is not None and task is not None:
            progress.update(task, description=f"{vehicle_id} {world_id} ({role}): {what}")

    seconds: dict[str, float] = {}
    began = time.perf_counter()
    status("exploring")
    patch = models.preset.patch
    link = InProcessLink.simulate(config, world, vehicle_id, patch, console=quiet)
    explored = explore(
        link,
        patch,
        settings.explore_s,
        seed=job_seed(settings.seed, vehicle_id, world_id),
        world_id=world_id,
        vehicle_config=config,
        console=quiet,
    )
    write_log(logs / "explore.npz", explored)
    seconds["explore"] = round(time.perf_counter() - began, 2)
    status("prior")
    began = time.perf_counter()
    prior = engine.prior(explored, config)
    seconds["prior"] = round(time.perf_counter() - began, 2)

    began = time.perf_counter()
    trials: list[Trial] = []
    for plan in plans:
        for mode, spec in modes.items():
            status(f"{mode} trial {plan.trial + 1}/{settings.trials}")
            navigator = Navigator(
                link,
                models,
                prior.alpha_prior,
                adapt=spec.adapt,
                config=settings.navigation(path, plan.mppi_seed, spec),
                console=quiet,
            )
            result = navigator.run(path, start=plan.start, world_id=world_id)
            log_file = None
            if result.log is not None:
                name = logs / f"{mode}-{plan.trial}.npz"
                log_file = str(write_log(name, result.log).relative_to(out))
            errors = np.asarray(navigator.adaptation.errors)
            trials.append(Trial(plan, mode, result, errors, log_file))
            if progress is not None and task is not None:
                progress.advance(task)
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
        status("one-step study")
        began = time.perf_counter()
        record["study"] = one_step_study(models, prior.alpha_prior, trials, settings.study_bin_s)
        seconds["study"] = round(time.perf_counter() - began, 2)
    return run


# --- The one-step study ----------------------------------------------------------------------------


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
    ``bin_s`` s of run time; see the module docstring."""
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


# --- The whole run ---------------------------------------------------------------------------------


def resolve_worlds(bundle: Bundle, seen: WorldSpec | None, unseen: WorldSpec | None) -> dict[str, WorldSpec]:
    """role -> world: the seen world defaults to the bundle's first training world, the unseen one to
    :func:`~vertiakd.experiments.worlds.unseen_world`; refuses an unseen world the bundle trained on."""
    worlds = {"seen": seen or training_worlds(bundle)[0], "unseen": unseen or unseen_world(bundle)}
    training = trained_on(bundle)
    if worlds["unseen"].world_id in training:
        raise ValueError(
            f"unseen world {worlds['unseen'].world_id} is one of the bundle's training worlds "
            f"({', '.join(sorted(training))}); name another with --unseen-world"
        )
    if worlds["seen"] == worlds["unseen"]:
        raise ValueError(f"the seen and unseen worlds are both {worlds['seen'].world_id}")
    return worlds


def check_fits(world: World, path: ReferencePath, plans: Sequence[TrialPlan]) -> None:
    """Refuse a path that leaves the world's map, or a trial start too near its border to reset to."""
    name = f"world {world.spec.world_id}'s {world.spec.size_m:g} m map (centred on the origin)"
    if not all(world.contains(x, y) for x, y in path.waypoints.tolist()):
        raise ValueError(f"path: the reference path leaves {name}")
    for plan in plans:
        if not world.contains(plan.start[0], plan.start[1], margin=START_MARGIN_M):
            x, y, _ = plan.start
            raise ValueError(
                f"path: trial {plan.trial} starts at ({x:.2f}, {y:.2f}) m, not {START_MARGIN_M:g} m "
                f"inside {name}"
            )


def run_navigation(
    bundle_dir: str | Path,
    vehicles: Sequence[VehicleConfig],
    out_dir: str | Path,
    settings: NavigationSettings,
    seen: WorldSpec | None = None,
    unseen: WorldSpec | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Table III (and the study) for every vehicle configuration; writes ``report.md``, ``results.json``,
    one ``paths_<vehicle>_<role>.png`` per vehicle and world, ``study.png`` and the logs to ``out_dir``.
    Returns the results document."""
    if not vehicles:
        raise ValueError("vehicle: name at least one vehicle configuration")
    for config in vehicles:
        try:
            config.require_simulable()
        except ValueError as exc:
            raise ValueError(f"vehicle {config.label()}: the simulator cannot build it: {exc}") from exc
    start = time.perf_counter()
    bundle = Bundle.open(bundle_dir)
    simulator = require_this_simulator(bundle)
    worlds = resolve_worlds(bundle, seen, unseen)
    path = settings.reference()
    plans = trial_plans(path, settings)
    built = {role: generate(spec) for role, spec in worlds.items()}
    for world in built.values():
        check_fits(world, path, plans)
    training = trained_on(bundle)
    engine = PriorEngine.from_bundle(bundle)
    models = engine.models
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    runs: list[tuple[str, VehicleConfig, dict[str, WorldRun]]] = []
    progress = progress_display(console)
    with progress:
        total = len(vehicles) * len(ROLES) * len(settings.modes()) * settings.trials
        task = progress.add_task("trials", total=total)
        for i, config in enumerate(vehicles):
            vid = f"nav-{i}"
            by_role = {
                role: navigate_world(engine, vid, config, role, w, path, plans, settings, out, progress, task)
                for role, w in built.items()
            }
            runs.append((vid, config, by_role))

    with_plots = time.perf_counter()
    for vid, config, by_role in runs:
        for role, run in by_role.items():
            plot_paths(run, path, vid, config, out / f"paths_{vid}_{role}.png")
    if settings.study:
        plot_study(runs, out / "study.png")
    results: dict[str, Any] = {
        "bundle": {
            "dir": str(bundle_dir),
            "version": bundle.version,
            "preset": models.preset.name,
            "simulator": simulator,
        },
        "settings": asdict(settings),
        "modes": {name: asdict(mode) | {"label": mode.label} for name, mode in settings.modes().items()},
        "path": {
            "spec": settings.path,
            "length_m": path.length,
            "waypoints": path.waypoints.tolist(),
        },
        "success": {
            "definition": success_definition(path, settings),
            "time_limit_s": settings.time_limit_s(path),
        },
        "worlds": {
            role: {"world_id": w.world_id, "in_training": w.world_id in training}
            for role, w in worlds.items()
        },
        "rls": models.preset.rls.model_dump(),
        "vehicles": [
            {
                "vehicle_id": vid,
                "config": config.as_array().tolist(),
                "label": config.label(),
                "out_of_training_range": config.out_of_range(),
                "worlds": {role: run.record for role, run in by_role.items()},
            }
            for vid, config, by_role in runs
        ],
        "wall_s": {},
    }
    return write_report(out, results, render_report, start, with_plots)


# --- Report and plots ------------------------------------------------------------------------------


def _cell(stat: dict[str, float] | None, unit: str) -> str:
    return "–" if stat is None else f"{stat['mean']:.2f}{unit} ± {stat['std']:.2f}{unit}"


def _opt(value: float | None, fmt: str = ".3f") -> str:
    return "–" if value is None else format(value, fmt)


def render_report(results: dict[str, Any]) -> str:
    """``report.md``: per vehicle, Table III for both worlds, then the study and the control timing."""
    s = results["settings"]
    worlds = results["worlds"]
    modes = results["modes"]
    cautious = [m for m, spec in modes.items() if spec["uncertainty_weight"] is not None]
    lines = [
        "# Closed-loop navigation on novel vehicles (paper Table III)",
        "",
        f"Bundle `{results['bundle']['version'][:12]}` ({results['bundle']['preset']} preset), "
        f"simulator `{results['bundle']['simulator']}`. Path "
        f"`{s['path']}`, {results['path']['length_m']:.1f} m"
        + (", centred on the map" if s["path"] in NAMED_PATHS else "")
        + f". {s['trials']} trials per vehicle, world and mode; MPPI {s['samples']} samples, horizon "
        f"{s['horizon']} steps"
        + (f", control cost gamma {s['control_cost']:g}" if s.get("control_cost") else "")
        + ". Each trial starts every mode from the same pose (the path start moved "
        f"sideways by up to {s['start_offset_m']:g} m and turned by up to {s['start_yaw_rad']:g} rad) "
        "with the same MPPI seed. The prior of each world comes from "
        f"{s['explore_s']:g} s of the vehicle's exploration there, configuration given.",
        "",
        "Worlds: "
        + ", ".join(
            f"{role} {w['world_id']}"
            + (
                " (**not** a training world of this bundle)"
                if role == "seen" and not w["in_training"]
                else ""
            )
            for role, w in worlds.items()
        )
        + ". **Adapted prior**: RLS refines alpha online; **fixed prior**: alpha stays at the prior."
        + (
            " **Cautious (w)**: adapted, and MPPI's cost adds w × (var(dx) + var(dy)) per step, the "
            "predicted planar variance diag(G P Gᵀ) (m²) from the RLS covariance P."
            if cautious
            else ""
        ),
        "",
        f"**Success**: {results['success']['definition']}. Traversal time and Hausdorff distance (HD, "
        "planar, to the reference path) are over the successful trials; roll and pitch (mean |angle| of "
        "each trial) over all trials; mean ± std (population) over trials.",
        "",
    ]
    for v in results["vehicles"]:
        lines += [f"## {v['label']} ({v['vehicle_id']})", ""]
        if v["out_of_training_range"]:
            lines += ["Outside the training ranges: " + "; ".join(v["out_of_training_range"]), ""]
        lines += [
            "| | " + " | ".join(spec["label"] for spec in modes.values()) + " |",
            "|---" * (len(modes) + 1) + "|",
        ]
        for role in ROLES:
            w = v["worlds"][role]
            m = {mode: w["modes"][mode]["metrics"] for mode in modes}
            lines.append(f"| **{role.capitalize()} environment** ({w['world_id']}) |" + " |" * len(modes))
            rows = [
                ("Success rate ↑", lambda x: f"{x['successes']}/{x['trials']}"),
                ("Traversal time ↓", lambda x: _cell(x["time_s"], "s")),
                ("HD ↓", lambda x: _cell(x["hausdorff_m"], "m")),
                ("Roll ↓", lambda x: _cell(x["roll_deg"], "°")),
                ("Pitch ↓", lambda x: _cell(x["pitch_deg"], "°")),
            ]
            for label, cell in rows:
                lines.append(f"| {label} | " + " | ".join(cell(m[mode]) for mode in modes) + " |")
        lines.append("")
        for role in ROLES:
            w = v["worlds"][role]
            prior = w["prior"]
            ends = "; ".join(
                f"{mode}: " + ", ".join(f"{k} {n}" for k, n in w["modes"][mode]["metrics"]["ends"].items())
                for mode in modes
            )
            lines.append(
                f"- {w['world_id']}: ends {ends}. Prior from {w['exploration']['transitions']} transitions "
                f"({w['exploration']['episodes']} episodes), retained descriptors {prior['retained']}, OOD "
                f"score {prior['ood_score']:.2f}"
                + (" (out of distribution)" if prior["out_of_distribution"] else "")
                + f". Plot `paths_{v['vehicle_id']}_{role}.png`."
            )
        lines.append("")
    if {"adapted", "fixed"} <= set(modes):
        lines += adapted_vs_fixed_section(results)
    if s["study"]:
        lines += [
            "## Beyond the paper: one-step model error with RLS on and off",
            "",
            "On every adapted trial's own stream: the one-step position error |[dx, dy, dz] predicted − "
            "true| (m) of the fixed prior, of the RLS alpha at that moment (before it learnt from that "
            "transition) and of alpha fitted in hindsight by ridge regression (Eqn. 2) on all of the "
            "vehicle's navigation transitions in that world (both modes; the floor for RLS). "
            f"RLS updates alpha every {results['rls']['buffer']} accepted transitions; the first bin is "
            f"each run's first {s['study_bin_s']:g} s. Means over all transitions, then over the first bin "
            "and after it; RLS / fixed is the ratio of their errors on the same transitions.",
            "",
            "| Vehicle | World | Transitions | Fixed prior | RLS alpha | Hindsight | Fixed: first bin → "
            "after | RLS: first bin → after | RLS / fixed: first bin → after | RLS error falls |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for v in results["vehicles"]:
            for role in ROLES:
                st = v["worlds"][role].get("study", {})
                if not st.get("transitions"):
                    lines.append(f"| {v['label']} | {v['worlds'][role]['world_id']} | 0 |" + " – |" * 7)
                    continue
                mean, early, late = st["mean_m"], st["first_bin_m"], st["after_first_bin_m"]
                ratio, falls = st["adapted_over_fixed"], st["adapted_error_falls"]
                lines.append(
                    f"| {v['label']} | {v['worlds'][role]['world_id']} | {st['transitions']} | "
                    f"{_opt(mean['fixed'])} | {_opt(mean['adapted'])} | {_opt(mean['hindsight'])} | "
                    f"{_opt(early['fixed'])} → {_opt(late['fixed'])} | "
                    f"{_opt(early['adapted'])} → {_opt(late['adapted'])} | "
                    f"{_opt(ratio['first_bin'], '.2f')} → {_opt(ratio['after_first_bin'], '.2f')} | "
                    f"{'–' if falls is None else ('yes' if falls else 'no')} |"
                )
        lines += ["", "Binned errors (m) in `study.png` and `results.json` (`study.bins`).", ""]
    if cautious:
        lines += caution_section(results, cautious)
    lines += ["## Control timing", ""]
    for v in results["vehicles"]:
        for role in ROLES:
            for mode in modes:
                c = v["worlds"][role]["modes"][mode]["metrics"]["control"]
                p50 = None if c["step_ms_p50"] is None else c["step_ms_p50"]["mean"]
                where = f"{v['vehicle_id']} {v['worlds'][role]['world_id']} {mode}"
                lines.append(
                    f"- {where}: {c['steps']} control steps, median step {_opt(p50, '.0f')} ms (mean over "
                    f"trials), {c['steps_over_dt']} over {DT * 1e3:.0f} ms (a step late in real time)"
                )
    lines += [
        "",
        f"Total wall time {results['wall_s']['total']:.1f} s; every number in `results.json`, every run's "
        "log under `logs/`.",
        "",
    ]
    return "\n".join(lines)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p of ``b`` pairs where only the first mode succeeded against ``c`` where
    only the second did: the binomial test of b in b + c at 1/2 (1 with no discordant pair)."""
    from scipy.stats import binomtest

    return 1.0 if b + c == 0 else float(binomtest(b, b + c, 0.5).pvalue)


def adapted_vs_fixed_section(results: dict[str, Any]) -> list[str]:
    """Adapted against fixed per world over every vehicle, trial by trial (same vehicle, start and MPPI
    seed): successes, the discordant pairs and their exact McNemar p, HD over the successful trials and,
    among the pairs where both succeeded, how often adapting lowered HD."""
    lines = [
        "## Adapted against fixed, paired over every vehicle",
        "",
        "Pairs are the trials with the same vehicle, world, start and MPPI seed. *Only adapted* / *only "
        "fixed*: pairs where one mode alone reached the goal; p: two-sided exact McNemar test on them. HD "
        "is the mean over each mode's successful trials; *lower HD* counts, among the pairs where both "
        "succeeded, those where the adapted run's HD was lower.",
        "",
        "| World | Success adapted / fixed | Only adapted | Only fixed | McNemar p | HD adapted / fixed (m) "
        "| Lower HD (adapted) |",
        "|---|---|---|---|---|---|---|",
    ]
    for role in (*ROLES, "both"):
        pairs = []
        for v in results["vehicles"]:
            for r in ROLES if role == "both" else (role,):
                by = {(t["mode"], t["trial"]): t for t in v["worlds"][r]["trials"]}
                pairs += [(by["adapted", n], by["fixed", n]) for mode, n in by if mode == "adapted"]
        only_a = sum(a["success"] and not f["success"] for a, f in pairs)
        only_f = sum(f["success"] and not a["success"] for a, f in pairs)
        both = [(a, f) for a, f in pairs if a["success"] and f["success"]]
        lower = sum(a["hausdorff_m"] < f["hausdorff_m"] for a, f in both)
        hd = " / ".join(_mean_of([t[i] for t in pairs if t[i]["success"]], "hausdorff_m") for i in (0, 1))
        where = "both worlds" if role == "both" else f"{role} ({results['worlds'][role]['world_id']})"
        lines.append(
            f"| {where} | {sum(a['success'] for a, _ in pairs)}/{len(pairs)} / "
            f"{sum(f['success'] for _, f in pairs)}/{len(pairs)} | {only_a} | {only_f} | "
            f"{mcnemar_exact(only_a, only_f):.3f} | {hd} | {lower} of {len(both)} |"
        )
    return [*lines, ""]


def _mean_of(trials: Sequence[dict[str, Any]], key: str) -> str:
    return f"{np.mean([t[key] for t in trials]):.2f}" if trials else "–"


def caution_section(results: dict[str, Any], cautious: Sequence[str]) -> list[str]:
    """Each cautious mode against the adapted one, per world over every vehicle: success, and pair by
    pair (same start and MPPI seed, both successful) how often caution lowered time and HD."""
    lines = [
        "## Beyond the paper: does the RLS covariance make MPPI better?",
        "",
        "Each cautious mode against the adapted prior it extends, over every vehicle. Time and HD are "
        "means over the successful trials, roll and pitch over all; *paired* counts, among the trials "
        "with the same vehicle, start and MPPI seed where both succeeded, those where caution was lower.",
        "",
        "| Mode | World | Success (cautious vs adapted) | Time (s) | HD (m) | Paired: faster "
        "| Paired: lower HD | Roll / pitch (°) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode in cautious:
        for role in ROLES:
            by_key = {
                m: {
                    (v["vehicle_id"], t["trial"]): t
                    for v in results["vehicles"]
                    for t in v["worlds"][role]["trials"]
                    if t["mode"] == m
                }
                for m in (mode, "adapted")
            }
            c_all, a_all = list(by_key[mode].values()), list(by_key["adapted"].values())
            c_ok, a_ok = [t for t in c_all if t["success"]], [t for t in a_all if t["success"]]
            both = [
                (c, by_key["adapted"][k])
                for k, c in by_key[mode].items()
                if c["success"] and by_key["adapted"][k]["success"]
            ]
            faster = sum(c["time_s"] < a["time_s"] for c, a in both)
            closer = sum(c["hausdorff_m"] < a["hausdorff_m"] for c, a in both)
            lines.append(
                f"| {results['modes'][mode]['label']} | {role} | {len(c_ok)}/{len(c_all)} vs "
                f"{len(a_ok)}/{len(a_all)} | {_mean_of(c_ok, 'time_s')} vs {_mean_of(a_ok, 'time_s')} | "
                f"{_mean_of(c_ok, 'hausdorff_m')} vs {_mean_of(a_ok, 'hausdorff_m')} | "
                f"{faster}/{len(both)} | {closer}/{len(both)} | "
                f"{_mean_of(c_all, 'roll_deg')} / {_mean_of(c_all, 'pitch_deg')} vs "
                f"{_mean_of(a_all, 'roll_deg')} / {_mean_of(a_all, 'pitch_deg')} |"
            )
    return [*lines, ""]


_COLOURS = {"adapted": "tab:blue", "fixed": "tab:orange"}
_CAUTIOUS_COLOURS = ("tab:green", "tab:purple", "tab:red", "tab:brown")

ExecutedPath = tuple[np.ndarray, bool, str, str | None]  # (xy (N, 2) world m, goal reached, colour, label)


def plot_executed_paths(
    reference: ReferencePath, paths: Sequence[ExecutedPath], title: str, out: Path
) -> Path:
    """The reference path (dashed) and executed paths; circle: start, star: goal reached, cross: another
    end. Written to ``out`` (PNG), which is returned."""
    fig, ax = plt.subplots(figsize=(7, 5))
    ref = reference.waypoints.numpy()
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.5, label="reference")
    for xy, ok, colour, label in paths:
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.2, alpha=0.8, label=label)
        ax.plot(*xy[0], "o", color=colour, ms=4)
        ax.plot(*xy[-1], "*" if ok else "x", color=colour, ms=9 if ok else 7)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_paths(run: WorldRun, path: ReferencePath, vehicle_id: str, config: VehicleConfig, out: Path) -> None:
    """The reference path and the executed paths of every mode of one vehicle and world."""
    spare = itertools.cycle(_CAUTIOUS_COLOURS)
    colours = {mode: _COLOURS.get(mode) or next(spare) for mode in run.paths}
    paths: list[ExecutedPath] = [
        (xy, ok, colours[mode], mode if j == 0 else None)
        for mode in run.paths
        for j, (xy, ok) in enumerate(zip(run.paths[mode], run.outcomes[mode], strict=True))
    ]
    record = run.record
    title = f"{config.label()} ({vehicle_id}) in {record['world_id']} ({record['role']})"
    plot_executed_paths(path, paths, title, out)


def plot_study(runs: Sequence[tuple[str, VehicleConfig, dict[str, WorldRun]]], out: Path) -> None:
    """Binned one-step position error over run time: fixed prior, RLS alpha and hindsight ridge alpha;
    one panel per vehicle (rows) and world (columns)."""
    fig, axes = plt.subplots(len(runs), len(ROLES), figsize=(5 * len(ROLES), 3.6 * len(runs)), squeeze=False)
    styles = {"fixed": ("tab:orange", "-"), "adapted": ("tab:blue", "-"), "hindsight": ("k", ":")}
    for row, (vid, config, by_role) in zip(axes, runs, strict=True):
        for ax, role in zip(row, ROLES, strict=True):
            study = by_role[role].record.get("study", {})
            bins = study.get("bins", [])
            centres = [(b["t0_s"] + b["t1_s"]) / 2 for b in bins]
            for name, (colour, style) in styles.items():
                values = [np.nan if b[f"{name}_m"] is None else b[f"{name}_m"] for b in bins]
                ax.plot(centres, values, style, color=colour, marker="o", ms=3, label=SERIES[name])
            ax.set_title(f"{config.label()} ({vid}) in {by_role[role].record['world_id']}", fontsize=9)
            ax.set_xlabel("run time (s)")
            ax.set_ylabel("one-step position error (m)")
            ax.set_ylim(bottom=0)
        row[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
