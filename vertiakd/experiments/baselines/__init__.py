"""The paper's Table II baselines, each trained on the same training-fleet data as VertiAKD and adapted
to a novel vehicle's trajectories, behind one protocol (:class:`Baseline`)."""

from __future__ import annotations

from collections.abc import Callable

from vertiakd.experiments.baselines.maml import MAML, MAMLSettings
from vertiakd.experiments.baselines.protocol import AdaptedModel, Baseline, Progress

# Table II's baselines by key, each built from a seed with its default settings (its stated budget).
BASELINES: dict[str, Callable[[int], Baseline]] = {
    "maml": lambda seed: MAML(MAMLSettings(), seed),
}

__all__ = ["BASELINES", "MAML", "AdaptedModel", "Baseline", "MAMLSettings", "Progress"]
