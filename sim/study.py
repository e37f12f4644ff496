"""Divergence study: how the simulator responds to perturbations too small for any descriptor to see.

Each trial drives the nominal vehicle once under the paper's sinusoidal exploration
(:class:`vertiakd.exploration.SinusoidalExploration`) from (0, 0), the world's clearing, at a start
forward speed, and then once per *arm* (kind, magnitude ``eps``) under the same commands:

* ``yaw``: the start heading + ``eps`` rad (absolute: a heading has no scale);
* ``speed``: the start forward speed x (1 + eps);
* ``mass_scale``, ``tire_friction``, ``spring_scale``: that configuration entry x (1 + eps).

It records each arm's planar distance (m) from the nominal chassis position at every control step,
up to 6.4 s (Table I's 64 steps). A smooth simulator moves the end point in proportion to ``eps``: a
decade more perturbation moves it 10x further (:func:`decade_ratios`, :func:`linear_counts`), and a
1e-3 change of a configuration entry, far below what a descriptor can tell, moves it by centimetres.
Contact-set changes (physics steps at which the set of touching tyres changes) say where roughness
comes from: counted per 1000 physics steps under the exploration and in a steady turn.

A trial draws its command sequence and start heading from ``(seed, attempt)``; a trial in which any
arm leaves the map is drawn again, so that no divergence comes from falling off an edge.
:attr:`DivergenceStudy.targets` scores the issue's targets; the study is a measurement and does not fail
when they miss.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import pairwise
from pathlib import Path

import numpy as np

from sim.env import VehicleSim
from sim.terrain import World
from sim.vehicle import SIMULATOR
from vertiakd.config import CONFIG_FIELDS, DT, MAX_SPEED_MPS, ConfigRangeError, PatchConfig, VehicleConfig
from vertiakd.exploration import SinusoidalExploration

KINDS = ("yaw", "speed", *CONFIG_FIELDS)
MAGNITUDES = (1e-6, 1e-5, 1e-4, 1e-3)  # rad for yaw, relative for the rest
MAX_MAGNITUDE = 0.1  # larger changes are different vehicles, not perturbations
STEPS = 64  # control steps per trial, 6.4 s
START_SPEED_MPS = 1.0  # m/s, a moving start so that the speed perturbation has a scale
NOMINAL = VehicleConfig(mass_scale=1.25, tire_friction=0.75, spring_scale=1.2)  # centre of the box
EDGE_MARGIN_M = 0.5  # m, a trial is redrawn when an arm comes this close to the map edge
MAX_ATTEMPTS_PER_TRIAL = 5
LINEAR_FACTOR = 3.0  # a decade ratio within this factor of the magnitude ratio (10) counts as linear

STEADY_TURN = (0.5, 0.5)  # [steer, speed] held from rest
STEADY_TURN_S = 10.0  # s, driven in all
STEADY_SKIP_S = 2.0  # s, the spin-up not counted

# The targets. Distance: median end-point distance at DISTANCE_EPS for each configuration
# entry; low lies between flat and mid and is held to their bound.
DISTANCE_EPS = 1e-3
DISTANCE_TARGET_M = {"flat": 0.05, "low": 0.05, "mid": 0.05, "high": 0.2}
# Linearity: trials whose d(1e-5)/d(1e-6) is linear, at least 10 of 12, on flat and mid (and low).
LINEAR_PAIR = (1e-6, 1e-5)
LINEAR_SHARE = (10, 12)
LINEAR_DIFFICULTIES = ("flat", "low", "mid")
STEADY_TARGET_PER_1000 = 50.0  # contact-set changes per 1000 physics steps (5%) in the steady turn


@dataclass(frozen=True)
class Perturbation:
    kind: str  # one of KINDS
    eps: float  # rad for yaw, relative for the rest

    def vehicle(self, nominal: VehicleConfig) -> VehicleConfig:
        if self.kind not in CONFIG_FIELDS:
            return nominal
        values = nominal.as_array()
        values[CONFIG_FIELDS.index(self.kind)] *= 1.0 + self.eps
        return VehicleConfig.from_array(values).require_simulable()

    def start(self, yaw: float, speed: float) -> tuple[float, float]:
        """(yaw rad, forward speed m/s) of the start."""
        if self.kind == "yaw":
            return yaw + self.eps, speed
        if self.kind == "speed":
            return yaw, speed * (1.0 + self.eps)
        return yaw, speed


def check_inputs(
    vehicle: VehicleConfig, magnitudes: Sequence[float], kinds: Sequence[str], start_speed: float
) -> tuple[float, ...]:
    """The magnitudes in increasing order; ValueError, saying why, for inputs the study cannot use."""
    listed = ", ".join(f"{m:g}" for m in magnitudes)  # no brackets: the CLI prints messages as rich markup
    if not kinds or len(set(kinds)) != len(kinds) or not set(kinds) <= set(KINDS):
        raise ValueError(f"kinds must be distinct entries of {', '.join(KINDS)}, got {', '.join(kinds)}")
    if not magnitudes or not all(math.isfinite(m) and 0.0 < m <= MAX_MAGNITUDE for m in magnitudes):
        raise ValueError(f"magnitudes must lie in (0, {MAX_MAGNITUDE:g}], got {listed}")
    if len(set(magnitudes)) != len(magnitudes):
        raise ValueError(f"magnitudes must be distinct, got {listed}")
    if not 0.0 < start_speed * (1.0 + max(magnitudes)) <= MAX_SPEED_MPS:
        raise ValueError(
            f"start speed x (1 + largest magnitude) must lie in (0, {MAX_SPEED_MPS:g}] m/s, got {start_speed}"
        )
    vehicle.require_simulable()
    for kind in set(kinds) & set(CONFIG_FIELDS):  # the largest change must stay simulable too
        try:
            Perturbation(kind, max(magnitudes)).vehicle(vehicle)
        except ConfigRangeError as exc:
            raise ValueError(f"{kind} x (1 + {max(magnitudes):g}): {exc}") from exc
    return tuple(sorted(magnitudes))


def decade_ratios(distances: np.ndarray) -> np.ndarray:
    """(..., M-1, N) ratios d(m[k+1]) / d(m[k]) of distances (..., M, N) at M increasing magnitudes ``m``
    over N trials: inf where only the smaller one is 0, nan where both are."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return distances[..., 1:, :] / distances[..., :-1, :]


