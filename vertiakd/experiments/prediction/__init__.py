"""``vertiakd eval prediction``: the paper's Table I (Sec. V-A.1, kinodynamic prediction accuracy) on our
simulator.

For every novel vehicle configuration: collect its sinusoidal exploration in the given worlds (default:
the bundle's training worlds plus one unseen world, :func:`vertiakd.experiments.worlds.default_worlds`),
assign whole episodes to one role each (:func:`split_episodes`): adaptation data, a From Scratch
training set and held-out evaluation windows; then score ``horizon``-step autoregressive predictions
(terrain re-read at predicted poses) of

* **VertiAKD**: ``alpha_prior`` from :class:`vertiakd.prior.PriorEngine` on ``adapt_trajectories``
  trajectories (paper: three) and on ``adapt_minutes`` of driving, with the configuration given
  (conditional embeddings) and without (unconditional);
* **Descriptor k**: each descriptor's ``alpha*_k`` transferred directly, with its SWD to the new vehicle;
* **From Scratch**: a function encoder trained on that vehicle's ``scratch_trajectories`` only (its own
  basis, and its own alpha by Eqn. 2 over all of them, refined on their rollouts as the fleet's
  coefficient library is: :func:`vertiakd.training_data.refine_on_windows`). Its training groups are the
  worlds it drove, its own vehicle-terrain conditions, the way the fleet's are its descriptors; trained
  as one group, each step saw half the trajectories a fleet step sees. With ``scratch_seeds`` > 1 it is
  trained once per seed and the acceptance takes their mean;
* references: the fleet's size-weighted mean alpha, and alpha = 0 (zero motion, roll and pitch held).

Metric (:class:`vertiakd.fe_training.PredictionErrors`): the headline **pose MSE** compares the
predicted pose after every step, relative to the window's start pose, with the true one:
``[x, y, z]`` in m^2 and ``[roll, pitch, yaw]`` in rad^2, averaged over the 6 components and the horizon
within a window, then mean +- std over the held-out windows. The per-step ``x_{t+1}`` MSE (the same
components, each step in its own body frame) is reported beside it.

The run is split by job:

* :mod:`.settings`: the sizes of a run (:class:`PredictionSettings`), model keys, phase timing;
* :mod:`.split`: a vehicle's episodes by role (:func:`split_episodes`);
* :mod:`.prepare`: a collected vehicle up to its From Scratch training (:func:`prepare_vehicle`);
* :mod:`.scratch`: the From Scratch jobs (:class:`ScratchJob`), run in spawned workers by
  :func:`vertiakd.experiments.workers.run_jobs`;
* :mod:`.score`: a prepared and trained vehicle's coefficients and prediction errors (:func:`score_vehicle`);
* :mod:`.acceptance`: the acceptance statistics and diagnoses;
* :mod:`.run`: the whole run (:func:`run_prediction`);
* :mod:`.report` and :mod:`.plots`: ``report.md`` and the PNG plots.

Helpers other experiments use as well (the modes, the training fleet and a vehicle's nearest member,
trajectory logs, :class:`OneStep`) live in :mod:`vertiakd.experiments.common`, :func:`paired_difference`
in :mod:`vertiakd.experiments.statistics`, and this package re-exports them.
"""

from __future__ import annotations

from vertiakd.experiments.common import (
    MODES,
    OneStep,
    nearest_training_vehicle,
    training_vehicles,
    trajectory_logs,
)
from vertiakd.experiments.prediction.acceptance import (
    held_out_choice,
    horizon_diagnosis,
    identification,
    shorter_horizons,
)
from vertiakd.experiments.prediction.plots import plot_error_vs_horizon, plot_latent, plot_paths
from vertiakd.experiments.prediction.prepare import PreparedVehicle, prepare_vehicle
from vertiakd.experiments.prediction.report import render_report
from vertiakd.experiments.prediction.run import evaluate_vehicle, library_diagnostics, run_prediction
from vertiakd.experiments.prediction.score import VehicleRun, score_vehicle
from vertiakd.experiments.prediction.scratch import ScratchJob, scratch_groups, scratch_seeds
from vertiakd.experiments.prediction.settings import PredictionSettings, minute_trajectories
from vertiakd.experiments.prediction.split import ROLES, EpisodeRef, Split, split_episodes
from vertiakd.experiments.statistics import paired_difference

__all__ = [
    "MODES",
    "ROLES",
    "EpisodeRef",
    "OneStep",
    "PredictionSettings",
    "PreparedVehicle",
    "ScratchJob",
    "Split",
    "VehicleRun",
    "evaluate_vehicle",
    "held_out_choice",
    "horizon_diagnosis",
    "identification",
    "library_diagnostics",
    "minute_trajectories",
    "nearest_training_vehicle",
    "paired_difference",
    "plot_error_vs_horizon",
    "plot_latent",
    "plot_paths",
    "prepare_vehicle",
    "render_report",
    "run_prediction",
    "score_vehicle",
    "scratch_groups",
    "scratch_seeds",
    "shorter_horizons",
    "split_episodes",
    "training_vehicles",
    "trajectory_logs",
]
