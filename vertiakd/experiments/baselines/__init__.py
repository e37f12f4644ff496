"""The paper's Table II baselines, each trained on the same training-fleet data as VertiAKD and adapted
to a novel vehicle's trajectories, behind one protocol (:class:`Baseline`)."""

from __future__ import annotations

from vertiakd.experiments.baselines.maml import MAML, MAMLSettings
from vertiakd.experiments.baselines.protocol import AdaptedModel, Baseline, Progress

__all__ = ["MAML", "AdaptedModel", "Baseline", "MAMLSettings", "Progress"]
