"""Divergence study: how far trajectories drift apart under the same commands on the same world.

Each comparison drives two *arms* (a vehicle configuration on a surface layout, from a start pose)
with the same command sequence, the paper's sinusoidal exploration (:mod:`sim.explore`), and measures
the planar distance between the two chassis positions (m) at 1, 2 and 4 s. The first comparison is the
deterministic-chaos baseline, the same vehicle started 1 micrometre apart; the configuration and
terrain-class effects must be far larger than it for the simulator to tell vehicles apart. The second
perturbs the chassis mass by 0.1%, a vehicle no descriptor could tell from the nominal one: the
trajectories stay close for the first seconds and then part (stick-slip and saturated motors make the
response to a parameter rough), which bounds how well any smooth model can predict far ahead.
Besides the planar distance it scores Table I's pose MSE between the two arms
(:meth:`StudyResult.pose_mse`) next to the zero-motion error, over the first steps of each trial. Per arm it
also pools roll, pitch, suspension compression, speed and wheel slip over all trials.

A trial draws one exploration signal and start heading from ``(seed, attempt)``; all arms start at
(0, 0), in the world's clearing. A trial in which any arm leaves the map is drawn again, so that no
divergence comes from falling off an edge.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.env import VehicleSim
from sim.terrain import World
from vertiakd.config import DT, PatchConfig, VehicleConfig
from vertiakd.exploration import SinusoidalExploration
from vertiakd.frames import relative_motion, wrap_angle

HORIZONS_S = (1.0, 2.0, 4.0, 6.4)  # s; 6.4 s is Table I's 64-step horizon
NOMINAL = VehicleConfig(mass_scale=1.25, tire_friction=0.75, spring_scale=1.2)  # centre of the box
EDGE_MARGIN_M = 0.5  # m, a trial is redrawn when an arm comes this close to the map edge
MAX_ATTEMPTS_PER_TRIAL = 5


@dataclass(frozen=True)
class Arm:
    """One side of a comparison."""

    label: str
    vehicle: VehicleConfig
    surface: str | None = None  # one surface class over the whole relief; None keeps the world's layout
    start_offset_m: float = 0.0  # m, added to the start x


@dataclass(frozen=True)
class Comparison:
    name: str
    a: Arm
    b: Arm


def _vary(label: str, **update: float) -> Arm:
    return Arm(label, NOMINAL.model_copy(update=update))


COMPARISONS: tuple[Comparison, ...] = (
    Comparison("1 um start perturbation", Arm("nominal", NOMINAL), Arm("nominal +1 um", NOMINAL, None, 1e-6)),
    Comparison(
        "mass +0.1%", Arm("nominal", NOMINAL), _vary("mass +0.1%", mass_scale=NOMINAL.mass_scale * 1.001)
    ),
    Comparison("mass 0.5 vs 2.0", _vary("mass 0.5", mass_scale=0.5), _vary("mass 2.0", mass_scale=2.0)),
    Comparison(
        "friction 0.6 vs 0.9",
        _vary("friction 0.6", tire_friction=0.6),
        _vary("friction 0.9", tire_friction=0.9),
    ),
    Comparison(
        "spring 0.6 vs 1.8", _vary("spring 0.6", spring_scale=0.6), _vary("spring 1.8", spring_scale=1.8)
    ),
    Comparison("rock vs mud surface", Arm("on rock", NOMINAL, "rock"), Arm("on mud", NOMINAL, "mud")),
)


@dataclass
class Track:
    """One arm's recordings in one trial, at the 10 Hz control steps ``0..T``."""

    poses: np.ndarray  # (T+1, 6) world pose [x, y, z, roll, pitch, yaw], m and rad
    suspension: np.ndarray  # (T+1, 4) spring compression, m
    speed: np.ndarray  # (T+1,) longitudinal speed, m/s
    slip: np.ndarray  # (T+1,) mean wheel rim speed minus longitudinal speed, m/s


