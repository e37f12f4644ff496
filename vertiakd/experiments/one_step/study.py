"""The study on one Table I novel vehicle: its data, the training and scoring of the MLP and, with a Table I
run, the check that the windows are Table I's and that run's rows set beside the MLP."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.dataset import read_manifest
from vertiakd.experiments.one_step.scoring import one_step_r2, window_errors, zero_increment
from vertiakd.experiments.one_step.settings import OneStepSettings
from vertiakd.experiments.one_step.training import train_one_step, validation_split
from vertiakd.experiments.prediction import (
    PredictionSettings,
    PreparedVehicle,
    prepare_vehicle,
    shorter_horizons,
)
from vertiakd.experiments.statistics import paired_difference
from vertiakd.experiments.worlds import require_this_simulator
from vertiakd.fe_training import PredictionErrors
from vertiakd.prior import PriorEngine

# The prediction settings the held-out windows (and the From Scratch trajectories) depend on.
SPLIT_KEYS: tuple[str, ...] = (
    "seed",
    "horizon",
    "adapt_trajectories",
    "adapt_minutes",
    "scratch_trajectories",
    "heldout_windows",
)
# Table I's rows set beside the MLP: model key -> what the report calls it (descriptor: filled in).
TABLE1_KEYS = {
    "vertiakd/c/trajectories": "VertiAKD (config given, adaptation trajectories)",
    "best_retained": "Best retained descriptor",
    "scratch": "From Scratch",
    "oracle_alpha": "Fleet basis, alpha fitted on the held-out windows",
    "zero_motion": "Zero motion (alpha = 0)",
}


def data_vehicle(data_dir: str | Path) -> tuple[str, VehicleConfig | None]:
    """The one vehicle of a novel-vehicle data folder (Table I writes them to ``<out>/novel/<id>``): its
    id and configuration as the collection recorded them."""
    manifest = read_manifest(data_dir)
    ids = sorted({v.vehicle_id for v in manifest.vehicles} | {e.vehicle_id for e in manifest.logs})
    if len(ids) != 1:
        raise ValueError(
            f"{data_dir} holds {len(ids)} vehicles ({', '.join(ids) or 'none'}); a Table I novel-vehicle "
            "folder holds one"
        )
    configs = [v.config for v in manifest.vehicles if v.vehicle_id == ids[0]]
    return ids[0], configs[0] if configs else None


def load_table1(path: str | Path) -> dict[str, Any]:
    """A Table I ``results.json`` (``vertiakd eval prediction``'s OUT/results.json)."""
    try:
        results = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
    if not isinstance(results, dict) or not {"settings", "vehicles", "bundle"} <= set(results):
        raise ValueError(f"{path} is not a Table I results.json (no settings, vehicles and bundle)")
    return results


def _table1_vehicle(results: dict[str, Any], vehicle_id: str, source: str) -> dict[str, Any]:
    found = [v for v in results["vehicles"] if v.get("vehicle_id") == vehicle_id]
    if not found:
        have = ", ".join(str(v.get("vehicle_id")) for v in results["vehicles"])
        raise ValueError(f"{source} has no vehicle {vehicle_id!r} (it holds {have})")
    return found[0]


def _early(pose_sq: np.ndarray, h: int) -> float:
    return float(pose_sq[:, :h].mean())


def _model_record(
    label: str, errors: PredictionErrors, early: Sequence[int], r2: list[float] | None
) -> dict[str, Any]:
    per_window = errors.pose_per_window()
    return {
        "label": label,
        "errors": errors.summary(),
        "pose_mse_per_window": per_window.tolist(),
        "pose_mse_first": {str(h): _early(errors.pose_sq, h) for h in early},
        "one_step_r2": r2,
    }


def same_windows(
    table1: dict[str, Any],
    vehicle: dict[str, Any],
    prep: PreparedVehicle,
    settings: PredictionSettings,
    zero: np.ndarray,
) -> dict[str, Any]:
    """Whether the held-out windows scored here are Table I's: the split's settings (seed, horizon,
    counts), the same evaluation episodes, as many windows, and Table I's zero-motion pose MSE (which
    depends on the windows alone) reproduced window by window (``zero`` (W,), scored here)."""
    t1, keys = table1["settings"], SPLIT_KEYS
    settings_equal = {k: t1.get(k) == getattr(settings, k) for k in keys}
    episodes = [asdict(e) for e in prep.split.roles["evaluation"]]
    theirs = np.asarray(vehicle["models"].get("zero_motion", {}).get("pose_mse_per_window", []), dtype=float)
    count = int(vehicle["split"]["heldout_windows"])
    zero_rel = (
        float(np.max(np.abs(theirs - zero) / np.maximum(np.abs(theirs), 1e-12)))
        if theirs.shape == zero.shape
        else None
    )
    checks = {
        "settings_equal": all(settings_equal.values()),
        "window_count_equal": count == len(zero),
        "evaluation_episodes_equal": vehicle["split"]["episodes"]["evaluation"] == episodes,
        "zero_motion_reproduced": zero_rel is not None and zero_rel < 1e-4,
    }
    return {
        "same": all(checks.values()),
        **checks,
        "settings_compared": {k: {"table1": t1.get(k), "here": getattr(settings, k)} for k in keys},
        "windows": {"table1": count, "here": len(zero)},
        "zero_motion_max_relative_difference": zero_rel,
    }


def _comparison(
    table1: dict[str, Any],
    vehicle: dict[str, Any],
    mlp: dict[str, Any],
    check: dict[str, Any],
    early: Sequence[int],
    seed: int,
) -> dict[str, Any]:
    """Table I's rows of this vehicle beside the MLP, with paired differences (MLP - row) over the windows
    when they are the same."""
    models, acceptance = vehicle["models"], vehicle["acceptance"]["c"]
    best = int(acceptance["best_retained_descriptor"])
    mine = np.asarray(mlp["pose_mse_per_window"])
    rows: dict[str, Any] = {}
    for name, label in TABLE1_KEYS.items():
        key, label = (f"descriptor{best}", f"{label} ({best})") if name == "best_retained" else (name, label)
        if key not in models:
            continue
        m = models[key]
        steps = np.asarray(m["errors"]["pose"]["step_mse"])
        row = {
            "key": key,
            "label": label,
            "pose_mse": m["errors"]["pose"]["mse"],
            "pose_std": m["errors"]["pose"]["std"],
            "pose_median": m["errors"]["pose"]["median"],
            "pose_mse_first": {str(h): float(steps[:h].mean()) for h in early},
            "forward_travel_ratio": m["errors"]["forward_travel_ratio"],
            "one_step_r2": m.get("one_step_r2"),
        }
        theirs = np.asarray(m.get("pose_mse_per_window", []), dtype=float)
        if check["same"] and theirs.shape == mine.shape and len(mine) >= 2:
            row["mlp_minus_this"] = paired_difference(mine, theirs, seed)
        rows[name] = row
    seeds = acceptance.get("scratch_seed_mse", {})
    return {
        "bundle": table1["bundle"]["version"],
        "same_windows": check,
        "rows": rows,
        "scratch_mean_over_seeds": float(acceptance["scratch_mse"]) if len(seeds) > 1 else None,
        "scratch_seeds": len(seeds),
    }


def one_step_study(
    bundle_dir: str | Path,
    data_dir: str | Path,
    config: VehicleConfig | None = None,
    settings: PredictionSettings | None = None,
    train: OneStepSettings | None = None,
    table1: str | Path | dict[str, Any] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> dict[str, Any]:
    """The MLP of :mod:`vertiakd.experiments.one_step` on one Table I novel vehicle (``data_dir``).

    ``config`` defaults to the one the data's collection recorded; ``settings`` (the split and horizon)
    to the Table I run's (``table1``: its ``results.json`` or the parsed document) when given, else to
    the bundle's preset. Returns the JSON-able study document (see :func:`render_report`).
    """
    start = time.perf_counter()
    train = train or OneStepSettings()
    vehicle_id, recorded = data_vehicle(data_dir)
    config = config or recorded
    if config is None:
        raise ValueError(f"{data_dir} records no vehicle configuration; pass one")
    bundle = Bundle.open(bundle_dir)
    require_this_simulator(bundle)
    engine = PriorEngine.from_bundle(bundle)
    results: dict[str, Any] | None = None
    vehicle: dict[str, Any] | None = None
    source = ""
    if table1 is not None:
        source = "the Table I results" if isinstance(table1, dict) else str(table1)
        results = table1 if isinstance(table1, dict) else load_table1(table1)
        if results["bundle"]["version"] != bundle.version:
            raise ValueError(
                f"{source} was computed with bundle {str(results['bundle']['version'])[:12]}, --bundle is "
                f"{bundle.version[:12]}: the terrain features and the fleet's rows would not be the same"
            )
        vehicle = _table1_vehicle(results, vehicle_id, source)
        if VehicleConfig.parse(vehicle["label"].strip("[]")).distance(config) > 1e-9:
            raise ValueError(
                f"{source} scored {vehicle_id} as {vehicle['label']}, the data say {config.label()}"
            )
        table_settings = PredictionSettings(**results["settings"])
        if settings is not None:
            differ = [k for k in SPLIT_KEYS if getattr(settings, k) != getattr(table_settings, k)]
            if differ:
                raise ValueError(f"settings {', '.join(differ)} differ from those of {source}")
        settings = table_settings
    settings = settings or PredictionSettings.from_preset(engine.models.preset)

    prep = prepare_vehicle(engine, vehicle_id, config, Path(data_dir), settings)
    for log in prep.logs:
        c = log.meta.vehicle_config
        if c is not None and recorded is not None and c.distance(recorded) > 1e-9:
            raise ValueError(f"{data_dir}: a log records {c.label()}, the manifest {recorded.label()}")
    prepare_s = time.perf_counter() - start
    rows, split, terrain_fn, horizon = prep.rows, prep.split, prep.terrain_fn, settings.horizon
    windows = rows.segments(split.eval_starts, horizon)
    trajectories = rows.segments(split.scratch_starts, horizon)
    fit_idx, val_idx = validation_split(len(trajectories), train.val_fraction, train.seed)
    fit = trajectories.select(torch.from_numpy(fit_idx))
    val = trajectories.select(torch.from_numpy(val_idx))
    dt = engine.models.basis.dt
    trained = train_one_step(fit, val, train, terrain_fn, progress, dt)

    score_start = time.perf_counter()
    early = shorter_horizons(horizon)
    model = trained.model
    mlp = _model_record(
        "One-step MLP",
        window_errors(model, windows, terrain_fn, horizon, dt=dt),
        early,
        one_step_r2(model, windows),
    )
    zero_errors = window_errors(zero_increment, windows, terrain_fn, horizon, dt=dt)
    zero = _model_record("Zero motion", zero_errors, early, None)
    val_r2 = one_step_r2(model, val)
    doc: dict[str, Any] = {
        "bundle": {"dir": str(bundle_dir), "version": bundle.version, "preset": engine.models.preset.name},
        "data": {"dir": str(data_dir), "vehicle_id": vehicle_id, "config": config.label()},
        "settings": asdict(settings),
        "one_step": asdict(train),
        "model": {
            "kind": "MLP",
            "inputs": f"x_in ({model.state_dim}: x_t with history {model.history}), u (2), fused "
            f"terrain ({train.terrain_dim} linear features of the elevation and semantic maps "
            f"{list(model.feature_shape)})",
            "hidden": [train.hidden, train.hidden],
            "activation": "SiLU",
            "output": "increment x_{t+1} - s0 (6), z-scored",
            "parameters": sum(p.numel() for p in model.parameters()),
        },
        "split": {
            "scratch_trajectories": len(trajectories),
            "fit_trajectories": len(fit),
            "validation_trajectories": len(val),
            "fit_transitions": len(fit) * horizon,
            "heldout_windows": len(windows),
            "shortfalls": split.shortfalls,
        },
        "training": {
            "initial_val_loss": trained.initial_val_loss,
            "best_val_loss": trained.best_val_loss,
            "best_step": trained.best_step,
            "stopped_at": trained.stopped_at,
            "finetune": trained.finetune,
            "validation_one_step_r2": val_r2,
            "history": trained.history,
            "seconds": round(trained.seconds, 2),
        },
        "horizon": horizon,
        "early_horizons": list(early),
        "models": {"mlp": mlp, "zero_motion": zero},
    }
    if results is not None and vehicle is not None:
        check = same_windows(results, vehicle, prep, settings, np.asarray(zero["pose_mse_per_window"]))
        doc["table1"] = {"source": source, **_comparison(results, vehicle, mlp, check, early, settings.seed)}
    doc["wall_s"] = {
        "prepare": round(prepare_s, 2),
        "training": round(trained.seconds, 2),
        "scoring": round(time.perf_counter() - score_start, 2),
        "total": round(time.perf_counter() - start, 2),
    }
    return doc
