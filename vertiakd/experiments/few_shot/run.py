"""The whole Table II run (:func:`run_few_shot`): the novel vehicles' data and Table I's split, VertiAKD's
prior from three trajectories, then every baseline fit on the training fleet once per seed and adapted
to each vehicle with each amount of data, all scored on the same held-out windows with Table I's metric.
A finished (baseline, seed) is kept under ``OUT/parts`` so that an interrupted run resumes there."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from sim.terrain import WorldSpec
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.dataset import Dataset, DatasetManifest, content_sha256, read_manifest
from vertiakd.experiments import write_report
from vertiakd.experiments.baselines import Baseline
from vertiakd.experiments.few_shot.ablations import vertiakd_alphas
from vertiakd.experiments.few_shot.fleet import fleet_tasks
from vertiakd.experiments.few_shot.report import plot_few_shot, render_report
from vertiakd.experiments.few_shot.settings import FewShotSettings
from vertiakd.experiments.one_step import window_errors
from vertiakd.experiments.prediction import PreparedVehicle, prepare_vehicle
from vertiakd.experiments.prediction.run import collect_novel
from vertiakd.experiments.prediction.settings import timed
from vertiakd.experiments.statistics import paired_difference
from vertiakd.experiments.workers import run_jobs
from vertiakd.experiments.worlds import default_worlds, require_this_simulator
from vertiakd.fe_training import TrajectorySegments, prediction_errors
from vertiakd.function_encoder import ProgressFn
from vertiakd.pipeline import progress_display
from vertiakd.prior import PriorEngine

BaselineFactory = Callable[[int], Baseline]  # seed -> an unfitted baseline


@dataclass
class _Vehicle:
    prep: PreparedVehicle
    windows: TrajectorySegments  # (E, horizon) Table I's held-out windows
    adaptation: dict[int, TrajectorySegments]  # trajectories -> the data a baseline adapts on


def adaptation_data(prep: PreparedVehicle, n: int, window: int, horizon: int) -> TrajectorySegments:
    """The novel vehicle's ``n`` adaptation trajectories: the prior's own trajectories of ``window`` (L)
    steps when there are enough of them (so three are the three VertiAKD's prior sees), else the first
    ``n`` From Scratch trajectories of ``horizon`` steps."""
    split = prep.split
    if n <= len(split.adapt_starts):
        return prep.rows.segments(split.adapt_starts[:n], window)
    if n > len(split.scratch_starts):
        raise ValueError(
            f"{prep.vehicle_id}: {n} adaptation trajectories asked, "
            f"the split holds {len(split.scratch_starts)}"
        )
    return prep.rows.segments(split.scratch_starts[:n], horizon)


def _novel_data(
    folder: Path,
    vid: str,
    config: VehicleConfig,
    worlds: Sequence[WorldSpec],
    settings: FewShotSettings,
    preset: str,
) -> None:
    """Collect the novel vehicle's exploration as Table I does, unless ``folder`` already holds it."""
    if (folder / "dataset.json").is_file():
        held = {v.vehicle_id: v.config for v in read_manifest(folder).vehicles}
        if held.get(vid) != config:
            raise ValueError(f"{folder} holds {held}, not {vid} {config.label()}: choose another --out")
        return
    collect_novel(vid, config, worlds, folder, preset, settings.prediction)


def run_few_shot(
    bundle_dir: str | Path,
    data_dir: str | Path,
    novel: Sequence[VehicleConfig],
    out_dir: str | Path,
    settings: FewShotSettings,
    factories: Mapping[str, BaselineFactory],
    worlds: Sequence[WorldSpec] | None = None,
    console: Console | None = None,
    novel_root: str | Path | None = None,
    recollected_fleet: bool = False,
) -> dict[str, Any]:
    """Table II for every ``novel`` configuration; ``data_dir`` is the fleet dataset the bundle was trained
    on (checked by its content hash), or with ``recollected_fleet`` one collected by the same recipe
    (simulator, training vehicles and worlds) whose bytes differ: MuJoCo collects different bytes on
    different CPUs, and the report then says the baselines trained on such a dataset. The novel
    vehicles' data go to ``novel_root`` (default
    ``out_dir/novel``) as ``novel-<i>``, and data already there are used (a Table I run's, with the same
    collection settings, give Table I's windows). Writes ``report.md``, ``results.json`` and
    ``few_shot.png`` to ``out_dir`` and returns the results document."""
    if not novel:
        raise ValueError("name at least one novel vehicle configuration")
    unknown = sorted(set(settings.baselines) - set(factories))
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; known: {sorted(factories)}")
    start = time.perf_counter()
    out = Path(out_dir)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    novel_dir = Path(novel_root) if novel_root is not None else out / "novel"
    bundle = Bundle.open(bundle_dir)
    simulator = require_this_simulator(bundle)
    data_key, trained_on = content_sha256(data_dir), bundle.manifest.provenance.get("dataset_sha256")
    if data_key != trained_on:
        if not recollected_fleet:
            raise ValueError(
                f"{data_dir} is not the dataset bundle {bundle.version[:12]} was trained on (its content "
                f"{data_key[:12]}, the bundle's {str(trained_on)[:12]}); a dataset recollected on another "
                "CPU differs in its bytes: --recollected-fleet trains the baselines on it"
            )
        require_same_recipe(read_manifest(data_dir), bundle)
    engine = PriorEngine.from_bundle(bundle)
    models = engine.models
    p = settings.prediction
    worlds = list(worlds) if worlds else default_worlds(bundle)
    phases: dict[str, float] = {}
    progress = progress_display(console)
    vehicles: dict[str, _Vehicle] = {}
    reference: dict[str, dict[str, Any]] = {}
    with progress:
        task = progress.add_task("Table II", total=len(novel) + len(settings.baselines) * settings.seeds)
        with timed(phases, "fleet_tasks"):
            tasks, fleet_terrain = fleet_tasks(
                Dataset.load(data_dir), models, settings.segment_length, settings.max_segments, p.seed
            )
        with timed(phases, "novel_vehicles"):
            for i, config in enumerate(novel):
                vid = f"novel-{i}"
                progress.update(task, description=f"Table II: {vid} {config.label()} data and prior")
                _novel_data(novel_dir / vid, vid, config, worlds, settings, models.preset.name)
                prep = prepare_vehicle(engine, vid, config, novel_dir / vid, p)
                windows = prep.rows.segments(prep.split.eval_starts, p.horizon)
                adaptation = {
                    n: adaptation_data(prep, n, models.preset.encoder.window, p.horizon)
                    for n in settings.trajectories
                }
                vehicles[vid] = _Vehicle(prep, windows, adaptation)
                reference[vid] = _vertiakd_rows(vehicles[vid], engine, settings)
                progress.advance(task)
        key = _run_key(bundle.version, data_key, novel, settings)
        parts: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in settings.baselines}
        scoring = {vid: _Scoring(v.windows, v.adaptation, v.prep.terrain_fn) for vid, v in vehicles.items()}
        jobs = []
        for name in settings.baselines:
            for s in range(settings.seeds):
                seed = p.seed + s
                kept = _kept_part(out / "parts" / f"{name}-seed{seed}.json", key)
                if kept is not None:
                    parts[name][seed] = kept
                    progress.advance(task)
                    continue
                jobs.append(
                    _BaselinePart(
                        key, name, seed, factories[name](seed), tasks, fleet_terrain, scoring, p.horizon
                    )
                )
        progress.update(task, description="Table II: the baselines")
        with timed(phases, "baselines"):
            # Each (baseline, seed) fits and adapts in its own worker process, p.workers at a time.
            for job, part in run_jobs(jobs, p.workers, progress):
                _keep_part(out / "parts" / f"{job.label}-seed{job.seed}.json", part)
                parts[job.label][job.seed] = part
                progress.advance(task)
    ordered = {name: [runs[seed] for seed in sorted(runs)] for name, runs in parts.items()}
    with_plots = time.perf_counter()
    results = {
        "bundle": {
            "dir": str(bundle_dir),
            "version": bundle.version,
            "preset": models.preset.name,
            "simulator": simulator,
        },
        "dataset_sha256": trained_on,
        "fleet_dataset": {"sha256": data_key, "recollected": data_key != trained_on},
        "settings": asdict(settings),
        "fleet": {
            vid: {"segments": len(seg), "transitions": len(seg) * seg.horizon} for vid, seg in tasks.items()
        },
        "metric": "64-step pose MSE as in Table I, mean over held-out windows; spread over fit seeds",
        "vehicles": [
            _vehicle_record(vid, v, reference[vid], ordered, settings) for vid, v in vehicles.items()
        ],
        "fits": {name: [part["fit"] for part in runs] for name, runs in ordered.items()},
        "phases_s": phases,
        "wall_s": {},
    }
    plot_few_shot(results, out / "few_shot.png")
    return write_report(out, results, render_report, start, with_plots)


