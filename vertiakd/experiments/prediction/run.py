"""The whole Table I run (:func:`run_prediction`): collect every novel vehicle, prepare it, train the
From Scratch bases side by side, score each vehicle as soon as its own are done, then write the report,
results and plots. :func:`evaluate_vehicle` does the same for one collected vehicle in this process."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import Progress

from sim.collect import collect
from sim.terrain import WorldSpec
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.experiments import write_report
from vertiakd.experiments.common import (
    NovelVehicle,
    nearest_training_vehicle,
    novel_vehicle,
    training_vehicles,
)
from vertiakd.experiments.prediction.acceptance import overall_acceptance, shorter_horizons
from vertiakd.experiments.prediction.plots import plot_error_vs_horizon, plot_latent, plot_paths
from vertiakd.experiments.prediction.prepare import PreparedVehicle, prepare_vehicle
from vertiakd.experiments.prediction.report import render_report
from vertiakd.experiments.prediction.score import VehicleRun, score_vehicle
from vertiakd.experiments.prediction.settings import PredictionSettings, timed
from vertiakd.experiments.workers import run_jobs
from vertiakd.experiments.worlds import default_worlds, require_this_simulator, trained_on
from vertiakd.fe_training import TrainResult
from vertiakd.pipeline import progress_display
from vertiakd.prior import PriorEngine


def evaluate_vehicle(
    engine: PriorEngine,
    vehicle_id: str,
    vehicle: VehicleConfig | NovelVehicle,
    data_dir: Path,
    settings: PredictionSettings,
    progress: Progress | None = None,
) -> VehicleRun:
    """Split, priors, From Scratch (trained here) and every model's prediction errors for one collected
    novel vehicle."""
    prep = prepare_vehicle(engine, vehicle_id, vehicle, data_dir, settings)
    runs = {job.key: result for job, result in run_jobs(prep.jobs, 1, progress)}
    return score_vehicle(engine, prep, runs, settings, progress)


def collect_novel(
    vehicle_id: str,
    vehicle: VehicleConfig | NovelVehicle,
    worlds: Sequence[WorldSpec],
    folder: Path,
    preset_name: str,
    settings: PredictionSettings,
) -> None:
    """A novel vehicle's exploration as Table I collects it: ``settings.minutes`` spread over ``worlds``,
    seeded by ``settings.seed``, on the vehicle's platform. Table II collects through it too, so that its
    split is Table I's."""
    vehicle = novel_vehicle(vehicle)
    collect(
        [(vehicle_id, vehicle.config)],
        worlds,
        folder,
        preset_name=preset_name,
        minutes=settings.minutes / len(worlds),
        seed=settings.seed,
        workers=settings.workers,
        show_progress=False,
        episode_seconds=settings.episode_seconds,
        platforms={vehicle_id: vehicle.platform},
    )


