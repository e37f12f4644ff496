"""Scoring a prepared novel vehicle whose From Scratch bases are trained (:func:`score_vehicle`): the
coefficients, every model's prediction errors, the planar paths and latent coordinates the plots draw,
and the vehicle's acceptance, as a :class:`VehicleRun`."""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from rich.progress import Progress

from vertiakd.experiments.common import MODES, OneStep
from vertiakd.experiments.prediction.acceptance import shorter_horizons, vehicle_acceptance
from vertiakd.experiments.prediction.prepare import PreparedVehicle
from vertiakd.experiments.prediction.settings import PredictionSettings, model_key, timed
from vertiakd.fe_training import TrainResult, TrajectorySegments, fit_coefficients, prediction_errors
from vertiakd.frames import compose, relative_motion
from vertiakd.function_encoder import TerrainConditionedBasis, alpha_prior, rollout
from vertiakd.library import TrainedModels
from vertiakd.prior import PriorEngine, PriorResult
from vertiakd.training_data import MapTerrain, refine_on_windows


@dataclass
class VehicleRun:
    """A novel vehicle's results: ``record`` (JSON) and the arrays behind the plots."""

    record: dict[str, Any]
    step_curves: dict[str, np.ndarray]  # model key -> (T,) pose MSE per horizon step
    paths: dict[str, np.ndarray]  # "truth" and model keys -> (P, T + 1, 2) x, y in the start frame (m)
    latent: dict[str, np.ndarray]  # "<set>_<mode>" -> (n, p) the vehicle's PCA coordinates