def is_linear(ratio: np.ndarray, expected: float | np.ndarray) -> np.ndarray:
    """Whether each ratio lies within LINEAR_FACTOR of the ``expected`` magnitude ratio (10 per decade)."""
    return (ratio >= expected / LINEAR_FACTOR) & (ratio <= expected * LINEAR_FACTOR)


def linear_counts(distances: np.ndarray, magnitudes: Sequence[float]) -> np.ndarray:
    """(..., M-1) number of trials whose step from m[k] to m[k+1] is linear, from distances (..., M, N)."""
    m = np.asarray(magnitudes, dtype=np.float64)
    expected = (m[1:] / m[:-1])[:, None]
    return is_linear(decade_ratios(distances), expected).sum(axis=-1)


def _drive(sim: VehicleSim, yaw: float, speed: float, commands: np.ndarray) -> np.ndarray:
    """(T+1, 2) planar chassis position (m) at each control step from (0, 0) under commands (T, 2)."""
    sim.reset(0.0, 0.0, yaw, speed=speed)
    xy = [sim.pose()[:2]]
    for u in commands:
        sim.step(u)
        xy.append(sim.pose()[:2])
    return np.array(xy)


def _per_1000(sim: VehicleSim) -> float:
    """Contact-set changes per 1000 physics steps since the last reset."""
    return 1000.0 * sim.contact_changes / sim.physics_steps