def run_prediction(
    bundle_dir: str | Path,
    novel: Sequence[VehicleConfig | NovelVehicle],
    out_dir: str | Path,
    settings: PredictionSettings,
    worlds: Sequence[WorldSpec] | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Table I for every ``novel`` vehicle (a configuration of the fleet's four-wheeler, or a
    :class:`NovelVehicle`, e.g. a platform without a configuration: Table IV's trailer): collect (under
    ``out_dir/novel``), evaluate, then write ``report.md``, ``results.json`` and the PNG plots to
    ``out_dir``. Returns the results document. ``worlds`` default to
    :func:`vertiakd.experiments.worlds.default_worlds`.
    """
    if not novel:
        raise ValueError("name at least one novel vehicle")
    vehicles = [novel_vehicle(v) for v in novel]
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundle = Bundle.open(bundle_dir)
    simulator = require_this_simulator(bundle)
    engine = PriorEngine.from_bundle(bundle)
    cfg = engine.models.preset
    worlds = list(worlds) if worlds else default_worlds(bundle)
    fleet = training_vehicles(bundle)
    # A vehicle without a configuration has no nearest training vehicle to name.
    nearest = {
        f"novel-{i}": nearest_training_vehicle(v.config, fleet) if v.config_known else {}
        for i, v in enumerate(vehicles)
    }
    training = trained_on(bundle)

    phases: dict[str, float] = {}
    prepared: list[PreparedVehicle] = []
    progress = progress_display(console)
    with progress:
        overall = progress.add_task("novel vehicles", total=len(vehicles))
        with timed(phases, "collect_and_prepare"):
            for i, vehicle in enumerate(vehicles):
                vid = f"novel-{i}"
                progress.update(overall, description=f"novel vehicles: collecting {vid} {vehicle.label()}")
                t0 = time.perf_counter()
                collect_novel(vid, vehicle, worlds, out / "novel" / vid, cfg.name, settings)
                collect_s = round(time.perf_counter() - t0, 2)
                prep = prepare_vehicle(engine, vid, vehicle, out / "novel" / vid, settings)
                prep.seconds = {"collect": collect_s, **prep.seconds}
                prepared.append(prep)
        # Every vehicle's From Scratch trainings in parallel processes; a vehicle is scored here as soon as
        # its own are done, while the others still train.
        progress.update(overall, description="novel vehicles: From Scratch training")
        trained: dict[str, dict[str, TrainResult]] = {p.vehicle_id: {} for p in prepared}
        by_id = {p.vehicle_id: p for p in prepared}
        scored: dict[str, VehicleRun] = {}
        jobs = [job for p in prepared for job in p.jobs]
        with timed(phases, "scratch_training_and_scoring"):
            for job, result in run_jobs(jobs, settings.workers, progress):
                trained[job.vehicle_id][job.key] = result
                prep = by_id[job.vehicle_id]
                if len(trained[prep.vehicle_id]) < len(prep.jobs):
                    continue
                progress.update(overall, description=f"novel vehicles: evaluating {prep.vehicle_id}")
                nearest_id = nearest[prep.vehicle_id].get("vehicle")
                run = score_vehicle(engine, prep, trained[prep.vehicle_id], settings, progress, nearest_id)
                run.record["nearest_training_vehicle"] = nearest[prep.vehicle_id]
                scored[prep.vehicle_id] = run
                progress.advance(overall)
    runs = [scored[p.vehicle_id] for p in prepared]

    with_plots = time.perf_counter()
    plot_error_vs_horizon(runs, out / "error_vs_horizon.png")
    plot_paths(runs, out / "paths.png")
    plot_latent(engine, runs, out / "latent.png")
    results = {
        "bundle": {
            "dir": str(bundle_dir),
            "version": bundle.version,
            "preset": cfg.name,
            "simulator": simulator,
        },
        "settings": asdict(settings),
        "worlds": [{"world_id": w.world_id, "in_training": w.world_id in training} for w in worlds],
        "metric": {
            "headline": "predicted vs true pose after each step, relative to the window's start pose, "
            "[x, y, z] m^2 and [roll, pitch, yaw] rad^2, mean over the 6 components and "
            f"{settings.horizon} steps per window; mean and std over held-out windows",
            "step": "[dx, dy, dz] m^2, [roll', pitch', dyaw] rad^2 of every step in its own "
            "body frame, same averaging",
            "acceptance": "on the prior from the adaptation trajectories, per mode (c: config given, "
            "u: not): VertiAKD < best retained descriptor, From Scratch < VertiAKD (pose MSE)",
        },
        "vehicles": [r.record for r in runs],
        "library": library_diagnostics(engine, bundle),
        "acceptance": overall_acceptance([r.record["acceptance"] for r in runs])
        | {
            "by_horizon": {
                str(h): overall_acceptance([r.record["acceptance_by_horizon"][str(h)] for r in runs])
                for h in shorter_horizons(settings.horizon)
            }
        },
        "wall_s": {},
        "phases_s": phases,
    }
    return write_report(out, results, render_report, start, with_plots)


def library_diagnostics(engine: PriorEngine, bundle: Bundle) -> dict[str, Any]:
    """What any prior has to work with: the encoder's held-out separation, the descriptors' make-up and how
    far apart their coefficient vectors are."""
    alphas = engine.models.alphas.double()
    distance = torch.cdist(alphas, alphas) / alphas.norm(dim=1).mean()
    separation = [s for _, s in bundle.manifest.metrics.get("encoder", {}).get("separation", [])]
    return {
        "encoder_best_separation": max(separation) if separation else None,
        "descriptors": engine.models.descriptors.composition(),
        "alpha_relative_distance": distance.tolist(),
        "alpha_max_relative_distance": float(distance.max()),
    }
