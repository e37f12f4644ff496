"""One step of the state contract with its terrain patches, and transitions into a log: the one home
of what a recorder stores per step, for the collection's in-process driver (:func:`sim.collect.record`)
and the vehicle client's state stream (:class:`client.adapt.TransitionRecorder`) alike."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vertiakd.logs import Log, LogMeta, make_log


@dataclass(frozen=True)
class Transition:
    """One step of the state contract with its terrain patches (see :mod:`vertiakd.logs`)."""

    x: np.ndarray  # (8,) x_t
    u: np.ndarray  # (2,) u_t applied during the step, normalised
    x_next: np.ndarray  # (6,) x_{t+1} in the body frame of t (m, rad)
    pose: np.ndarray  # (6,) world pose at t (m, rad)
    elev_patch: np.ndarray  # (S, S) m, relative to the ground under the vehicle at t
    rgb_patch: np.ndarray  # (S, S, 3) uint8
    episode: int  # log episode
    t: float  # s, vehicle time of state t


def transitions_log(meta: LogMeta, transitions: Sequence[Transition]) -> Log:
    """``transitions`` in order as a log in the stored dtypes (:func:`vertiakd.logs.make_log`);
    ``meta`` gives the world, vehicle, source and patch geometry. ValueError for no transitions."""
    if not transitions:
        raise ValueError("no transitions to make a log of")

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(r, name) for r in transitions])

    return make_log(
        meta,
        x=stack("x"),
        u=stack("u"),
        x_next=stack("x_next"),
        pose=stack("pose"),
        elev_patch=stack("elev_patch"),
        rgb_patch=stack("rgb_patch"),
        episode=np.array([r.episode for r in transitions], dtype=np.int64),
        t=np.array([r.t for r in transitions], dtype=np.float64),
    )