def build_sims(
    world: World, patch: PatchConfig, nominal: VehicleConfig, perturbations: Sequence[Perturbation]
) -> dict[VehicleConfig, VehicleSim]:
    """One simulator per distinct configuration: building one is the expensive part, a reset is cheap."""
    sims: dict[VehicleConfig, VehicleSim] = {}
    for vehicle in (nominal, *(p.vehicle(nominal) for p in perturbations)):
        if vehicle not in sims:
            sims[vehicle] = VehicleSim(vehicle, world, patch)
    return sims


def drive_arms(
    sims: dict[VehicleConfig, VehicleSim],
    nominal: VehicleConfig,
    perturbations: Sequence[Perturbation],
    yaw: float,
    speed: float,
    commands: np.ndarray,
) -> tuple[np.ndarray, float]:
    """Planar paths (1+P, T+1, 2) in m, the nominal one first, and the nominal arm's contact-set changes
    per 1000 physics steps; the nominal start is heading ``yaw`` rad at ``speed`` m/s."""
    paths = [_drive(sims[nominal], yaw, speed, commands)]
    contacts = _per_1000(sims[nominal])
    for p in perturbations:
        paths.append(_drive(sims[p.vehicle(nominal)], *p.start(yaw, speed), commands))
    return np.array(paths), contacts


def steady_turn_contacts(sim: VehicleSim) -> float:
    """Contact-set changes per 1000 physics steps holding STEADY_TURN from rest at (0, 0), after the
    first STEADY_SKIP_S."""
    u = np.array(STEADY_TURN)
    sim.reset(0.0, 0.0, 0.0)
    for _ in range(round(STEADY_SKIP_S / DT)):
        sim.step(u)
    changes, steps = sim.contact_changes, sim.physics_steps
    for _ in range(round((STEADY_TURN_S - STEADY_SKIP_S) / DT)):
        sim.step(u)
        x, y = sim.pose()[:2]
        if not sim.world.contains(x, y, EDGE_MARGIN_M):
            raise RuntimeError(f"the steady turn left {sim.world.spec.world_id}; use a larger world")
    return 1000.0 * (sim.contact_changes - changes) / (sim.physics_steps - steps)


@dataclass
class WorldResult:
    world_id: str
    difficulty: str
    curves: np.ndarray  # (K, M, N, T+1) planar distance from the nominal arm, m, at every control step
    attempts: list[int]  # the draw each kept trial came from
    start_yaw: list[float]  # rad, nominal start heading per trial
    exploration_contacts: np.ndarray  # (N,) nominal arm's contact-set changes per 1000 physics steps
    steady_turn_contacts: float  # per 1000 physics steps
    redrawn: int  # trials drawn again because an arm left the map

    @property
    def end(self) -> np.ndarray:
        """(K, M, N) planar end-point distance, m."""
        return self.curves[..., -1]


