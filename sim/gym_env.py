"""A Gymnasium environment around :class:`sim.env.VehicleSim`: drive to a goal point on an off-road world.

Importing this module registers :data:`ENV_ID`, so ``gymnasium.make("VertiAKD/OffRoad-v0", ...)`` builds
a :class:`VehicleEnv` (its keyword arguments pass through) under a ``TimeLimit`` of
:data:`MAX_EPISODE_STEPS` steps. One step is one 0.1 s control period (``vertiakd.config.DT``).

Each episode starts the vehicle at a pose drawn from the environment's seeded ``np_random`` (or given
in ``options["start"]``) and places the goal ``goal_distance_m`` straight ahead. The reward is the
progress toward the goal in the step (m) minus :data:`STEP_PENALTY`; the episode terminates at the
goal (within :data:`GOAL_RADIUS_M`), or with :data:`FAIL_PENALTY` when the vehicle rolls over or its
centre leaves the map. A diverged physics step raises :class:`sim.env.SimulationError`.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from sim.env import START_MARGIN_M, VehicleSim
from sim.node import LocalMapper
from sim.study import NOMINAL
from sim.terrain import WorldSpec, generate
from vertiakd.config import CONTROL_DIM, STATE_DIM, VehicleConfig
from vertiakd.config import preset as named_preset

ENV_ID = "VertiAKD/OffRoad-v0"
MAX_EPISODE_STEPS = 300  # 30 s at 10 Hz

GOAL_RADIUS_M = 0.5  # m, planar distance at which the goal counts as reached
STEP_PENALTY = 0.01  # reward per step, so that dawdling costs
FAIL_PENALTY = 10.0  # reward lost on rolling over or leaving the map (about a goal distance of progress)
START_BORDER_M = 2.0  # m, drawn starts and their goals lie this far inside the map border
ACTION_BOUND = 1.0  # [steer, speed] are normalised to [-1, 1] (vertiakd.config)

RENDER_PX = 256  # side of the rendered image
RENDER_BORDER_M = 2.0  # m, view beyond the goal distance on each side of the vehicle
VEHICLE_RGB = (220, 30, 30)  # rear half of the vehicle footprint
FRONT_RGB = (250, 220, 40)  # front half, so the heading shows
GOAL_RGB = (30, 90, 240)


class VehicleEnv(gymnasium.Env[dict[str, Any], np.ndarray]):
    """One simulated vehicle driving to a goal point; see the module docstring for the task.

    Observation (a dict, float entries float32):

    * ``"state"`` (8,): ``x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v]`` (rad, rad/s, m/s), as
      :meth:`sim.env.VehicleSim.state`;
    * ``"goal"`` (2,): the goal in the vehicle's yaw-only body frame, ``[forward, left]`` in m;
    * ``"elevation"`` (S, S): the vehicle-aligned terrain patch in m relative to the ground under the
      vehicle, and ``"rgb"`` (S, S, 3) uint8 its semantic colours (S and the patch resolution come from
      the preset's ``patch``; axes as in :mod:`vertiakd.patches`).

    Action (2,) float32 in [-1, 1]: ``[steer, speed]`` (steer +1 turns left; speed is the throttle,
    negative reverses), held for one 0.1 s step. Finite actions outside the bounds are clipped.

    Args:
        vehicle: the configuration ``[mass_scale, tire_friction, spring_scale]``, or its text
            ``"1.2,0.7,1.1"``; inside ``vertiakd.config.SIM_RANGES``.
        world: ``"SEED:DIFFICULTY"`` (e.g. ``"3:mid"``) or a :class:`~sim.world_spec.WorldSpec`.
        preset: the config preset whose patch geometry the observation uses ("quick" or "paper").
        goal_distance_m: m from the start to the goal, straight ahead of the start pose.
        render_mode: None or ``"rgb_array"`` (:meth:`render`).
    """

    # A class attribute as Gymnasium reads it (Env declares it so, hence no ClassVar); fps = 1 / DT.
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        vehicle: VehicleConfig | str = NOMINAL,
        world: WorldSpec | str = "1:low",
        preset: str = "quick",
        goal_distance_m: float = 8.0,
        render_mode: str | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        config = VehicleConfig.parse(vehicle) if isinstance(vehicle, str) else vehicle
        spec = WorldSpec.parse(world) if isinstance(world, str) else world
        reach = spec.size_m - 2 * START_BORDER_M  # m, longest start-to-goal line along a map axis
        if not 0 < goal_distance_m <= reach:
            raise ValueError(
                f"goal_distance_m must lie in (0, {reach:g}] m on the {spec.size_m:g} m map, "
                f"got {goal_distance_m}"
            )
        patch = named_preset(preset).patch
        self.render_mode = render_mode
        self.goal_distance_m = float(goal_distance_m)
        self._sim: VehicleSim | None = VehicleSim(config, generate(spec), patch)
        self._goal: np.ndarray | None = None  # (2,) m, world (x, y) of this episode's goal
        self._distance = math.nan  # m, planar distance to the goal after the last reset or step
        self._mapper: LocalMapper | None = None  # built on the first render
        s = patch.size
        # Float entries are unbounded: speeds, rates and relief have no hard limit.
        self.observation_space = spaces.Dict(
            {
                "state": spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32),
                "goal": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32),
                "elevation": spaces.Box(-np.inf, np.inf, shape=(s, s), dtype=np.float32),
                "rgb": spaces.Box(low=0, high=255, shape=(s, s, 3), dtype=np.uint8),
            }
        )
        self.action_space = spaces.Box(-ACTION_BOUND, ACTION_BOUND, shape=(CONTROL_DIM,), dtype=np.float32)

    @property
    def sim(self) -> VehicleSim:
        """The underlying simulator (RuntimeError once closed)."""
        if self._sim is None:
            raise RuntimeError("the environment is closed")
        return self._sim

    @property
    def goal(self) -> np.ndarray:
        """(2,) float64 world (x, y) of the goal in m (RuntimeError before the first reset)."""
        if self._goal is None:
            raise RuntimeError("call reset() before step() or reading the goal")
        return self._goal.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. ``options`` may hold ``"start": (x m, y m, yaw rad)``; without it the start
        is drawn from ``np_random`` (seeded by ``seed``). Returns the observation and info
        ``{"pose": (6,) [x, y, z, roll, pitch, yaw] m/rad, "distance_to_goal": m}``."""
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; only 'start' is supported")
        world = self.sim.world
        if "start" in options:
            start = np.asarray(options["start"], dtype=np.float64)
            if start.shape != (3,):
                raise ValueError(f"options['start'] must be (x, y, yaw), got shape {start.shape}")
            x, y, yaw = (float(v) for v in start)
            goal = np.array([x, y]) + self.goal_distance_m * np.array([math.cos(yaw), math.sin(yaw)])
            if not world.contains(goal[0], goal[1], margin=START_MARGIN_M):
                raise ValueError(
                    f"the goal {self.goal_distance_m:g} m ahead of start {tuple(start.round(2))} lies at "
                    f"{tuple(goal.round(2))}, not {START_MARGIN_M} m inside the {world.spec.size_m:g} m map"
                )
        else:
            yaw = float(self.np_random.uniform(-math.pi, math.pi))
            ahead = self.goal_distance_m * np.array([math.cos(yaw), math.sin(yaw)])
            # Start and goal both at least START_BORDER_M inside the map (nonempty: __init__ bounds it).
            half = world.spec.size_m / 2 - START_BORDER_M
            x, y = self.np_random.uniform(np.maximum(-half, -half - ahead), np.minimum(half, half - ahead))
            goal = np.array([x, y]) + ahead
        self.sim.reset(x, y, yaw)
        self._goal = goal
        pose = self.sim.pose()
        self._distance = self._distance_to_goal(pose)
        return self._observation(pose), self._info(pose)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Hold ``action`` (2,) ``[steer, speed]`` for 0.1 s. Returns ``(observation, reward, terminated,
        truncated, info)``; truncated is always False here (the registered TimeLimit sets it). info adds
        ``is_success``, ``rolled_over`` and ``off_map`` (bools) to the reset's."""
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (CONTROL_DIM,):
            raise ValueError(f"action must have shape ({CONTROL_DIM},) [steer, speed], got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"action must be finite, got {u}")
        if self._goal is None:
            raise RuntimeError("call reset() before step()")
        self.sim.step(np.clip(u, -ACTION_BOUND, ACTION_BOUND))
        pose = self.sim.pose()
        distance = self._distance_to_goal(pose)
        reward = self._distance - distance - STEP_PENALTY  # m of progress this step
        self._distance = distance
        success = distance <= GOAL_RADIUS_M
        rolled_over = self.sim.rolled_over
        off_map = not self.sim.world.contains(pose[0], pose[1])
        if rolled_over or off_map:
            reward -= FAIL_PENALTY
        info = {**self._info(pose), "is_success": success, "rolled_over": rolled_over, "off_map": off_map}
        return self._observation(pose), float(reward), bool(success or rolled_over or off_map), False, info

    def render(self) -> np.ndarray | None:
        """In "rgb_array" mode, a (RENDER_PX, RENDER_PX, 3) uint8 top-down view (north up, +x right) of
        the world's semantic colours centred on the vehicle (darkened off the map), with the vehicle
        footprint (front half in yellow) and the goal disc drawn in; None without a render mode."""
        if self.render_mode is None:
            return None
        goal, sim = self.goal, self.sim
        if self._mapper is None:
            view_m = 2 * (self.goal_distance_m + RENDER_BORDER_M)  # m, so a fresh episode shows its goal
            self._mapper = LocalMapper(sim.world.grid_map(), view_m / RENDER_PX, RENDER_PX)
        x, y, *_, yaw = sim.pose()
        _, rgb, (x0, y0) = self._mapper.window(x, y)
        image = rgb.copy()
        ticks = np.arange(RENDER_PX) * self._mapper.resolution
        half = sim.world.spec.size_m / 2  # m, the map spans [-half, half] on both axes
        off_map = (np.abs(y0 + ticks) > half)[:, None] | (np.abs(x0 + ticks) > half)[None, :]
        image[off_map] //= 3  # darkened
        dx, dy = x0 + ticks[None, :] - x, y0 + ticks[:, None] - y  # m, cell centres from the vehicle
        image[np.hypot(dx - (goal[0] - x), dy - (goal[1] - y)) <= GOAL_RADIUS_M] = GOAL_RGB
        forward, left = dx * math.cos(yaw) + dy * math.sin(yaw), dy * math.cos(yaw) - dx * math.sin(yaw)
        p = sim.params
        body = (np.abs(forward) <= p.wheelbase / 2 + p.wheel_radius) & (np.abs(left) <= p.track / 2)
        image[body & (forward < 0)] = VEHICLE_RGB
        image[body & (forward >= 0)] = FRONT_RGB
        return np.ascontiguousarray(image[::-1])  # map rows follow +y; image rows run top-down

    def close(self) -> None:
        """Drop the MuJoCo model and data (idempotent); the environment is unusable afterwards."""
        self._sim = None
        self._mapper = None

    def _distance_to_goal(self, pose: np.ndarray) -> float:
        """Planar m from ``pose`` (6,) to the goal."""
        return float(np.hypot(*(self.goal - pose[:2])))

    def _observation(self, pose: np.ndarray) -> dict[str, np.ndarray]:
        dx, dy = self.goal - pose[:2]
        c, s = math.cos(pose[5]), math.sin(pose[5])
        elevation, rgb = self.sim.patches()
        return {
            "state": self.sim.state().astype(np.float32),
            "goal": np.array([c * dx + s * dy, c * dy - s * dx], dtype=np.float32),  # m, [forward, left]
            "elevation": elevation.astype(np.float32),
            "rgb": rgb,
        }

    def _info(self, pose: np.ndarray) -> dict[str, Any]:
        return {"pose": pose, "distance_to_goal": self._distance_to_goal(pose)}


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium once (later calls, e.g. on a module reload, do nothing:
    registering an id again would warn)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID, entry_point="sim.gym_env:VehicleEnv", max_episode_steps=MAX_EPISODE_STEPS
        )


register()