def score_vehicle(
    engine: PriorEngine,
    prep: PreparedVehicle,
    scratch_runs: dict[str, TrainResult],
    settings: PredictionSettings,
    progress: Progress | None = None,
    nearest_vehicle: str | None = None,
) -> VehicleRun:
    """Coefficients and every model's prediction errors for a prepared vehicle whose From Scratch bases
    (model key -> training result, one per job) are trained; with ``nearest_vehicle`` (a training vehicle
    id), also the library's alpha for that vehicle."""
    missing = sorted({j.key for j in prep.jobs} - set(scratch_runs))
    if missing:
        raise ValueError(f"{prep.vehicle_id}: From Scratch {missing} not trained")
    models: TrainedModels = engine.models
    cfg = models.preset
    vehicle_id, config, data_dir = prep.vehicle_id, prep.config, prep.data_dir
    logs, rows, terrain_fn, split, sizes, priors = (
        prep.logs,
        prep.rows,
        prep.terrain_fn,
        prep.split,
        prep.sizes,
        prep.priors,
    )
    seg_starts, scratch_segments, seconds = prep.seg_starts, prep.scratch_segments, prep.seconds
    # Each training's own wall time; where several ran side by side, they overlapped.
    seconds["scratch_training"] = round(sum(run.seconds for run in scratch_runs.values()), 2)
    seeds = {job.key: job.seed for job in prep.jobs}
    fe = prep.jobs[0].cfg
    lam, coef_cfg = fe.ridge_lambda, cfg.coefficients
    windows = rows.segments(split.eval_starts, settings.horizon)
    refinements: dict[str, dict[str, Any]] = {}

    def library_alpha(
        name: str, basis: TerrainConditionedBasis, eqn2: torch.Tensor, starts: np.ndarray
    ) -> torch.Tensor:
        """An Eqn. 2 alpha (K_b,) refined on the windows at ``starts``, as the coefficient library is made.
        Each model draws its refinement windows from its own stream, seeded by the run's seed and its name:
        that draw alone moves a 64-step error by 3-4%, so it must not depend on which models came before
        (the number of From Scratch seeds)."""
        rng = np.random.default_rng([settings.seed, zlib.crc32(name.encode())])
        alpha, refinements[name] = refine_on_windows(
            basis,
            eqn2,
            rows,
            starts,
            settings.horizon,
            terrain_fn,
            coef_cfg,
            rng,
        )
        return alpha

    with timed(seconds, "coefficients"):
        scratch_alphas = {
            key: library_alpha(
                key, run.basis, fit_coefficients(run.basis, scratch_segments, lam), split.scratch_starts
            )
            for key, run in scratch_runs.items()
        }
        own_eqn2 = fit_coefficients(models.basis, scratch_segments, lam)
        own_alpha = library_alpha("own_alpha", models.basis, own_eqn2, split.scratch_starts)
        oracle_eqn2 = fit_coefficients(models.basis, windows, lam)
        oracle_alpha = library_alpha("oracle_alpha", models.basis, oracle_eqn2, split.eval_starts)

    candidates: dict[str, tuple[str, TerrainConditionedBasis, torch.Tensor]] = {}
    for key, res in priors.items():
        subset, mode = key.split("/")
        label = f"VertiAKD ({MODES[mode]}, {_subset_label(subset, settings)})"
        candidates[model_key("vertiakd", mode, subset)] = (
            label,
            models.basis,
            torch.from_numpy(res.alpha_prior),
        )
    for k in range(models.descriptors.k):
        candidates[model_key(f"descriptor{k}")] = (f"Descriptor {k}", models.basis, models.alphas[k])
    for key, run in scratch_runs.items():
        label = "From Scratch" if len(seeds) == 1 else f"From Scratch (seed {seeds[key]})"
        candidates[key] = (label, run.basis, scratch_alphas[key])
    # References that bound what any prior on the fleet basis can do: the fleet's mean alpha, alpha fitted
    # as the library's are on the From Scratch data and on the held-out windows themselves, and alpha = 0.
    candidates["fleet_mean"] = ("Fleet mean alpha", models.basis, models.fleet_alpha)
    candidates["own_alpha"] = ("Fleet basis, alpha from the From Scratch data", models.basis, own_alpha)
    candidates["oracle_alpha"] = (
        "Fleet basis, alpha fitted on the held-out windows",
        models.basis,
        oracle_alpha,
    )
    # The paper's alpha (Eqn. 2 alone) on the same windows: what the refinement adds, on the near and
    # the far horizon and on the predicted travel.
    candidates["oracle_eqn2"] = (
        "Fleet basis, Eqn. 2 alpha on the held-out windows (not refined)",
        models.basis,
        oracle_eqn2,
    )
    # Trivial identifications the SWD weighting must beat: the configuration's nearest training vehicle
    # (its descriptors weighted by how many of its windows each holds), and Eqn. 2 on the same 3
    # adaptation trajectories the prior sees, its ridge centred on zero and on alpha_prior.
    composition = models.descriptors.composition()
    if nearest_vehicle is not None:
        counts = np.array([float(d["vehicles"].get(nearest_vehicle, 0)) for d in composition])
        if counts.sum() > 0:
            candidates["nearest_vehicle"] = (
                f"Nearest training vehicle's descriptors ({nearest_vehicle})",
                models.basis,
                alpha_prior(counts, models.alphas),
            )
    adapt_segments = rows.segments(split.adapt_starts[: sizes["trajectories"]], cfg.encoder.window)
    prior_main = torch.from_numpy(priors[f"trajectories/{prep.main_mode}"].alpha_prior).to(models.fleet_alpha)
    candidates["adapt_eqn2"] = (
        "Eqn. 2 on the adaptation trajectories",
        models.basis,
        fit_coefficients(models.basis, adapt_segments, lam),
    )
    candidates["adapt_eqn2_centred"] = (
        "Eqn. 2 on the adaptation trajectories, ridge centred on alpha_prior",
        models.basis,
        fit_coefficients(models.basis, adapt_segments, lam, centre=prior_main),
    )
    candidates["zero_motion"] = (
        "Zero motion (alpha = 0)",
        models.basis,
        torch.zeros_like(models.fleet_alpha),
    )

    eval_task = progress.add_task(f"{vehicle_id} evaluate", total=len(candidates)) if progress else None
    results: dict[str, dict[str, Any]] = {}
    curves: dict[str, np.ndarray] = {}
    per_window: dict[str, np.ndarray] = {}  # (W,) pose MSE of each held-out window, for paired statistics
    shorter = shorter_horizons(settings.horizon)
    # (W,) pose MSE over each window's first h steps: where the simulator is still predictable
    early: dict[int, dict[str, np.ndarray]] = {h: {} for h in shorter}
    bases = [models.basis, *(run.basis for run in scratch_runs.values())]
    one_step = {id(b): OneStep.of(b, windows) for b in bases}
    with timed(seconds, "evaluation"):
        for key, (label, basis, alpha) in candidates.items():
            errors = prediction_errors(basis, alpha, windows, terrain_fn, settings.horizon)
            per_window[key] = errors.pose_per_window()
            for h in shorter:
                early[h][key] = errors.pose_sq[:, :h].mean(axis=(1, 2))
            results[key] = {
                "label": label,
                "alpha": alpha.double().tolist(),
                "errors": errors.summary(),
                "pose_mse_per_window": per_window[key].tolist(),  # (W,), for paired analyses afterwards
                "pose_mse_by_world": {
                    world: float(per_window[key][np.asarray(windows.world_ids) == world].mean())
                    for world in sorted(set(windows.world_ids))
                },
                "one_step_r2": one_step[id(basis)].r2(alpha),
            }
            curves[key] = errors.pose_sq.mean(axis=(0, 2))
            if progress is not None and eval_task is not None:
                progress.advance(eval_task)

    paths = _paths(
        candidates, windows.select(slice(0, settings.path_windows)), terrain_fn, priors, prep.main_mode
    )
    latent = {key.replace("/", "_"): res.coords for key, res in priors.items() if res.coords is not None}

    record = {
        "vehicle_id": vehicle_id,
        "config": config.as_array().tolist() if prep.vehicle.config_known else None,
        "label": prep.vehicle.label(),
        "out_of_training_range": config.out_of_range() if prep.vehicle.config_known else None,
        **prep.vehicle.describe(),
        "data": {
            "dir": str(data_dir),
            "logs": [
                {"world": log.meta.world_id, "transitions": len(log), "episodes": len(log.meta.episode_end)}
                for log in logs
            ],
        },
        "split": {
            "adaptation_trajectories": sizes,
            "adaptation_transitions": {name: n * cfg.encoder.window for name, n in sizes.items()},
            "scratch_trajectories": len(split.scratch_starts),
            "scratch_segments": len(seg_starts),
            "heldout_windows": len(split.eval_starts),
            "shortfalls": split.shortfalls,
            "episodes": {role: [asdict(e) for e in refs] for role, refs in split.roles.items()},
        },
        "priors": {key: res.record() for key, res in priors.items()},
        "scratch_training": {
            key: {"seed": seeds[key], "first_loss": run.losses[0], "final_loss": run.losses[-1]}
            for key, run in scratch_runs.items()
        },
        "coefficient_refinement": refinements,
        "models": results,
        "acceptance": vehicle_acceptance(priors, per_window, settings.seed),
        "acceptance_by_horizon": {
            str(h): vehicle_acceptance(priors, early[h], settings.seed) for h in shorter
        },
        "wall_s": seconds,
    }
    return VehicleRun(record, curves, paths, latent)