@dataclass
class DivergenceStudy:
    vehicle: VehicleConfig
    kinds: tuple[str, ...]
    magnitudes: tuple[float, ...]  # increasing
    seed: int
    steps: int
    start_speed: float  # m/s
    worlds: list[WorldResult]

    @property
    def trials(self) -> int:
        return self.worlds[0].curves.shape[2]

    def _index(self, eps: float) -> int | None:
        found = [k for k, m in enumerate(self.magnitudes) if math.isclose(m, eps, rel_tol=1e-9)]
        return found[0] if found else None

    def pair_counts(self, world: WorldResult, pair: tuple[float, float]) -> np.ndarray | None:
        """(K,) trials per kind whose d(pair[1]) / d(pair[0]) is linear; None when a magnitude is missing."""
        a, b = self._index(pair[0]), self._index(pair[1])
        if a is None or b is None:
            return None
        ratio = decade_ratios(world.end[:, [a, b]])[:, 0]
        return is_linear(ratio, pair[1] / pair[0]).sum(axis=-1)

    @property
    def targets(self) -> list[dict]:
        """The issue's targets per world, each with its measured value, threshold and pass; a target is
        left out where its magnitudes were not measured."""
        rows: list[dict] = []

        def add(world: WorldResult, name: str, measured: float, op: str, threshold: float) -> None:
            passed = measured <= threshold if op == "<=" else measured >= threshold
            rows.append(
                {
                    "world": world.world_id,
                    "target": name,
                    "measured": measured,
                    "op": op,
                    "threshold": threshold,
                    "pass": bool(passed),
                }
            )

        at = self._index(DISTANCE_EPS)
        needed = math.ceil(LINEAR_SHARE[0] * self.trials / LINEAR_SHARE[1])
        for w in self.worlds:
            if at is not None and w.difficulty in DISTANCE_TARGET_M:
                for k, kind in enumerate(self.kinds):
                    if kind in CONFIG_FIELDS:
                        median = float(np.median(w.end[k, at]))
                        name = f"{kind} x (1 + {DISTANCE_EPS:g}): median end distance (m)"
                        add(w, name, median, "<=", DISTANCE_TARGET_M[w.difficulty])
            counts = self.pair_counts(w, LINEAR_PAIR)
            if counts is not None and w.difficulty in LINEAR_DIFFICULTIES:
                for kind, count in zip(self.kinds, counts, strict=True):
                    name = f"{kind}: trials linear {LINEAR_PAIR[0]:g}->{LINEAR_PAIR[1]:g}"
                    add(w, name, int(count), ">=", needed)
            add(
                w,
                "steady turn: contact changes per 1000 steps",
                w.steady_turn_contacts,
                "<=",
                STEADY_TARGET_PER_1000,
            )
        return rows

    def to_json(self) -> dict:
        def finite(values: np.ndarray) -> list[float | None]:
            return [float(v) if math.isfinite(v) else None for v in values]

        worlds = {}
        for w in self.worlds:
            ratios = decade_ratios(w.end)
            counts = linear_counts(w.end, self.magnitudes)
            worlds[w.world_id] = {
                "difficulty": w.difficulty,
                "attempts": w.attempts,
                "start_yaw_rad": w.start_yaw,
                "redrawn": w.redrawn,
                "distance_m": {
                    kind: {
                        f"{m:g}": {
                            "median": float(np.median(w.end[k, j])),
                            "max": float(w.end[k, j].max()),
                            "trials": w.end[k, j].tolist(),
                            "median_curve": np.median(w.curves[k, j], axis=0).tolist(),
                        }
                        for j, m in enumerate(self.magnitudes)
                    }
                    for k, kind in enumerate(self.kinds)
                },
                "decade_ratios": {
                    kind: {
                        f"{a:g}->{b:g}": {"linear_trials": int(counts[k, j]), "trials": finite(ratios[k, j])}
                        for j, (a, b) in enumerate(pairwise(self.magnitudes))
                    }
                    for k, kind in enumerate(self.kinds)
                },
                "contact_changes_per_1000_steps": {
                    "exploration_mean": float(w.exploration_contacts.mean()),
                    "exploration_trials": w.exploration_contacts.tolist(),
                    "steady_turn": w.steady_turn_contacts,
                },
            }
        targets = self.targets
        return {
            "simulator": SIMULATOR,
            "vehicle": self.vehicle.model_dump(),
            "seed": self.seed,
            "trials": self.trials,
            "steps": self.steps,
            "dt_s": DT,
            "start_speed_mps": self.start_speed,
            "kinds": list(self.kinds),
            "magnitudes": list(self.magnitudes),
            "magnitude_units": {k: "rad" if k == "yaw" else "relative" for k in self.kinds},
            "linear_factor": LINEAR_FACTOR,
            "steady_turn": {"u": list(STEADY_TURN), "duration_s": STEADY_TURN_S, "skipped_s": STEADY_SKIP_S},
            "worlds": worlds,
            "targets": targets,
            "targets_passed": all(t["pass"] for t in targets),
        }

    def report(self) -> str:
        """A short Markdown report: distances, linearity, contact changes and the targets."""
        from sim.study_report import report  # imported here: it imports this module

        return report(self)

    def plot(self, path: str | Path) -> None:
        """PNG, one column per world (:func:`sim.study_report.plot`)."""
        from sim.study_report import plot

        plot(self, path)


