"""``vertiakd study one-step``: does the function-encoder basis family cap Table I's accuracy?

A one-step model from outside that family, trained on the very data of Table I's From Scratch function
encoder and scored on the very held-out windows, with the same metric:

* **Model** (:class:`OneStepMLP`): an MLP, two hidden layers of 128 SiLU units, from the normalised
  state input with history (:func:`vertiakd.function_encoder.with_history`, the width of the bundle's
  basis), the control u_t and a fused terrain feature (the elevation and semantic feature maps at the
  vehicle's pose, each channel z-scored, flattened together and projected linearly to ``terrain_dim``
  features, learnt with the rest) to the normalised increment ``y = x_{t+1} - s0 = [dx, dy, dz,
  droll, dpitch, dyaw]`` (:func:`vertiakd.function_encoder.increment_targets`). No basis, no
  coefficients, no ODE: it predicts the increment directly.
* **Data** (:func:`vertiakd.experiments.prediction.prepare_vehicle`, the split Table I makes): the novel
  vehicle's From Scratch trajectories (preset: 400 of 64 steps). About a tenth of them, whole
  trajectories, are held back for early stopping; the rest give one-step transitions.
* **Training** (:func:`train_one_step`): Adam on the one-step MSE of the normalised increment, batches
  drawn with a seeded generator, cosine decay to a tenth of the step, the validation loss every
  ``eval_every`` steps, the best weights kept, stopped after ``patience`` evaluations without a gain.
  Optionally (``finetune_steps`` > 0) a second phase on the loss the function encoder trains on: the
  x_{t+1} MSE of ``finetune_horizon``-step rollouts, each component over its standard deviation, terrain
  re-read at the predicted poses.
* **Scoring** (:func:`window_errors`): ``horizon``-step autoregressive rollouts (:func:`rollout_model`)
  from the true start of every held-out window with its recorded controls, terrain re-read at the
  predicted poses, in a :class:`vertiakd.fe_training.PredictionErrors`; pose MSE over the horizon
  and over its first quarter, per-component teacher-forced one-step R^2 on the held-out transitions.

With a Table I ``results.json`` of the same bundle, the numbers are set beside that vehicle's VertiAKD
(configuration given, adaptation trajectories), best retained descriptor and From Scratch rows, with
paired differences over the windows, after checking that the windows are Table I's: the same split
settings, the same evaluation episodes, and the zero-motion reference (which depends on the windows
alone) reproduced window by window.

Modules, one job each: :mod:`.settings`, :mod:`.model`, :mod:`.scoring` (rollout and scoring),
:mod:`.training`, :mod:`.study` and :mod:`.report`.
"""

from vertiakd.experiments.one_step.model import OneStepMLP
from vertiakd.experiments.one_step.report import render_report
from vertiakd.experiments.one_step.scoring import rollout_model, window_errors, zero_increment
from vertiakd.experiments.one_step.settings import OneStepSettings
from vertiakd.experiments.one_step.study import one_step_study
from vertiakd.experiments.one_step.training import train_one_step, validation_split

__all__ = [
    "OneStepMLP",
    "OneStepSettings",
    "one_step_study",
    "render_report",
    "rollout_model",
    "train_one_step",
    "validation_split",
    "window_errors",
    "zero_increment",
]
