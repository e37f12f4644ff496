"""The paper's sinusoidal random exploration (Sec. IV-A), with a guard that keeps the vehicle on the map.

Steering is ``sin(2 pi f_s t + phase)`` with ``f_s ~ U[0.1, 0.5]`` Hz and speed is
``v_c + A sin(2 pi f_v t + phase)`` with ``f_v ~ U[0.1, 2.5]`` Hz, ``v_min ~ U[1, 2]`` m/s,
``v_max ~ U[3, 4]`` m/s, ``A = (v_max - v_min) / 2`` and ``v_c = (v_max + v_min) / 2``. The paper gives
the frequencies in Hz, so the angular rate is ``2 pi f``. A random phase per episode keeps episodes from
all starting straight ahead at the same speed.

A skid-steered vehicle (:class:`SkidSteerExploration`) explores the same sinusoids at slower speeds,
``v_min ~ U[0, 0.5]`` m/s and ``v_max ~ U[1.5, 2.5]`` m/s: its steering is a duty difference between its
sides, so near the slowest speeds it pivots on the spot, which the paper's 1-4 m/s would never show.
:data:`EXPLORATIONS` names both; :func:`exploration_for` picks one by a vehicle's steering.

Near the map edge the steering is overridden towards the map centre (the recorded control is always the
one applied), so long collections stay on the terrain without teleporting the vehicle. Pure math, shared
by the simulator's data collection and the vehicle client's one-minute adaptation drive (which keeps
the vehicle within a square around its start by passing poses relative to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Self

import numpy as np

from vertiakd.config import MAX_SPEED_MPS
from vertiakd.frames import wrap_angle

STEER_HZ = (0.1, 0.5)
SPEED_HZ = (0.1, 2.5)
V_MIN_MPS = (1.0, 2.0)
V_MAX_MPS = (3.0, 4.0)
SKID_V_MIN_MPS = (0.0, 0.5)
SKID_V_MAX_MPS = (1.5, 2.5)


@dataclass(frozen=True)
class SinusoidalExploration:
    """One episode's exploration signal; :meth:`sample` draws it as the paper does."""

    # The ranges :meth:`sample` draws from (Hz, Hz, m/s, m/s).
    STEER_HZ: ClassVar[tuple[float, float]] = STEER_HZ
    SPEED_HZ: ClassVar[tuple[float, float]] = SPEED_HZ
    V_MIN_MPS: ClassVar[tuple[float, float]] = V_MIN_MPS
    V_MAX_MPS: ClassVar[tuple[float, float]] = V_MAX_MPS

    steer_hz: float
    speed_hz: float
    v_min: float  # m/s
    v_max: float  # m/s
    steer_phase: float  # rad
    speed_phase: float  # rad

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Self:
        return cls(
            steer_hz=float(rng.uniform(*cls.STEER_HZ)),
            speed_hz=float(rng.uniform(*cls.SPEED_HZ)),
            v_min=float(rng.uniform(*cls.V_MIN_MPS)),
            v_max=float(rng.uniform(*cls.V_MAX_MPS)),
            steer_phase=float(rng.uniform(0, 2 * math.pi)),
            speed_phase=float(rng.uniform(0, 2 * math.pi)),
        )

    def speed(self, t: float) -> float:
        """Commanded speed (m/s) at episode time ``t`` (s)."""
        amplitude = (self.v_max - self.v_min) / 2
        centre = (self.v_max + self.v_min) / 2
        return centre + amplitude * math.sin(2 * math.pi * self.speed_hz * t + self.speed_phase)

    def steer(self, t: float) -> float:
        """Normalised steering in [-1, 1] at episode time ``t`` (s)."""
        return math.sin(2 * math.pi * self.steer_hz * t + self.steer_phase)

    def command(self, t: float) -> np.ndarray:
        """(2,) normalised control ``[steer, speed]`` at episode time ``t``."""
        return np.array([self.steer(t), self.speed(t) / MAX_SPEED_MPS], dtype=np.float64)


@dataclass(frozen=True)
class SkidSteerExploration(SinusoidalExploration):
    """The sinusoids at a skid-steered vehicle's slower speeds, down to pivots (module docstring)."""

    V_MIN_MPS: ClassVar[tuple[float, float]] = SKID_V_MIN_MPS
    V_MAX_MPS: ClassVar[tuple[float, float]] = SKID_V_MAX_MPS


EXPLORATIONS: dict[str, type[SinusoidalExploration]] = {
    "sinusoidal": SinusoidalExploration,
    "skid": SkidSteerExploration,
}
# The exploration that suits a steering mode (sim.vehicle.VehicleParams.steering).
STEERING_EXPLORATION = {"ackermann": "sinusoidal", "skid": "skid"}


def pivots(steering: str) -> bool:
    """Whether a vehicle steered by ``steering`` turns on the spot (skid steering), so that its rotation
    counts as progress to a stuck rule (:class:`vertiakd.config.StuckRule`)."""
    return steering == "skid"


def exploration_for(steering: str) -> type[SinusoidalExploration]:
    """The exploration of a vehicle steered by ``steering`` (a key of :data:`STEERING_EXPLORATION`)."""
    if steering not in STEERING_EXPLORATION:
        raise ValueError(f"unknown steering {steering!r}; known: {', '.join(STEERING_EXPLORATION)}")
    return EXPLORATIONS[STEERING_EXPLORATION[steering]]


def steer_home(pose: np.ndarray, half_extent: float, margin: float, u: np.ndarray) -> np.ndarray:
    """Override steering towards the map centre once the vehicle is within ``margin`` m of the edge.

    Args:
        pose: (6,) world pose ``[x, y, z, roll, pitch, yaw]``.
        half_extent: m, half the side of the square map centred on (0, 0).
        margin: m, distance from the edge where the guard takes over.
        u: (2,) exploration control; returned unchanged away from the edge.
    """
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[5])
    if max(abs(x), abs(y)) < half_extent - margin:
        return u
    heading_error = float(wrap_angle(math.atan2(-y, -x) - yaw))
    guarded = u.copy()
    guarded[0] = float(np.clip(2.0 * heading_error, -1.0, 1.0))
    return guarded