@dataclass
class StudyResult:
    world_id: str
    seed: int
    horizons_s: tuple[float, ...]
    comparisons: tuple[Comparison, ...]
    tracks: dict[str, list[Track]] = field(default_factory=dict)  # arm label -> one Track per trial
    redrawn: int = 0  # trials drawn again because an arm left the map

    @property
    def trials(self) -> int:
        return len(self.tracks[self.comparisons[0].a.label]) if self.tracks else 0

    def curves(self, comparison: Comparison) -> np.ndarray:
        """(trials, T+1) planar distance in m between the two arms at every control step."""
        pairs = zip(self.tracks[comparison.a.label], self.tracks[comparison.b.label], strict=True)
        return np.array([np.hypot(*(a.poses[:, :2] - b.poses[:, :2]).T) for a, b in pairs])

    def distances(self, comparison: Comparison) -> np.ndarray:
        """(trials, horizons) planar distance in m between the two arms at each horizon."""
        return self.curves(comparison)[:, [round(h / DT) for h in self.horizons_s]]

    def _relative(self, label: str, steps: int) -> np.ndarray:
        """(trials, steps, 6) pose after each of the first ``steps`` steps relative to the arm's start."""
        return np.array([relative_motion(t.poses[:1], t.poses[1 : steps + 1]) for t in self.tracks[label]])

    @staticmethod
    def _mse(err: np.ndarray) -> np.ndarray:
        """(trials,) mean square of pose errors (trials, steps, 6), angles wrapped."""
        err[..., 3:] = wrap_angle(err[..., 3:])
        return (err**2).mean(axis=(1, 2))

    def pose_mse(self, comparison: Comparison, steps: int) -> np.ndarray:
        """(trials,) Table I's pose MSE between the two arms: their poses after each of the first ``steps``
        steps relative to their own start, [x, y, z] m^2 and [roll, pitch, yaw] rad^2 (wrapped), mean over
        the 6 components and the steps."""
        return self._mse(
            self._relative(comparison.b.label, steps) - self._relative(comparison.a.label, steps)
        )

    def zero_motion_pose_mse(self, label: str, steps: int) -> np.ndarray:
        """(trials,) the same error for a prediction that the arm stays where it started."""
        return self._mse(self._relative(label, steps))

    def arm_stats(self, label: str) -> dict[str, float]:
        """Roll and pitch (deg), suspension compression (mm), speed and slip (m/s): mean and std over every
        step after the start of every trial."""
        tracks = self.tracks[label]
        roll = np.degrees(np.concatenate([t.poses[1:, 3] for t in tracks]))
        pitch = np.degrees(np.concatenate([t.poses[1:, 4] for t in tracks]))
        suspension = 1000.0 * np.concatenate([t.suspension[1:].ravel() for t in tracks])
        speed = np.concatenate([t.speed[1:] for t in tracks])
        slip = np.concatenate([t.slip[1:] for t in tracks])
        stats = {}
        for name, values in (
            ("roll_deg", roll),
            ("pitch_deg", pitch),
            ("suspension_mm", suspension),
            ("speed_mps", speed),
            ("slip_mps", slip),
        ):
            stats[f"{name}_mean"] = float(values.mean())
            stats[f"{name}_std"] = float(values.std())
        return stats

    def arms(self) -> dict[str, Arm]:
        """Every arm by label, in comparison order."""
        return {arm.label: arm for c in self.comparisons for arm in (c.a, c.b)}

    def to_json(self) -> dict:
        def summary(d: np.ndarray) -> dict[str, dict[str, float | list[float]]]:
            return {
                f"{h:g}s": {
                    "mean": float(d[:, k].mean()),
                    "max": float(d[:, k].max()),
                    "trials": d[:, k].tolist(),
                }
                for k, h in enumerate(self.horizons_s)
            }

        return {
            "world_id": self.world_id,
            "seed": self.seed,
            "trials": self.trials,
            "redrawn": self.redrawn,
            "horizons_s": list(self.horizons_s),
            "divergence_m": {c.name: summary(self.distances(c)) for c in self.comparisons},
            "pose_mse": {
                c.name: {f"{h:g}s": float(self.pose_mse(c, round(h / DT)).mean()) for h in self.horizons_s}
                for c in self.comparisons
            },
            "zero_motion_pose_mse": {
                f"{h:g}s": float(self.zero_motion_pose_mse(self.comparisons[0].a.label, round(h / DT)).mean())
                for h in self.horizons_s
            },
            "arms": {
                label: {
                    "vehicle": arm.vehicle.as_array().tolist(),
                    "surface": arm.surface,
                    **self.arm_stats(label),
                }
                for label, arm in self.arms().items()
            },
        }


