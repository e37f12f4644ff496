"""A collected novel vehicle up to its From Scratch training (:func:`prepare_vehicle`): its data and
terrain features, the split, VertiAKD's priors and the From Scratch jobs it needs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vertiakd.config import VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.experiments.common import NovelVehicle, novel_vehicle, trajectory_logs
from vertiakd.experiments.prediction.scratch import ScratchJob, scratch_groups, scratch_seeds
from vertiakd.experiments.prediction.settings import PredictionSettings, minute_trajectories, timed
from vertiakd.experiments.prediction.split import Split, split_episodes
from vertiakd.fe_training import TrajectorySegments
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.prior import PriorEngine, PriorResult
from vertiakd.training_data import MapTerrain, Rows, chunk_starts, log_features


@dataclass
class PreparedVehicle:
    """A collected novel vehicle up to its From Scratch training (:func:`prepare_vehicle`): its data,
    split, priors and the From Scratch trainings it needs (:attr:`jobs`)."""

    vehicle_id: str
    vehicle: NovelVehicle
    data_dir: Path
    logs: list[Log]
    rows: Rows
    terrain_fn: MapTerrain
    split: Split
    sizes: dict[str, int]  # adaptation subset -> trajectories
    priors: dict[str, PriorResult]  # "<subset>/<mode>" -> the served prior
    seg_starts: np.ndarray  # (S,) global row starts of the From Scratch training segments
    scratch_segments: TrajectorySegments  # (S, rollout_steps) the From Scratch training data
    jobs: list[ScratchJob]
    seconds: dict[str, float]  # phase -> wall time (s)

    @property
    def config(self) -> VehicleConfig:
        """The configuration the vehicle was simulated at (given to a prior only in mode "c")."""
        return self.vehicle.config

    @property
    def main_mode(self) -> str:
        """The prior mode the paths and the centred ridge use: config given where it is known."""
        return self.vehicle.modes[0]


def prepare_vehicle(
    engine: PriorEngine,
    vehicle_id: str,
    vehicle: VehicleConfig | NovelVehicle,
    data_dir: Path,
    settings: PredictionSettings,
) -> PreparedVehicle:
    """Load a collected novel vehicle, split its episodes, compute its priors (in each of its modes) and
    set up its From Scratch trainings."""
    vehicle = novel_vehicle(vehicle)
    models: TrainedModels = engine.models
    cfg = models.preset
    seconds: dict[str, float] = {}
    with timed(seconds, "load_and_features"):
        dataset = Dataset.load(data_dir)
        if (dataset.manifest.patch_size, dataset.manifest.patch_resolution) != (
            cfg.patch.size,
            cfg.patch.resolution,
        ):
            raise ValueError(
                f"novel data patches are {dataset.manifest.patch_size} px at "
                f"{dataset.manifest.patch_resolution} m/px; the library uses {cfg.patch.size} px at "
                f"{cfg.patch.resolution} m/px"
            )
        logs = dataset.logs
        rows = Rows.build(logs, log_features(models.terrain, logs), models.basis.history)
        terrain_fn = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    window = cfg.encoder.window
    sizes = {"trajectories": settings.adapt_trajectories, "minute": minute_trajectories(settings, window)}
    split = split_episodes(
        logs,
        window=window,
        horizon=settings.horizon,
        adaptation=max(sizes.values()),
        scratch=settings.scratch_trajectories,
        heldout=settings.heldout_windows,
        seed=settings.seed,
    )
    adaptation = {name: trajectory_logs(logs, split.adapt_starts[:n], window) for name, n in sizes.items()}

    # VertiAKD: the served prior from each adaptation subset, with and without the configuration (only
    # without for a vehicle whose configuration the experiment withholds).
    priors: dict[str, PriorResult] = {}
    with timed(seconds, "priors"):
        for subset, subset_logs in adaptation.items():
            for mode in vehicle.modes:
                given = vehicle.given_config if mode == "c" else None
                priors[f"{subset}/{mode}"] = engine.prior(subset_logs, given)

    # From Scratch: the vehicle's own basis, trained as the fleet's is, on its trajectories alone, once per
    # training seed (same data and split).
    fe = cfg.function_encoder.model_copy(update={"steps": settings.scratch_steps})
    seg_starts = chunk_starts(split.scratch_starts, settings.horizon, fe.rollout_steps)
    scratch_segments = rows.segments(seg_starts, fe.rollout_steps)
    groups = scratch_groups(scratch_segments, fe.traj_per_descriptor)
    jobs = [
        ScratchJob(vehicle_id, key, seed, groups, terrain_fn, fe)
        for key, seed in scratch_seeds(settings).items()
    ]
    return PreparedVehicle(
        vehicle_id,
        vehicle,
        data_dir,
        logs,
        rows,
        terrain_fn,
        split,
        sizes,
        priors,
        seg_starts,
        scratch_segments,
        jobs,
        seconds,
    )
