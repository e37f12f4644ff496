"""The paper's Table II baselines, each trained on the same training-fleet data as VertiAKD and adapted
to a novel vehicle's trajectories, behind one protocol (:class:`Baseline`)."""

from __future__ import annotations

from vertiakd.experiments.baselines.anycar import AnyCar, AnyCarModel, AnyCarSettings
from vertiakd.experiments.baselines.protocol import AdaptedModel, Baseline, Progress

__all__ = ["AdaptedModel", "AnyCar", "AnyCarModel", "AnyCarSettings", "Baseline", "Progress"]
