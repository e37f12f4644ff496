"""Table III's settings, its modes (adapted, fixed, cautious) and the trial plans both modes of a trial
share, with the success criterion in words."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from client.costs import NAMED_PATHS, NavigationCostConfig, ReferencePath
from client.explore import EXPLORE_S
from client.mppi import MPPIConfig
from client.vehicle_client import NavigationConfig, path_start
from vertiakd.devices import resolve_device


@dataclass(frozen=True)
class Mode:
    """How the trials of one mode drive."""

    adapt: bool  # RLS refines alpha online
    uncertainty_weight: float | None = None  # of the cost's predictive-variance term; None: no such term

    @property
    def label(self) -> str:
        if self.uncertainty_weight is not None:
            return f"Cautious (w {self.uncertainty_weight:g})"
        return "Adapted prior" if self.adapt else "Fixed prior"


MODES = {"adapted": Mode(adapt=True), "fixed": Mode(adapt=False)}  # Table III's two
ROLES = ("seen", "unseen")


@dataclass(frozen=True)
class NavigationSettings:
    """Sizes of one Table III run."""

    trials: int = 5  # per vehicle, world and mode (paper: five)
    path: str = "s-curve"  # a named path (client.costs.NAMED_PATHS), centred on the map, or a waypoint file
    path_length_m: float = 20.0  # m, length of a named path
    nominal_speed_mps: float = 1.0  # m/s; the time limit is the path length at this speed
    explore_s: float = EXPLORE_S  # s of vehicle time explored for the prior in each world
    samples: int = 256  # MPPI K
    horizon: int = 20  # MPPI T (steps of 0.1 s)
    control_cost: float = 0.0  # gamma of MPPI's information-theoretic control cost (client.mppi); 0: none
    workers: int = 1  # MPPI rollout threads (client.mppi); the in-process vehicle waits while MPPI plans
    processes: int = 2  # (vehicle, world) runs side by side, each in its own spawned process
    start_offset_m: float = 0.3  # m, trial starts are moved sideways off the path by up to this
    start_yaw_rad: float = 0.1  # rad, and turned by up to this
    seed: int = 0
    study: bool = True  # the one-step error study (package docstring)
    study_bin_s: float = 2.0  # s, width of its time bins
    # Weights of the cost's uncertainty term (client.costs, per m^2 of predicted planar variance per
    # step); each adds a cautious mode: RLS on, and MPPI charged for where the model is unsure.
    cautious: tuple[float, ...] = ()
    device: str = "cpu"  # where MPPI and the prior compute (vertiakd.devices); RLS stays on the CPU

    def __post_init__(self) -> None:
        resolve_device(self.device)  # a missing GPU fails here, not in a spawned process
        least = {"trials": 1, "samples": 2, "horizon": 1, "workers": 1, "processes": 1, "seed": 0}
        bad = [f"{n} >= {m}" for n, m in least.items() if getattr(self, n) < m]
        positive = ("path_length_m", "nominal_speed_mps", "explore_s", "study_bin_s")
        bad += [
            f"{n} > 0" for n in positive if not (math.isfinite(getattr(self, n)) and getattr(self, n) > 0)
        ]
        bad += [f"{n} >= 0" for n in ("start_offset_m", "start_yaw_rad") if not getattr(self, n) >= 0]
        if not all(math.isfinite(w) and w > 0 for w in self.cautious):
            bad.append("every cautious weight > 0")
        if len(set(self.cautious)) != len(self.cautious):
            bad.append("distinct cautious weights")
        if bad:
            raise ValueError(f"navigation settings need {', '.join(bad)}")

    def reference(self) -> ReferencePath:
        """The reference path: a named one of ``path_length_m`` centred on the map (whose centre is the
        world origin), or the waypoints of a file, in world coordinates."""
        path = ReferencePath.load(self.path, self.path_length_m)
        if self.path not in NAMED_PATHS:
            return path
        points = path.waypoints
        return ReferencePath(points - (points.min(0).values + points.max(0).values) / 2)

    def time_limit_s(self, path: ReferencePath) -> float:
        """s of vehicle time to reach the goal: the path at ``nominal_speed_mps``."""
        return path.length / self.nominal_speed_mps

    def modes(self) -> dict[str, Mode]:
        """Adapted and fixed, then one ``cautious-<weight>`` mode per cautious weight."""
        return MODES | {f"cautious-{w:g}": Mode(adapt=True, uncertainty_weight=w) for w in self.cautious}

    def navigation(
        self, path: ReferencePath, mppi_seed: int, mode: Mode = MODES["adapted"], *, pivots: bool = False
    ) -> NavigationConfig:
        """The client's configuration for one run on ``path``; ``pivots``: the vehicle turns on the spot
        (:attr:`sim.vehicle.VehicleParams.pivots`)."""
        mppi = MPPIConfig(
            samples=self.samples,
            horizon=self.horizon,
            control_cost=self.control_cost,
            seed=mppi_seed,
            workers=self.workers,
        )
        weight = mode.uncertainty_weight
        cost = NavigationCostConfig() if weight is None else NavigationCostConfig(uncertainty_weight=weight)
        return NavigationConfig(
            mppi=mppi,
            cost=cost,
            cautious=weight is not None,
            time_limit_s=self.time_limit_s(path),
            pivots=pivots,
        )


@dataclass(frozen=True)
class TrialPlan:
    """What both modes of one trial share."""

    trial: int
    start: tuple[float, float, float]  # (x m, y m, yaw rad) the vehicle is reset to
    mppi_seed: int


def trial_plans(path: ReferencePath, settings: NavigationSettings) -> list[TrialPlan]:
    """Per trial, the path start moved sideways and turned by uniform draws of seed (seed, trial)."""
    x, y, yaw = path_start(path)
    plans = []
    for trial in range(settings.trials):
        rng = np.random.default_rng([settings.seed, trial])
        side, turn = rng.uniform(-1.0, 1.0, 2)
        offset = float(side) * settings.start_offset_m
        start = (
            x - math.sin(yaw) * offset,
            y + math.cos(yaw) * offset,
            yaw + float(turn) * settings.start_yaw_rad,
        )
        plans.append(TrialPlan(trial, start, int(rng.integers(2**31))))
    return plans


def success_definition(path: ReferencePath, settings: NavigationSettings) -> str:
    """The success criterion in words, with its numbers (those of the Navigator's ends)."""
    nav = settings.navigation(path, mppi_seed=0)
    cost = nav.cost
    return (
        f"the vehicle gets within {nav.goal_tolerance_m:g} m of the goal, with at most that much of the path "
        f"left, within {settings.time_limit_s(path):.1f} s of vehicle time (the {path.length:.1f} m path at "
        f"a nominal {settings.nominal_speed_mps:g} m/s), without rolling over (the simulator's rollover "
        f"flag, or |roll| > {math.degrees(cost.roll_hard):.0f}° or |pitch| > "
        f"{math.degrees(cost.pitch_hard):.0f}°) and without getting stuck (moving less than "
        f"{nav.stuck.distance_m:g} m over {nav.stuck.window_s:g} s while commanded at least "
        f"{nav.stuck.command_mps:g} m/s on average)"
    )