def _subset_label(subset: str, settings: PredictionSettings) -> str:
    if subset == "trajectories":
        return f"{settings.adapt_trajectories} traj"
    return f"{settings.adapt_minutes:g} min"


def _paths(
    candidates: dict[str, tuple[str, TerrainConditionedBasis, torch.Tensor]],
    windows: TrajectorySegments,
    terrain_fn: MapTerrain,
    priors: dict[str, PriorResult],
    mode: str,
) -> dict[str, np.ndarray]:
    """Planar paths (P, T + 1, 2) in each window's start frame: the truth, VertiAKD (main prior in
    ``mode``), its best-weighted descriptor and From Scratch."""
    best = priors[f"trajectories/{mode}"].retained[0]
    keys = [model_key("vertiakd", mode, "trajectories"), model_key(f"descriptor{best}"), "scratch"]
    start = windows.poses[:, :1].double()
    # The pose after the last step is the last recorded pose composed with its x_{t+1}.
    last = compose(windows.poses[:, -1:].double(), windows.x_next[:, -1:].double())
    truth = torch.cat([windows.poses.double(), last], 1)
    out = {"truth": relative_motion(start.expand_as(truth), truth)[..., :2].numpy()}
    for key in keys:
        _, basis, alpha = candidates[key]
        with torch.no_grad():
            pred = rollout(
                basis,
                alpha,
                windows.x[:, 0],
                windows.poses[:, 0],
                windows.u,
                lambda poses: terrain_fn(windows.world_ids, poses),
                (windows.elev[:, 0], windows.sem[:, 0]),
            ).poses.double()
        out[key] = relative_motion(start.expand_as(pred), pred)[..., :2].numpy()
    return out
