"""The whole Table III run: resolve and check the worlds and the path, navigate every vehicle in both
worlds, then write the plots, ``results.json`` and ``report.md``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from rich.console import Console

from client.costs import ReferencePath
from sim.env import START_MARGIN_M
from sim.terrain import World, WorldSpec, generate
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.experiments import write_report
from vertiakd.experiments.common import NovelVehicle, novel_vehicle
from vertiakd.experiments.navigation.plots import plot_paths, plot_study
from vertiakd.experiments.navigation.report import render_report
from vertiakd.experiments.navigation.settings import (
    NavigationSettings,
    TrialPlan,
    success_definition,
    trial_plans,
)
from vertiakd.experiments.navigation.world import WorldJob, WorldRun
from vertiakd.experiments.workers import run_jobs
from vertiakd.experiments.worlds import require_this_simulator, trained_on, training_worlds, unseen_world
from vertiakd.pipeline import progress_display
from vertiakd.prior import PriorEngine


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
    vehicles: Sequence[VehicleConfig | NovelVehicle],
    out_dir: str | Path,
    settings: NavigationSettings,
    seen: WorldSpec | None = None,
    unseen: WorldSpec | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Table III (and the study) for every vehicle (a configuration of the fleet's four-wheeler, or a
    :class:`~vertiakd.experiments.common.NovelVehicle`: Table V's trailer, its prior unconditional);
    writes ``report.md``, ``results.json``, one ``paths_<vehicle>_<role>.png`` per vehicle and world,
    ``study.png`` and the logs to ``out_dir``. Returns the results document."""
    if not vehicles:
        raise ValueError("vehicle: name at least one vehicle")
    novel = [novel_vehicle(v) for v in vehicles]
    for vehicle in novel:
        try:
            vehicle.config.require_simulable()
        except ValueError as exc:
            raise ValueError(f"vehicle {vehicle.label()}: the simulator cannot build it: {exc}") from exc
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

    jobs = [
        WorldJob(str(bundle_dir), f"nav-{i}", vehicle, role, spec, settings, out)
        for i, vehicle in enumerate(novel)
        for role, spec in worlds.items()
    ]
    finished: dict[tuple[str, str], WorldRun] = {}
    progress = progress_display(console)
    with progress:
        task = progress.add_task("vehicle and world runs", total=len(jobs))
        # Each vehicle in each world explores and runs its trials in its own process, settings.processes
        # at a time.
        for job, run in run_jobs(jobs, settings.processes, progress):
            finished[(job.vehicle_id, job.role)] = run
            progress.advance(task)
    runs: list[tuple[str, NovelVehicle, dict[str, WorldRun]]] = [
        (f"nav-{i}", vehicle, {role: finished[(f"nav-{i}", role)] for role in worlds})
        for i, vehicle in enumerate(novel)
    ]

    with_plots = time.perf_counter()
    for vid, vehicle, by_role in runs:
        for role, run in by_role.items():
            plot_paths(run, path, vid, vehicle, out / f"paths_{vid}_{role}.png")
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
                "config": vehicle.config.as_array().tolist() if vehicle.config_known else None,
                "label": vehicle.label(),
                "out_of_training_range": vehicle.config.out_of_range() if vehicle.config_known else [],
                **vehicle.describe(),
                "worlds": {role: run.record for role, run in by_role.items()},
            }
            for vid, vehicle, by_role in runs
        ],
        "wall_s": {},
    }
    return write_report(out, results, render_report, start, with_plots)