def plot(result: StudyResult, path: str | Path) -> None:
    """PNG of the mean divergence of every comparison over time (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for comparison in result.comparisons:
        curve = result.curves(comparison).mean(axis=0)
        ax.semilogy(np.arange(len(curve)) * DT, np.maximum(curve, 1e-9), label=comparison.name)
    for h in result.horizons_s:
        ax.axvline(h, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel("time under the same commands (s)")
    ax.set_ylabel("planar distance between the arms (m)")
    ax.set_title(f"Trajectory divergence on {result.world_id}, mean of {result.trials} trials")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _record(sim: VehicleSim, start: tuple[float, float, float], commands: np.ndarray) -> Track:
    sim.reset(*start)
    poses, suspension, speed, slip = [sim.pose()], [sim.suspension()], [sim.state()[7]], [0.0]
    for u in commands:
        sim.step(u)
        poses.append(sim.pose())
        suspension.append(sim.suspension())
        speed.append(sim.state()[7])
        slip.append(float(sim.wheel_speeds().mean()) - speed[-1])
    return Track(np.array(poses), np.array(suspension), np.array(speed), np.array(slip))


def divergence_study(
    world: World,
    patch: PatchConfig,
    trials: int = 4,
    seed: int = 0,
    comparisons: tuple[Comparison, ...] = COMPARISONS,
    horizons_s: tuple[float, ...] = HORIZONS_S,
    on_trial: Callable[[bool], None] | None = None,
) -> StudyResult:
    """Run every comparison for ``trials`` trials on ``world``; ``on_trial(kept)`` follows each draw."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    result = StudyResult(world.spec.world_id, seed, horizons_s, comparisons)
    arms = result.arms()
    variants = {
        arm.surface: world if arm.surface is None else world.with_uniform_class(arm.surface)
        for arm in arms.values()
    }
    sims: dict[tuple[VehicleConfig, str | None], VehicleSim] = {}
    for arm in arms.values():
        key = (arm.vehicle, arm.surface)
        if key not in sims:
            sims[key] = VehicleSim(arm.vehicle, variants[arm.surface], patch)
    steps = round(max(horizons_s) / DT)
    result.tracks = {label: [] for label in arms}
    attempt = 0
    while result.trials < trials:
        if attempt >= MAX_ATTEMPTS_PER_TRIAL * trials:
            raise RuntimeError(
                f"{attempt} trials on {world.spec.world_id} drove off the map; use a larger world"
            )
        rng = np.random.default_rng([seed, attempt])
        attempt += 1
        signal = SinusoidalExploration.sample(rng)
        yaw = float(rng.uniform(-math.pi, math.pi))
        commands = np.array([signal.command(k * DT) for k in range(steps)])
        trial = {}
        for label, arm in arms.items():
            trial[label] = _record(sims[(arm.vehicle, arm.surface)], (arm.start_offset_m, 0.0, yaw), commands)
        kept = all(world.contains(p[0], p[1], EDGE_MARGIN_M) for t in trial.values() for p in t.poses)
        if kept:
            for label, track in trial.items():
                result.tracks[label].append(track)
        else:
            result.redrawn += 1
        if on_trial is not None:
            on_trial(kept)
    return result
