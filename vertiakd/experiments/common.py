"""Helpers several experiments share: the prior's two modes, the training fleet's configurations and
a novel vehicle's nearest one, trajectories cut out of logs and a basis's teacher-forced one-step fit.
The paired bootstrap of two models scored on the same windows (:func:`paired_difference`) lives in
:mod:`vertiakd.experiments.statistics` and is re-exported here.

They began in Table I (:mod:`vertiakd.experiments.prediction`), which re-exports them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from sim.study import NOMINAL
from sim.vehicle import DEFAULT_PLATFORM, platform
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.experiments.statistics import paired_difference as paired_difference
from vertiakd.fe_training import TrajectorySegments
from vertiakd.function_encoder import TerrainConditionedBasis, combine, increment_targets
from vertiakd.logs import Log

MODES = {"c": "config given", "u": "no config"}


@dataclass(frozen=True)
class NovelVehicle:
    """A vehicle an experiment evaluates: what the simulator builds (``config`` on ``platform``,
    :data:`sim.vehicle.PLATFORMS`) and whether the experiment may tell the library its configuration.
    A named platform has no configuration of the paper's kind (issue 35): it is driven at the nominal
    configuration, which no prior ever sees, so only the unconditional path ("u") is scored."""

    config: VehicleConfig
    platform: str = DEFAULT_PLATFORM
    config_known: bool = True

    def __post_init__(self) -> None:
        platform(self.platform)  # names the known platforms when this one is not

    @classmethod
    def of_platform(cls, name: str) -> NovelVehicle:
        """The platform ``name`` at the nominal configuration, its configuration absent."""
        return cls(NOMINAL, name, config_known=False)

    @property
    def modes(self) -> tuple[str, ...]:
        """The prior modes (:data:`MODES` keys) scored for this vehicle."""
        return tuple(MODES) if self.config_known else ("u",)

    @property
    def given_config(self) -> VehicleConfig | None:
        """The configuration a conditional prior may use, or None when the experiment withholds it."""
        return self.config if self.config_known else None

    def label(self) -> str:
        if not self.config_known:
            return self.platform
        suffix = "" if self.platform == DEFAULT_PLATFORM else f" {self.platform}"
        return self.config.label() + suffix

    def describe(self) -> dict[str, Any]:
        """What a results document records: the platform, and the configuration or that it is absent."""
        return {
            "platform": self.platform,
            "configuration": self.config.label() if self.config_known else None,
            "simulated_configuration": self.config.label(),
        }


def configuration_absent(record: dict[str, Any]) -> bool:
    """Whether a results document's vehicle record (:meth:`NovelVehicle.describe` in it) withholds the
    configuration, as for a platform; records from before platforms name none and count as given."""
    return record.get("configuration", "") is None


def absent_configuration_lines(record: dict[str, Any], consequence: str) -> list[str]:
    """A report's paragraph on a vehicle record whose configuration is absent, ending in ``consequence``
    (what that means for the experiment); none for a vehicle whose configuration is given."""
    if not configuration_absent(record):
        return []
    return [
        f"Platform `{record['platform']}`, driven at {record['simulated_configuration']}; its configuration "
        f"is absent: {consequence}",
        "",
    ]


def novel_vehicle(vehicle: VehicleConfig | NovelVehicle) -> NovelVehicle:
    """A bare configuration is the fleet's four-wheeler with its configuration known."""
    return vehicle if isinstance(vehicle, NovelVehicle) else NovelVehicle(vehicle)


def training_vehicles(bundle: Bundle) -> dict[str, VehicleConfig]:
    """Training fleet configurations by vehicle id, from the bundle's provenance labels ``[m, f, s]``."""
    labels = bundle.manifest.provenance.get("vehicles", {})
    return {vid: VehicleConfig.parse(label.strip("[]")) for vid, label in labels.items()}


def nearest_training_vehicle(config: VehicleConfig, fleet: dict[str, VehicleConfig]) -> dict[str, Any]:
    """The training vehicle closest in the normalised configuration space; refuses an identical one."""
    if not fleet:
        return {}
    dist = {vid: config.distance(c) for vid, c in fleet.items()}
    vid = min(dist, key=dist.__getitem__)
    if dist[vid] < 1e-9:
        raise ValueError(
            f"novel vehicle {config.label()} equals training vehicle {vid}: it would not test transfer"
        )
    return {"vehicle": vid, "config": fleet[vid].label(), "normalized_distance": dist[vid]}


def trajectory_logs(logs: Sequence[Log], starts: np.ndarray, length: int) -> list[Log]:
    """Trajectories of ``length`` rows from global ``starts``, as one log per source log that holds any;
    each trajectory is its own episode, so that no embedding window straddles two of them."""
    offsets = np.cumsum([0, *(len(log) for log in logs)])
    out = []
    for i, log in enumerate(logs):
        local = np.sort(starts[(starts >= offsets[i]) & (starts < offsets[i + 1])]) - offsets[i]
        if len(local):
            picked = log.select((local[:, None] + np.arange(length)).reshape(-1))
            out.append(replace(picked, episode=np.repeat(np.arange(len(local), dtype=np.int32), length)))
    return out


@dataclass(frozen=True)
class OneStep:
    """Teacher-forced one-step outputs of a basis on every transition of some windows: does it fit at all?"""

    G: torch.Tensor  # (n, 6, K_b) basis outputs at the true states
    y: torch.Tensor  # (n, 6) true increments x_{t+1} - s0 (m, rad)

    @classmethod
    def of(cls, basis: TerrainConditionedBasis, windows: TrajectorySegments) -> OneStep:
        x = windows.x.flatten(0, 1)
        with torch.no_grad():
            G = basis(x, windows.u.flatten(0, 1), windows.elev.flatten(0, 1), windows.sem.flatten(0, 1))
        return cls(G, increment_targets(x, windows.x_next.flatten(0, 1)))

    def r2(self, alpha: torch.Tensor) -> list[float]:
        """(6,) 1 - MSE / variance of each increment component under ``alpha`` (K_b,)."""
        residual = self.G @ alpha.to(self.G) - self.y
        return (1 - residual.square().mean(0) / self.y.var(0)).tolist()

    def position_errors(self, alpha: torch.Tensor) -> np.ndarray:
        """(n,) m, |[dx, dy, dz] predicted - true| of each transition under ``alpha`` (K_b,): the error
        :class:`client.adapt.OnlineAdaptation` tracks."""
        return (combine(self.G, alpha) - self.y)[:, :3].norm(dim=1).numpy()
