"""One simulated vehicle on one world: reset, 10 Hz control steps, state, pose and terrain patches.

Inside each 0.1 s control period (``vertiakd.config.DT``) the command is held while the physics runs in
batches of ``VehicleParams.control_substeps`` steps (20 ms). Before every batch, as on the real platform:

* the speed controller sets the wheel servo targets: a PI on wheel speed (the velocity servos are its P
  part, an integral here removes their steady-state error), with a kinematic differential so the four
  wheels agree in a turn. Like an ESC it measures the wheels, not the ground: a controller on ground
  speed spins the wheels up whenever the car slides, and then it spins out;
* every tyre's friction becomes ``tire_friction * friction(class under the wheel)``.

Before every physics step each wheel's ground plane is placed on the terrain (see :mod:`sim.vehicle`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.terrain import World
from sim.vehicle import FRONT, WHEELS, VehicleParams, build_model, default_config
from vertiakd.config import CONTROL_DIM, DT, MAX_SPEED_MPS, MAX_STEER_RAD, PatchConfig, VehicleConfig
from vertiakd.frames import quat_to_rpy, relative_motion, rpy_to_quat, state_vector, wrap_angle, yaw_rate
from vertiakd.patches import crop_patches

START_MARGIN_M = 1.0  # m, start poses must lie this far inside the map border


class SimulationError(RuntimeError):
    """The physics diverged (MuJoCo reported unstable accelerations)."""


def wheel_speed_ratios(steer_rad: float, params: VehicleParams) -> np.ndarray:
    """(4,) wheel ground speed / chassis-centre speed in a steady turn (kinematic, no slip), WHEELS order.

    With curvature ``k = tan(steer) / wheelbase`` about the rear axle, a rear wheel at lateral offset
    ``+-track/2`` runs at ``1 -+ k track/2`` times the rear-axle speed, a front wheel at
    ``sqrt((1 -+ k track/2)^2 + (k wheelbase)^2)`` and the chassis centre at
    ``sqrt(1 + (k wheelbase/2)^2)``.
    """
    k = math.tan(steer_rad) / params.wheelbase
    side = k * params.track / 2
    rear = np.array([1 - side, 1 + side])
    front = np.sqrt(rear**2 + (k * params.wheelbase) ** 2)
    return np.concatenate([front, rear]) / math.hypot(1.0, k * params.wheelbase / 2)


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
        steps = DT / self._params.timestep / self._params.control_substeps
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"DT={DT} s must be a whole number of batches of {self._params.control_substeps} "
                f"steps of {self._params.timestep} s"
            )
        self._batches = round(steps)

        def ids(kind: mujoco.mjtObj, names: list[str]) -> np.ndarray:
            return np.array([mujoco.mj_name2id(self.model, kind, n) for n in names], dtype=np.intp)

        self._wheel_bodies = ids(mujoco.mjtObj.mjOBJ_BODY, [f"wheel_{n}" for n in WHEELS])
        self._ground = self.model.body_mocapid[ids(mujoco.mjtObj.mjOBJ_BODY, [f"ground_{n}" for n in WHEELS])]
        self._tyres = ids(mujoco.mjtObj.mjOBJ_PAIR, [f"tyre_{n}" for n in WHEELS])
        self._drive = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"drive_{n}" for n in WHEELS])
        self._steer = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"steer_{n}" for n in FRONT])
        susp_joints = ids(mujoco.mjtObj.mjOBJ_JOINT, [f"susp_{n}" for n in WHEELS])
        self._susp_qpos = self.model.jnt_qposadr[susp_joints]
        self._wheel_dofs = self.model.jnt_dofadr[
            ids(mujoco.mjtObj.mjOBJ_JOINT, [f"wheel_{n}" for n in WHEELS])
        ]
        self._chassis = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
        self._class_friction = vehicle.tire_friction * np.array([c.friction for c in world.spec.classes])
        self._grid = world.grid_map()
        self._surface = world.wheel_surface(self._params.wheel_radius)
        self._integral = 0.0  # m, speed error integral of the PI controller
        self._prev_pose: np.ndarray | None = None  # pose at the start of the last control step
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
    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
        """Drop the vehicle onto the terrain at (x, y) m heading ``yaw`` rad, settle braked; time is 0."""
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise ValueError(f"start pose must be finite, got x={x}, y={y}, yaw={yaw}")
        if not self._world.contains(x, y, margin=START_MARGIN_M):
            raise ValueError(
                f"start ({x:.2f}, {y:.2f}) m is not {START_MARGIN_M} m inside the "
                f"{self._world.spec.size_m} m map centred on (0, 0)"
            )
        p = self._params
        mujoco.mj_resetData(self.model, self.data)
        c, s = math.cos(yaw), math.sin(yaw)
        corners = np.array([(fx * p.wheelbase / 2, fy * p.track / 2) for fx in (1, -1) for fy in (1, -1)])
        wx = x + c * corners[:, 0] - s * corners[:, 1]
        wy = y + s * corners[:, 0] + c * corners[:, 1]
        rest = float(self._surface.query(np.stack([wx, wy], axis=1))[:, 0].max())  # m, highest wheel rest
        z = rest + p.wheel_drop + 0.01  # m, chassis centre 1 cm above its resting height at full droop
        self.data.qpos[:3] = (x, y, z)
        self.data.qpos[3:7] = rpy_to_quat(np.array([0.0, 0.0, yaw]))
        self.data.ctrl[:] = 0.0  # steering straight, wheels braked
        mujoco.mj_forward(self.model, self.data)
        self._place_ground()
        self._integral = 0.0
        self._run(round(p.settle_s / p.timestep))
        self.data.time = 0.0
        self._prev_pose = None

    def step(self, u: np.ndarray) -> None:
        """Hold ``u = [steer, speed]`` (each clipped to [-1, 1]) for DT = 0.1 s."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (CONTROL_DIM,):
            raise ValueError(f"u must have shape ({CONTROL_DIM},) [steer, speed], got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"u must be finite, got {u}")
        steer, speed = np.clip(u, -1.0, 1.0)
        steer_rad = float(steer) * MAX_STEER_RAD
        v_cmd = float(speed) * MAX_SPEED_MPS  # m/s
        self.data.ctrl[self._steer] = steer_rad
        ratios = wheel_speed_ratios(steer_rad, self._params) / self._params.wheel_radius  # rad/m
        p = self._params
        batch_dt = p.timestep * p.control_substeps  # s
        self._prev_pose = self.pose()
        for _ in range(self._batches):
            # Chassis-centre speed implied by the wheels (m/s); the ESC sees wheel speed, not ground speed.
            wheel_speed = float(np.mean(self.data.qvel[self._wheel_dofs] / ratios))  # m/s
            error = v_cmd - wheel_speed
            limit = p.speed_integral_limit
            self._integral = min(max(self._integral + error * batch_dt, -limit), limit)
            self.data.ctrl[self._drive] = (v_cmd + p.speed_ki * self._integral) * ratios
            self._run(p.control_substeps)

    def _run(self, steps: int) -> None:
        """``steps`` physics steps, each on freshly placed tyre ground planes, with the friction of the
        surface classes under the wheels at the start."""
        xy = self.data.mocap_pos[self._ground, :2]
        row, col = self._world.cell(xy[:, 0], xy[:, 1])
        self.model.pair_friction[self._tyres, :2] = self._class_friction[self._world.classes[row, col], None]
        unstable = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for _ in range(steps):
            self._place_ground()
            mujoco.mj_step(self.model, self.data)
        if self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number != unstable:
            raise SimulationError(f"MuJoCo reported unstable accelerations at t={self.time:.3f} s")

    def _place_ground(self) -> None:
        """Put each wheel's ground plane where a sphere resting at the wheel's (x, y) would touch the
        terrain (:class:`sim.terrain.WheelSurface`)."""
        centre = self.data.xpos[self._wheel_bodies]  # (4, 3) m
        surface = self._surface.query(centre[:, :2])  # (4, 3) [Z, dZ/dx, dZ/dy]
        n_z = 1.0 / np.sqrt(1.0 + (surface[:, 1:] ** 2).sum(axis=1))  # normal ~ (-dZ/dx, -dZ/dy, 1)
        normal = np.empty((4, 3))
        normal[:, :2] = surface[:, 1:] * -n_z[:, None]
        normal[:, 2] = n_z
        contact = centre.copy()
        contact[:, 2] = surface[:, 0]
        self.data.mocap_pos[self._ground] = contact - self._params.wheel_radius * normal
        # Quaternion turning the plane's z-axis onto n: [1 + n_z, -n_y, n_x, 0] / sqrt(2 (1 + n_z)).
        quat = np.zeros((4, 4))
        quat[:, 0] = 1.0 + n_z
        quat[:, 1] = -normal[:, 1]
        quat[:, 2] = normal[:, 0]
        self.data.mocap_quat[self._ground] = quat / np.sqrt(2.0 * quat[:, :1])

    # --- observations -------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """(6,) float64 world pose ``[x, y, z, roll, pitch, yaw]`` of the chassis (m, rad)."""
        rpy = quat_to_rpy(np.asarray(self.data.qpos[3:7], dtype=np.float64))
        return np.concatenate([self.data.qpos[:3], rpy]).astype(np.float64)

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
        """(4,) wheel rim speeds ``omega * radius`` in m/s, WHEELS order (compare with the ground speed
        for slip)."""
        return np.array(self.data.qvel[self._wheel_dofs], dtype=np.float64) * self._params.wheel_radius

    def suspension(self) -> np.ndarray:
        """(4,) spring compression in m (0 at full droop), WHEELS order."""
        return np.array(self.data.qpos[self._susp_qpos], dtype=np.float64)
