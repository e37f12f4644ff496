"""The paper's Table II baselines, each trained on the same training-fleet data as VertiAKD and adapted
to a novel vehicle's trajectories, behind one protocol (:class:`Baseline`)."""

from __future__ import annotations

from collections.abc import Callable

from vertiakd.experiments.baselines.anycar import AnyCar, AnyCarModel, AnyCarSettings
from vertiakd.experiments.baselines.maml import MAML, MAMLSettings
from vertiakd.experiments.baselines.protocol import AdaptedModel, Baseline, Progress

# Table II's baselines by key, each built from a seed with its default settings (its stated budget).
BASELINES: dict[str, Callable[[int], Baseline]] = {
    "maml": lambda seed: MAML(MAMLSettings(), seed),
    "anycar": lambda seed: AnyCar(AnyCarSettings(), seed),
    "anycar_terrain": lambda seed: AnyCar(AnyCarSettings(), seed, terrain=True),
}

__all__ = [
    "BASELINES",
    "MAML",
    "AdaptedModel",
    "AnyCar",
    "AnyCarModel",
    "AnyCarSettings",
    "Baseline",
    "MAMLSettings",
    "Progress",
]