def _vertiakd_rows(vehicle: _Vehicle, engine: PriorEngine, settings: FewShotSettings) -> dict[str, Any]:
    """VertiAKD's prior and its ablations (:func:`vertiakd_alphas`) scored on the windows: what the
    baselines are set against."""
    prep, p = vehicle.prep, settings.prediction
    rows = {}
    for key, (data, alpha, adapt_s) in vertiakd_alphas(prep, engine, vehicle.adaptation, p).items():
        t0 = time.perf_counter()
        errors = prediction_errors(engine.models.basis, alpha, vehicle.windows, prep.terrain_fn, p.horizon)
        rows[key] = {
            "data": data,
            "adapt_s": adapt_s,
            "per_window": errors.pose_per_window().tolist(),
            "score_s": round(time.perf_counter() - t0, 2),
        }
    return rows


def require_same_recipe(manifest: DatasetManifest, bundle: Bundle) -> None:
    """Refuse a fleet dataset not collected by the recipe of the bundle's own: the same simulator,
    training vehicles (id and configuration) and worlds."""
    prov = bundle.manifest.provenance
    vehicles = {v.vehicle_id: v.config.label() for v in manifest.vehicles}
    worlds = [w.world_id for w in manifest.worlds]
    for what, ours, theirs in (
        ("simulator", manifest.simulator, prov.get("simulator")),
        ("vehicles", vehicles, prov.get("vehicles")),
        ("worlds", worlds, prov.get("worlds")),
    ):
        if ours != theirs:
            raise ValueError(f"the fleet dataset's {what} {ours} are not the bundle's {theirs}")