def world_divergence(
    world: World,
    patch: PatchConfig,
    vehicle: VehicleConfig,
    kinds: Sequence[str],
    magnitudes: Sequence[float],
    trials: int,
    seed: int,
    steps: int,
    start_speed: float,
    on_trial: Callable[[bool], None] | None = None,
) -> WorldResult:
    """Every (kind, magnitude) arm for ``trials`` trials on ``world``; ``on_trial(kept)`` follows each
    draw."""
    perturbations = [Perturbation(kind, m) for kind in kinds for m in magnitudes]
    sims = build_sims(world, patch, vehicle, perturbations)
    curves: list[np.ndarray] = []  # per trial (P, T+1)
    attempts: list[int] = []
    yaws: list[float] = []
    contacts: list[float] = []
    attempt = 0
    while len(curves) < trials:
        if attempt >= MAX_ATTEMPTS_PER_TRIAL * trials:
            raise RuntimeError(
                f"{attempt} trials on {world.spec.world_id} drove off the map; use a larger world"
            )
        rng = np.random.default_rng([seed, attempt])
        signal = SinusoidalExploration.sample(rng)
        yaw = float(rng.uniform(-math.pi, math.pi))
        commands = np.array([signal.command(k * DT) for k in range(steps)])
        paths, rate = drive_arms(sims, vehicle, perturbations, yaw, start_speed, commands)
        kept = all(world.contains(x, y, EDGE_MARGIN_M) for x, y in paths.reshape(-1, 2))
        if kept:
            curves.append(np.hypot(*(paths[1:] - paths[0]).transpose(2, 0, 1)))
            attempts.append(attempt)
            yaws.append(yaw)
            contacts.append(rate)
        attempt += 1
        if on_trial is not None:
            on_trial(kept)
    grid = np.stack(curves, axis=1).reshape(len(kinds), len(magnitudes), trials, steps + 1)
    return WorldResult(
        world.spec.world_id,
        world.spec.difficulty,
        grid,
        attempts,
        yaws,
        np.array(contacts),
        steady_turn_contacts(sims[vehicle]),
        attempt - trials,
    )


def divergence_study(
    worlds: Sequence[World],
    patch: PatchConfig,
    vehicle: VehicleConfig = NOMINAL,
    trials: int = 12,
    seed: int = 0,
    kinds: Sequence[str] = KINDS,
    magnitudes: Sequence[float] = MAGNITUDES,
    steps: int = STEPS,
    start_speed: float = START_SPEED_MPS,
    on_trial: Callable[[str, bool], None] | None = None,
) -> DivergenceStudy:
    """The study on each world, the same draws on each; ``on_trial(world_id, kept)`` follows each draw.
    Inputs are checked before anything is driven (ValueError)."""
    if trials < 1 or steps < 1:
        raise ValueError(f"trials and steps must be >= 1, got {trials} and {steps}")
    ids = [w.spec.world_id for w in worlds]
    if not ids or len(set(ids)) != len(ids):
        raise ValueError(f"worlds must be distinct and at least one, got {ids}")
    ordered = check_inputs(vehicle, magnitudes, kinds, start_speed)
    results = []
    for world in worlds:
        follow = None if on_trial is None else partial(on_trial, world.spec.world_id)
        results.append(
            world_divergence(world, patch, vehicle, kinds, ordered, trials, seed, steps, start_speed, follow)
        )
    return DivergenceStudy(vehicle, tuple(kinds), ordered, seed, steps, start_speed, results)
