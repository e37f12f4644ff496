"""One simulated vehicle on one world: reset, 10 Hz control steps, state, pose and terrain patches.

Inside each 0.1 s control period (``vertiakd.config.DT``) the command is held. The ESC is open loop,
as on a hobby car: the motors get duty ``speed`` and the wheel hinges a brake torque that fades out
linearly from ``brake_torque`` at zero duty to none at ``|duty| = brake_band`` (on top of rolling
resistance). No hidden loop restores a commanded speed, so the vehicle's mass shows in how it
accelerates, climbs and stops. A skid-steered vehicle's sides get the duties ``speed -+ skid_gain *
steer`` (left, right, clipped to [-1, 1]) and each wheel brakes on its side's duty (:mod:`sim.vehicle`).

Before every physics step, for each wheel (one vectorised :meth:`sim.surface.WheelSurface.query`):

* its ground plane is placed on the terrain (see :mod:`sim.vehicle`);
* its tyre friction becomes ``tire_friction * friction(x, y)``, the surface-class friction blurred over
  the tyre patch (``friction_blur_m``) and interpolated at the wheel, so it changes smoothly across
  class boundaries and in time.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.terrain import World
from sim.vehicle import (
    FRONT,
    VehicleParams,
    build_model,
    default_config,
    drive_actuators,
    ground_wheels,
    rolling_torque,
    wheel_names,
    wheel_offsets,
)
from vertiakd.config import CONTROL_DIM, DT, MAX_SPEED_MPS, MAX_STEER_RAD, PatchConfig, VehicleConfig
from vertiakd.frames import quat_to_rpy, relative_motion, rpy_to_quat, state_vector, wrap_angle, yaw_rate
from vertiakd.patches import crop_patches

START_MARGIN_M = 1.0  # m, start poses must lie this far inside the map border


class SimulationError(RuntimeError):
    """The physics diverged (MuJoCo reported unstable accelerations)."""


class VehicleSim:
    """A vehicle of configuration ``vehicle`` (inside ``SIM_RANGES``) driving on ``world``."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        world: World,
        patch: PatchConfig,
        params: VehicleParams | None = None,
    ):
        self._vehicle = vehicle.require_simulable()
        self._world = world
        self._patch = patch
        self._params = params or default_config()
        self.model = build_model(vehicle, world, self._params)
        self.data = mujoco.MjData(self.model)
        steps = DT / self._params.timestep
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"DT={DT} s must be a whole number of physics steps of {self._params.timestep} s"
            )
        self._steps = round(steps)

        def ids(kind: mujoco.mjtObj, names: list[str]) -> np.ndarray:
            return np.array([mujoco.mj_name2id(self.model, kind, n) for n in names], dtype=np.intp)

        wheels = wheel_names(self._params)  # the tractor's
        grounded = ground_wheels(self._params)  # the tractor's wheels, then a trailer's
        self._wheel_bodies = ids(mujoco.mjtObj.mjOBJ_BODY, [f"wheel_{n}" for n in grounded])
        self._ground = self.model.body_mocapid[
            ids(mujoco.mjtObj.mjOBJ_BODY, [f"ground_{n}" for n in grounded])
        ]
        self._tyres = ids(mujoco.mjtObj.mjOBJ_PAIR, [f"tyre_{n}" for n in grounded])
        self._trailer_dofs = self.model.jnt_dofadr[
            ids(mujoco.mjtObj.mjOBJ_JOINT, [f"wheel_{n}" for n in grounded[len(wheels) :]])
        ]
        hitch = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "hitch")
        self._hitch_qpos = int(self.model.jnt_qposadr[hitch]) if hitch >= 0 else None
        self._drive = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, drive_actuators(self._params))
        knuckles = FRONT if self._params.steering == "ackermann" else ()
        self._steer = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"steer_{n}" for n in knuckles])
        # (N,) 0 for a left wheel, 1 for a right one: its side's duty when skid-steered.
        self._wheel_side = (wheel_offsets(self._params)[:, 1] < 0).astype(np.intp)
        susp_joints = ids(mujoco.mjtObj.mjOBJ_JOINT, [f"susp_{n}" for n in wheels])
        self._susp_qpos = self.model.jnt_qposadr[susp_joints]
        self._wheel_dofs = self.model.jnt_dofadr[
            ids(mujoco.mjtObj.mjOBJ_JOINT, [f"wheel_{n}" for n in wheels])
        ]
        self._chassis = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
        self._rolling = rolling_torque(vehicle, self._params)  # N m per wheel
        self._grid = world.grid_map()
        self._surface = world.wheel_surface(self._params.wheel_radius, self._params.friction_blur_m)
        self._prev_pose: np.ndarray | None = None  # pose at the start of the last control step
        self._touching = np.zeros(len(grounded), dtype=bool)  # tyres on their ground in the last step
        self.physics_steps = 0  # since the last reset (after settling)
        self.contact_changes = (
            0  # physics steps since the last reset at which the set of touching tyres changed
        )
        self.reset()

    # --- properties ---------------------------------------------------------------------------
    @property
    def vehicle(self) -> VehicleConfig:
        return self._vehicle

    @property
    def world(self) -> World:
        return self._world

    @property
    def params(self) -> VehicleParams:
        return self._params

    @property
    def time(self) -> float:
        """s since the last reset."""
        return float(self.data.time)

    @property
    def rolled_over(self) -> bool:
        """Whether the chassis up-axis points below ``rollover_up_z`` (tilted past ~73 degrees)."""
        return float(self.data.xmat[self._chassis, 8]) < self._params.rollover_up_z

    # --- episode ------------------------------------------------------------------------------
    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, speed: float = 0.0) -> None:
        """Drop the vehicle onto the terrain at (x, y) m heading ``yaw`` rad and settle it braked; then,
        with ``speed`` m/s, give chassis and wheels that forward speed (rolling without slip); time is 0."""
        if not all(math.isfinite(v) for v in (x, y, yaw, speed)):
            raise ValueError(
                f"start pose and speed must be finite, got x={x}, y={y}, yaw={yaw}, speed={speed}"
            )
        if abs(speed) > MAX_SPEED_MPS:
            raise ValueError(f"start speed must lie within +-{MAX_SPEED_MPS} m/s, got {speed}")
        if not self._world.contains(x, y, margin=START_MARGIN_M):
            raise ValueError(
                f"start ({x:.2f}, {y:.2f}) m is not {START_MARGIN_M} m inside the "
                f"{self._world.spec.size_m} m map centred on (0, 0)"
            )
        p = self._params
        mujoco.mj_resetData(self.model, self.data)
        c, s = math.cos(yaw), math.sin(yaw)
        corners = wheel_offsets(p)
        wx = x + c * corners[:, 0] - s * corners[:, 1]
        wy = y + s * corners[:, 0] + c * corners[:, 1]
        rest = float(self._surface.query(np.stack([wx, wy], axis=1))[:, 0].max())  # m, highest wheel rest
        z = rest + p.wheel_drop + 0.01  # m, chassis centre 1 cm above its resting height at full droop
        self.data.qpos[:3] = (x, y, z)
        self.data.qpos[3:7] = rpy_to_quat(np.array([0.0, 0.0, yaw]))
        self._command(0.0, 0.0)  # steering straight, wheels braked
        mujoco.mj_forward(self.model, self.data)
        self._place_ground()
        self._run(round(p.settle_s / p.timestep))
        if speed != 0.0:
            forward = self.data.xmat[self._chassis].reshape(3, 3)[:, 0]
            self.data.qvel[:3] += speed * forward
            self.data.qvel[self._wheel_dofs] = speed / p.wheel_radius
            self.data.qvel[self._trailer_dofs] = speed / p.wheel_radius
            mujoco.mj_forward(self.model, self.data)
        self.data.time = 0.0
        self._prev_pose = None
        self.physics_steps = 0
        self.contact_changes = 0

    def step(self, u: np.ndarray) -> None:
        """Hold ``u = [steer, speed]`` (each clipped to [-1, 1]) for DT = 0.1 s."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (CONTROL_DIM,):
            raise ValueError(f"u must have shape ({CONTROL_DIM},) [steer, speed], got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"u must be finite, got {u}")
        steer, speed = np.clip(u, -1.0, 1.0)
        self._command(float(steer), float(speed))
        self._prev_pose = self.pose()
        self._run(self._steps, count=True)

    def _command(self, steer: float, speed: float) -> None:
        """The steering servo target and motor duty ``speed``, or a skid-steered vehicle's side duties;
        each wheel's brake fading out with its duty's magnitude."""
        p = self._params
        if p.steering == "skid":
            turn = p.skid_gain * steer
            sides = np.clip([speed - turn, speed + turn], -1.0, 1.0)  # (2,) left, right duty
            self.data.ctrl[self._drive] = sides
            duty = sides[self._wheel_side]  # (N,) per wheel
        else:
            self.data.ctrl[self._steer] = steer * MAX_STEER_RAD
            self.data.ctrl[self._drive] = speed
            duty = np.full(len(self._wheel_dofs), speed)
        brake = p.brake_torque * np.maximum(0.0, 1.0 - np.abs(duty) / p.brake_band)  # (N,) N m
        self.model.dof_frictionloss[self._wheel_dofs] = self._rolling + brake

    def _run(self, steps: int, count: bool = False) -> None:
        """``steps`` physics steps, each on freshly placed tyre ground planes and friction; with ``count``,
        counted in ``physics_steps`` and ``contact_changes``."""
        unstable = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for _ in range(steps):
            touching = self._place_ground()
            mujoco.mj_step(self.model, self.data)
            if count:
                self.contact_changes += int((touching != self._touching).any())
                self.physics_steps += 1
            self._touching = touching
        if self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number != unstable:
            raise SimulationError(f"MuJoCo reported unstable accelerations at t={self.time:.3f} s")

    def _place_ground(self) -> np.ndarray:
        """Put each wheel's ground plane where a sphere resting at the wheel's (x, y) would touch the
        terrain (:class:`sim.surface.WheelSurface`), with the surface friction there (a trailer's wheels
        too, after the tractor's). Returns (W,) bool:
        which tyres penetrate their plane, i.e. touch in the physics step that follows (a wheel centre
        below its resting height ``Z``)."""
        centre = self.data.xpos[self._wheel_bodies]  # (W, 3) m
        surface = self._surface.query(centre[:, :2])  # (W, 4) [Z, dZ/dx, dZ/dy, friction]
        self.model.pair_friction[self._tyres, :2] = self._vehicle.tire_friction * surface[:, 3:]
        grad = surface[:, 1:3]
        n_z = 1.0 / np.sqrt(1.0 + grad[:, 0] ** 2 + grad[:, 1] ** 2)  # normal ~ (-dZ/dx, -dZ/dy, 1)
        r = self._params.wheel_radius
        touching = centre[:, 2] < surface[:, 0]
        # Plane point: the resting centre (x, y, Z) minus r along the normal.
        plane = centre
        plane[:, :2] += r * n_z[:, None] * grad
        plane[:, 2] = surface[:, 0] - r * n_z
        self.data.mocap_pos[self._ground] = plane
        # Quaternion turning the plane's z-axis onto n: [1 + n_z, -n_y, n_x, 0] / sqrt(2 (1 + n_z)).
        scale = 1.0 / np.sqrt(2.0 * (1.0 + n_z))
        quat = np.zeros((len(centre), 4))
        quat[:, 0] = (1.0 + n_z) * scale
        quat[:, 1] = grad[:, 1] * n_z * scale
        quat[:, 2] = -grad[:, 0] * n_z * scale
        self.data.mocap_quat[self._ground] = quat
        return touching

    # --- observations -------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """(6,) float64 world pose ``[x, y, z, roll, pitch, yaw]`` of the chassis (m, rad)."""
        rpy = quat_to_rpy(np.asarray(self.data.qpos[3:7], dtype=np.float64))
        return np.concatenate([self.data.qpos[:3], rpy]).astype(np.float64)

    @property
    def articulation(self) -> float | None:
        """rad, the trailer's yaw relative to the chassis (positive: it points to the chassis' left);
        None without a trailer."""
        if self._hitch_qpos is None:
            return None
        return float(quat_to_rpy(np.asarray(self.data.qpos[self._hitch_qpos : self._hitch_qpos + 4]))[2])

    def longitudinal_speed(self) -> float:
        """m/s along the chassis forward axis (negative when reversing)."""
        forward = self.data.xmat[self._chassis].reshape(3, 3)[:, 0]
        return float(np.dot(self.data.qvel[:3], forward))

    def state(self) -> np.ndarray:
        """(8,) float64 ``x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v]`` (rad, rad/s, m/s).

        ``yaw_rate`` and ``v`` are the rates over the control step that ended at t: dyaw / DT and the
        forward displacement in the gravity-aligned frame of t-1 over DT. That is exactly how a
        model rollout forms its next state from a predicted x_{t+1}
        (:func:`vertiakd.function_encoder.next_state`), so a model sees the same kind of input when it is
        fitted on logged transitions as when it predicts many steps ahead. (With the instantaneous speed
        instead, the lag between the two made one-step fits drift over 64 steps.) Right after a reset,
        with no step behind it, the instantaneous rates are used.
        """
        rpy = quat_to_rpy(np.asarray(self.data.qpos[3:7], dtype=np.float64))
        if self._prev_pose is None:
            # Free joint: qvel[3:6] is the angular velocity in the chassis frame.
            rate = yaw_rate(rpy, np.asarray(self.data.qvel[3:6], dtype=np.float64))
            speed = self.longitudinal_speed()
        else:
            motion = relative_motion(self._prev_pose, self.pose())
            rate, speed = float(wrap_angle(motion[5])) / DT, float(motion[0]) / DT
        return np.asarray(state_vector(rpy[0], rpy[1], rate, speed), dtype=np.float64)

    def patches(self) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle-aligned patches at the current pose: (S, S) float16 elevation in m relative to the
        ground under the vehicle, and (S, S, 3) uint8 RGB (axes as in :mod:`vertiakd.patches`)."""
        elevation, rgb = crop_patches(self._grid, self.pose()[None], self._patch.size, self._patch.resolution)
        rgb_u8 = np.clip(np.rint(rgb[0].numpy()), 0, 255).astype(np.uint8)
        return elevation[0].numpy().astype(np.float16), rgb_u8

    def wheel_speeds(self) -> np.ndarray:
        """(N,) wheel rim speeds ``omega * radius`` in m/s, :func:`sim.vehicle.wheel_names` order (compare
        with the ground speed for slip)."""
        return np.array(self.data.qvel[self._wheel_dofs], dtype=np.float64) * self._params.wheel_radius

    def suspension(self) -> np.ndarray:
        """(N,) spring compression in m (0 at full droop), :func:`sim.vehicle.wheel_names` order."""
        return np.array(self.data.qpos[self._susp_qpos], dtype=np.float64)