def _run_key(version: str, data_key: str, novel: Sequence[VehicleConfig], settings: FewShotSettings) -> str:
    """What a kept part must have been computed for: the bundle, the fleet data, the vehicles and the
    settings."""
    # Which other baselines run beside it does not change a part.
    kept = {k: v for k, v in asdict(settings).items() if k != "baselines"}
    doc = {"bundle": version, "data": data_key, "novel": [c.label() for c in novel], "settings": kept}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class _Scoring:
    """What a baseline part needs of one novel vehicle (picklable, for a worker process)."""

    windows: TrajectorySegments  # (E, horizon) Table I's held-out windows
    adaptation: dict[int, TrajectorySegments]  # trajectories -> the data a baseline adapts on
    terrain_fn: Any  # the vehicle's worlds, read at predicted poses


@dataclass(frozen=True)
class _BaselinePart:
    """One baseline and seed: its fleet fit, then per vehicle and amount of data its adaptation and the
    windows' errors. A picklable job of :func:`~vertiakd.experiments.workers.run_jobs`."""

    key: str
    label: str  # the baseline's registry name
    seed: int
    baseline: Baseline  # unfitted
    tasks: Mapping[str, TrajectorySegments]
    fleet_terrain: Any
    vehicles: Mapping[str, _Scoring]
    horizon: int

    @property
    def name(self) -> str:
        return f"{self.label} seed {self.seed}"

    def run(self, progress: ProgressFn | None = None) -> dict[str, Any]:
        fit = self.baseline.fit(self.tasks, self.fleet_terrain, progress)
        scored: dict[str, dict[str, Any]] = {}
        for vid, vehicle in self.vehicles.items():
            for n, data in vehicle.adaptation.items():
                model, record = self.baseline.adapt(data, vehicle.terrain_fn)
                t0 = time.perf_counter()
                errors = window_errors(model, vehicle.windows, vehicle.terrain_fn, self.horizon)
                scored[f"{vid}/{n}"] = {
                    **record,
                    "per_window": errors.pose_per_window().tolist(),
                    "score_s": round(time.perf_counter() - t0, 2),
                }
        return {"key": self.key, "baseline": self.baseline.name, "fit": fit, "scored": scored}


def _kept_part(path: Path, key: str) -> dict[str, Any] | None:
    """The part in ``path`` if it was made for ``key``."""
    if path.is_file():
        kept = json.loads(path.read_text())
        if kept.get("key") == key:
            return kept
    return None


def _keep_part(path: Path, part: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(part))
    tmp.replace(path)


def _vehicle_record(
    vid: str,
    vehicle: _Vehicle,
    reference: Mapping[str, dict[str, Any]],
    parts: Mapping[str, list[dict[str, Any]]],
    settings: FewShotSettings,
) -> dict[str, Any]:
    """A vehicle's Table II rows: each model and amount of data, its MSE per seed, mean and spread, its
    adaptation time, and its paired difference to VertiAKD over the windows."""
    ours = np.asarray(reference["vertiakd"]["per_window"])
    seed = settings.prediction.seed
    rows = []
    for model, ref in reference.items():
        errs = np.asarray(ref["per_window"])
        rows.append(
            {
                "model": model,
                "data": ref["data"],
                "seeds": [None],
                "mse": [float(errs.mean())],
                "std": [float(errs.std())],
                "adapt_s": [ref["adapt_s"]],
                **(
                    {}
                    if model == "vertiakd"
                    else {"paired_vs_vertiakd": [paired_difference(errs, ours, seed)]}
                ),
            }
        )
    for name, runs in parts.items():
        for n in settings.trajectories:
            cells = [run["scored"][f"{vid}/{n}"] for run in runs]
            seeded = [np.asarray(c["per_window"]) for c in cells]
            rows.append(
                {
                    "model": name,
                    "data": f"{n} trajectories",
                    "seeds": [seed + s for s in range(len(runs))],
                    "mse": [float(e.mean()) for e in seeded],
                    "std": [float(e.std()) for e in seeded],
                    "adapt_s": [c["seconds"] for c in cells],
                    "adapt_steps": [c["steps"] for c in cells],
                    "paired_vs_vertiakd": [paired_difference(e, ours, seed) for e in seeded],
                }
            )
    for row in rows:
        row["mean_mse"] = float(np.mean(row["mse"]))
        row["spread"] = [float(np.min(row["mse"])), float(np.max(row["mse"]))]
        row["vertiakd_reduction"] = 1 - float(ours.mean()) / row["mean_mse"]
    prep = vehicle.prep
    return {
        "vehicle_id": vid,
        "config": prep.config.label(),
        "windows": len(vehicle.windows),
        "adaptation_transitions": {str(n): len(d) * d.horizon for n, d in vehicle.adaptation.items()},
        "rows": rows,
    }
