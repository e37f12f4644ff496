"""The 1/10-scale four-wheeler in MuJoCo, built from code in exactly one place (:func:`build_mjcf`).

Layout: a box chassis on a free joint (it touches the terrain through three belly spheres); at each
corner a suspension carrier on a vertical slide joint (spring ``spring_stiffness * spring_scale`` plus a
damper; joint position = compression in m, 0 at full droop, bump stop at ``suspension_travel``); front
carriers hold a steering knuckle on a vertical hinge (position servo, both front wheels at the same
angle); every wheel is a sphere on a spin hinge driven by a torque-limited velocity servo (four-wheel
drive by a brushed DC motor). The ESC that turns ``speed`` into motor duty and brake lives in
:mod:`sim.env`.

Controls (``vertiakd.config``): ``u = [steer, speed]`` in [-1, 1]; ``steer * MAX_STEER_RAD`` (0.45 rad)
is the front wheel angle (positive steers left; a skid-steered vehicle's steering: see Tracked).
``speed`` is the throttle, as on a hobby ESC: the motors get duty ``speed``, so with no load the wheel
rims would run at ``speed * no_load_speed_factor * MAX_SPEED_MPS`` (1.15 x 5 m/s at full throttle).
There is no speed loop: the speed a car reaches is where motor torque meets rolling resistance, slope
and drag, so it depends on the car (negative drives backwards; near zero throttle the ESC brakes).

Drivetrain (since :data:`SIM_VERSION` 2). Each wheel's motor, reduced to the wheel, gives the torque
``stall * (duty - omega / omega_0)`` (back-EMF: the torque falls linearly to zero at the no-load
speed ``omega_0``), capped at the stall torque (the ESC's current limit); MuJoCo applies it as an
affine actuator, so it is exact at every physics step. Rolling resistance (``rolling_resistance *
normal load * radius``) and the brake act as Coulomb friction on the wheel hinges.

``drivetrain`` (:data:`DRIVETRAINS`) chooses how the motor torque reaches the wheels. ``independent``
(the default, the physics above): a motor per wheel. ``open``: one motor per axle drives a fixed tendon
``0.5 (omega_left + omega_right)``, the differential's carrier, so both wheels of the axle always get
the same torque, and a wheel that loses its load spins up while the other one stops pulling.
``locked``: the same axle motor, and a joint equality that makes both wheels of the axle turn at one
speed (a locked differential: traction as long as one wheel grips, scrub in turns). The axle motor is
the two wheel motors in one: at equal wheel speeds each wheel gets the torque a wheel motor would.

How the configuration ``c = [mass_scale, tire_friction, spring_scale]`` enters:

* ``mass_scale`` scales the vehicle's total mass as a payload would: the sprung chassis carries the
  whole difference (its inertia scales with its mass), the unsprung wheels, carriers and knuckles keep
  their nominal mass. The motors are the same for every car, so a heavier one accelerates, climbs,
  stops and tops out on a slope differently, and sags more; rolling resistance grows with the load.
* ``tire_friction`` is the tyre friction coefficient; :mod:`sim.env` multiplies it by the surface
  friction under each wheel, interpolated at every physics step.
* ``spring_scale`` scales the suspension stiffness: soft springs sag, roll and pitch more and bottom out.

Wheel contact. Each wheel touches its own ground plane (a mocap body and an explicit contact ``pair``,
whose friction :mod:`sim.env` sets), placed before every physics step where a sphere resting at the
wheel's (x, y) would touch the terrain (:class:`sim.surface.WheelSurface`). MuJoCo's own
sphere-heightfield collision creates and drops per-triangle contacts at cell edges, and those kicks
made a 1 micrometre start offset grow to decimetres within 4 s even on flat ground; the smooth contact
keeps it at micrometres there (see ``vertiakd study divergence``). The tyre is compliant: a soft
contact (``tyre_timeconst``, ``tyre_solimp``) that deflects a few millimetres under the static load,
so that sub-millimetre wheel motion does not lift a wheel off for a physics step (a stiff contact made
the set of touching tyres change on most physics steps, and every change is a discrete event that
parts two nearby trajectories).

Tracked (``steering="skid"``, ``drivetrain="tracks"``; platform ``tracked``). An approximation of a
tracked vehicle without track links: ``road_wheels`` wheels per side, spread evenly from the front to
the rear axle position, each on its own suspension carrier and touching its own ground plane through
its own tyre pair, as the four-wheeler's wheels do, and no steering knuckles. The track shows in two
ways: a joint equality makes every road wheel of a side turn with the side's front one, and one motor
per side drives them through a fixed tendon ``mean(omega)`` of the side's wheels (the side's two wheel
motors of the four-wheeler in one, so at equal wheel speeds the whole vehicle gets the four-wheeler's
drive torque). Skid steering: :mod:`sim.env` turns ``u = [steer, speed]`` into the side duties
``speed -+ skid_gain * steer`` (left, right; clipped to [-1, 1]; positive steer turns left) and brakes
each wheel on its side's duty. The vehicle turns by scrubbing its road wheels sideways, so its yaw rate
stays below the kinematic ``(v_right - v_left) / track`` of its rim speeds; the road wheels' sideways
friction is the tyres', so the scrub is that of rubber rollers, not of track pads. The track's own
mass, inertia, sag between the road wheels and the grip of its ends are left out.

Trailer (``trailer``, :class:`TrailerParams`). A box on two wheels of the tractor's radius on a rigid
axle, hanging from a ball joint ``hitch_offset`` behind the chassis centre; its wheels touch the ground
as the tractor's do (their own planes, after the tractor's in every wheel list) and roll with rolling
resistance only. The state and the patches stay the tractor's; :attr:`sim.env.VehicleSim.articulation`
is the hitch angle.

Terrain. The heightfield still carries the belly contacts. MuJoCo rescales a heightfield's own data to
[0, 1], so the MJCF only declares its grid (``nrow``/``ncol``) and :func:`build_model` writes the
normalised elevation into ``model.hfield_data``, with the height scale as the heightfield's z size and
the geom placed at the lowest point.
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.terrain import World
from vertiakd.config import MAX_SPEED_MPS, MAX_STEER_RAD, VehicleConfig
from vertiakd.exploration import pivots

# The simulator's physics version: logs, world specs and bundles carry it, so data from another
# physics is named and refused instead of mixed (2: DC-motor drive, compliant tyres, smooth friction;
# 3: tyre and stop contacts whose force starts from zero at touchdown).
SIM_VERSION = 3
SIMULATOR = f"vertiakd-mujoco-four-wheeler/{SIM_VERSION}"
GRAVITY = 9.81  # m/s^2
STEER_RANGE_MARGIN = 1.2  # steering hinge range / servo range

# The four-wheeler's wheel order used everywhere (suspension(), actuators, tyre pairs): front-left,
# front-right, rear-left, rear-right (:func:`wheel_names` for any vehicle).
WHEELS = ("fl", "fr", "rl", "rr")
FRONT = ("fl", "fr")
TRAILER_WHEELS = ("tl", "tr")  # a trailer's left and right wheels, after the tractor's in every list
AXLES = {"f": ("fl", "fr"), "r": ("rl", "rr")}
DRIVETRAINS = ("independent", "open", "locked", "tracks")
SIDES = {"left": "l", "right": "r"}  # a skid-steered vehicle's sides, and its wheel names' prefixes


class TrailerParams(BaseModel):
    """A two-wheeled trailer on a ball hitch behind the chassis: a rigid axle, no motor, no brake."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    hitch_offset: float = Field(default=0.24, gt=0)  # m, hitch ball behind the chassis centre
    drawbar: float = Field(default=0.36, gt=0)  # m, hitch to the trailer axle
    track: float = Field(default=0.26, gt=0)  # m, left to right wheel centres
    axle_drop: float = Field(default=0.05, ge=0)  # m, axle below the hitch
    mass: float = Field(default=1.2, gt=0)  # kg, the trailer body (a load on the tractor's hitch too)
    size: tuple[float, float, float] = (0.30, 0.20, 0.06)  # m, its box: length, width, height
    wheel_mass: float = Field(default=0.05, gt=0)  # kg each (their radius is the tractor's wheels')
    hitch_damping: float = Field(default=0.002, ge=0)  # N m s/rad, the ball joint's


class VehicleParams(BaseModel):
    """Nominal physical constants of the four-wheeler (before the configuration scales them)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Geometry
    wheelbase: float = Field(default=0.33, gt=0)  # m, front to rear axle
    track: float = Field(default=0.28, gt=0)  # m, left to right wheel centres
    wheel_radius: float = Field(default=0.06, gt=0)  # m
    chassis_size: tuple[float, float, float] = (0.40, 0.20, 0.07)  # m, box length, width, height
    wheel_drop: float = Field(default=0.06, gt=0)  # m, wheel centre below chassis centre at full droop
    # Masses
    chassis_mass: float = Field(default=1.9, gt=0)  # kg, sprung, at mass_scale = 1
    carrier_mass: float = Field(default=0.03, gt=0)  # kg, each suspension carrier (unsprung)
    knuckle_mass: float = Field(default=0.03, gt=0)  # kg, each front steering knuckle (unsprung)
    wheel_mass: float = Field(default=0.08, gt=0)  # kg, each wheel (unsprung)
    # Suspension (per corner)
    spring_stiffness: float = Field(default=350.0, gt=0)  # N/m at spring_scale = 1 (about 15 mm static sag)
    spring_damping: float = Field(default=9.0, ge=0)  # N s/m (damping ratio about 0.3 at the nominal load)
    suspension_travel: float = Field(default=0.06, gt=0)  # m, droop to bump stop
    # Drive: one brushed DC motor per wheel, reduced to the wheel
    stall_torque: float = Field(default=0.35, gt=0)  # N m per wheel at full duty and standstill
    no_load_speed_factor: float = Field(default=1.15, gt=1)  # unloaded rim speed / MAX_SPEED_MPS at duty 1
    wheel_armature: float = Field(default=3e-4, ge=0)  # kg m^2, motor and gearbox inertia at the wheel
    wheel_damping: float = Field(default=2e-4, ge=0)  # N m s/rad, viscous drivetrain losses
    drivetrain: Literal["independent", "open", "locked", "tracks"] = "independent"  # see the module docstring
    # Wheels per side, spread evenly over the wheelbase: 2 is the four-wheeler; more need the tracks.
    road_wheels: int = Field(default=2, ge=2)
    steering: Literal["ackermann", "skid"] = "ackermann"  # front knuckles, or side duties (tracks only)
    # Skid steering: side duty per unit of steer (dimensionless): left = speed - gain * steer. At 0.5 full
    # steer at standstill counter-rotates the sides at half duty, which pivots the nominal tracked vehicle
    # at about 1.5 rad/s on flat ground at tire_friction 0.75; at 0.3 the road wheels' scrub takes most
    # of the side torque and it pivots at about 0.3 rad/s.
    skid_gain: float = Field(default=0.5, gt=0)
    # A payload rigidly on the chassis, on top of the configuration's mass (none by default)
    payload_mass: float = Field(default=0.0, ge=0)  # kg
    payload_height: float = Field(default=0.0, ge=0)  # m, its centre above the chassis centre
    payload_size: tuple[float, float, float] = (0.20, 0.14, 0.06)  # m, box length, width, height
    trailer: TrailerParams | None = None  # towed behind the chassis (none by default)
    rolling_resistance: float = Field(default=0.03, ge=0)  # rolling resistance coefficient (force / load)
    brake_torque: float = Field(default=0.12, ge=0)  # N m per wheel at zero throttle
    brake_band: float = Field(default=0.08, gt=0)  # the brake fades out linearly up to this |throttle|
    # Steering servo
    steer_kp: float = Field(default=3.0, gt=0)  # N m/rad
    steer_torque_limit: float = Field(default=0.6, gt=0)  # N m
    steer_damping: float = Field(default=0.15, ge=0)  # N m s/rad
    steer_armature: float = Field(default=2e-3, ge=0)  # kg m^2
    # Contacts and solver
    chassis_friction: float = Field(default=0.4, gt=0)  # skid plate on terrain
    skid_radius: float = Field(default=0.04, gt=0)  # m, the three belly spheres that touch the terrain
    contact_timeconst: float = Field(default=0.01, gt=0)  # s, belly contacts (solref)
    # Suspension stops are rubber: soft and engaging progressively (impedance rising over 5 mm). A stop
    # that bites at once applies its damping force in whichever physics step it is first reached.
    # Tyres and stops start from an impedance of 0.001, so a contact's force grows from zero as it
    # closes: starting from 0.1 (simulator 2), a touchdown applied a tenth of the contact's damping force
    # in its first physics step, a kick whose timing parted runs 1e-5 rad apart in start yaw by
    # centimetres on the mid world (linear in 9 and 8 of 12 trials for yaw and speed; 12 and 12 now).
    stop_timeconst: float = Field(default=0.01, gt=0)  # s (solref)
    stop_solimp: tuple[float, float, float] = (0.001, 0.95, 0.005)
    tyre_timeconst: float = Field(default=0.03, gt=0)  # s, compliant tyre contact (solref)
    tyre_solimp: tuple[float, float, float] = (0.001, 0.95, 0.005)  # impedance rising over 5 mm of deflection
    friction_blur_m: float = Field(default=0.05, gt=0)  # m, the tyre patch that averages surface friction
    timestep: float = Field(default=0.004, gt=0)  # s, physics step
    solver_iterations: int = Field(default=20, ge=1)
    solver_ls_iterations: int = Field(default=10, ge=1)
    # Episode
    settle_s: float = Field(default=0.5, ge=0)  # s, simulated after a reset before time starts
    rollover_up_z: float = Field(default=0.3)  # rolled over when the chassis up-axis z falls below this

    @property
    def pivots(self) -> bool:
        """Whether the vehicle turns on the spot (:func:`vertiakd.exploration.pivots`)."""
        return pivots(self.steering)

    @model_validator(mode="after")
    def _tracks_skid_steer(self) -> VehicleParams:
        # Tracks have no knuckles to steer with, and side duties need one motor per side.
        if (self.drivetrain == "tracks") != (self.steering == "skid"):
            raise ValueError(
                f"drivetrain 'tracks' and steering 'skid' go together, got drivetrain {self.drivetrain!r} "
                f"with steering {self.steering!r}"
            )
        if self.road_wheels != 2 and self.drivetrain != "tracks":
            raise ValueError(
                f"road_wheels {self.road_wheels} needs drivetrain 'tracks' (axles and knuckles are the "
                f"four-wheeler's), got {self.drivetrain!r}"
            )
        return self


def tracked(road_wheels: int = 4) -> VehicleParams:
    """The tracked vehicle (module docstring) on ``road_wheels`` wheels per side, with the four-wheeler's
    totals: each per-wheel mass, spring, damper, brake and drivetrain inertia is the four-wheeler's
    shared out over the road wheels (2 / road_wheels of a corner's), so the vehicle weighs, sags, brakes
    and accelerates as the four-wheeler does (less its knuckles' 0.06 kg), and the platforms differ in
    how they steer and spread their load. Four road wheels carry the load at both ends and between them
    as a track's bogies do; 0.11 m apart, the 0.12 m wheels overlap, but wheels never collide with one
    another."""
    if road_wheels < 2:
        raise ValueError(f"a track needs at least 2 road wheels per side, got road_wheels={road_wheels}")
    base = VehicleParams()
    share = 2 / road_wheels
    return VehicleParams(
        road_wheels=road_wheels,
        steering="skid",
        drivetrain="tracks",
        wheel_mass=base.wheel_mass * share,
        carrier_mass=base.carrier_mass * share,
        spring_stiffness=base.spring_stiffness * share,
        spring_damping=base.spring_damping * share,
        brake_torque=base.brake_torque * share,
        wheel_armature=base.wheel_armature * share,
        wheel_damping=base.wheel_damping * share,
    )


# The platforms, by name: the paper's second fleet's four-wheelers and tracked vehicle, and its novel
# vehicle. The default four-wheeler is the first fleet's, a motor per wheel.
DEFAULT_PLATFORM = "four-wheeler"
PLATFORMS: dict[str, VehicleParams] = {
    DEFAULT_PLATFORM: VehicleParams(),
    "open-diff": VehicleParams(drivetrain="open"),
    "locked-diff": VehicleParams(drivetrain="locked"),
    "heavy-payload": VehicleParams(drivetrain="locked", payload_mass=1.5, payload_height=0.10),
    "tracked": tracked(),
    # The paper's novel vehicle of that experiment: coupled kinodynamics no training platform has.
    "trailer": VehicleParams(trailer=TrailerParams()),
}


def platform(name: str) -> VehicleParams:
    """The physical constants of a named platform (:data:`PLATFORMS`); ValueError naming the known."""
    if name not in PLATFORMS:
        raise ValueError(f"unknown platform {name!r}; known: {', '.join(PLATFORMS)}")
    return PLATFORMS[name]


def default_config() -> VehicleParams:
    """The nominal vehicle."""
    return VehicleParams()


def wheel_names(params: VehicleParams) -> tuple[str, ...]:
    """The tractor's wheels, front to rear and left before right: :data:`WHEELS` for two road wheels per
    side, else ``l0, r0, l1, r1, ...``."""
    if params.road_wheels == 2:
        return WHEELS
    return tuple(f"{side}{i}" for i in range(params.road_wheels) for side in SIDES.values())


def unsprung_mass(params: VehicleParams) -> float:
    """kg of wheels, carriers and knuckles (not scaled by ``mass_scale``)."""
    knuckles = 2 * params.knuckle_mass if params.steering == "ackermann" else 0.0
    return len(wheel_names(params)) * (params.wheel_mass + params.carrier_mass) + knuckles


def total_mass(vehicle: VehicleConfig, params: VehicleParams) -> float:
    """kg of the whole vehicle: ``mass_scale`` times the nominal total."""
    return vehicle.mass_scale * (params.chassis_mass + unsprung_mass(params)) + params.payload_mass


def sprung_mass(vehicle: VehicleConfig, params: VehicleParams) -> float:
    """kg of the chassis box (the configuration's payload): the total less the fixed unsprung mass and
    the raised payload (``payload_mass``, a body of its own)."""
    mass = total_mass(vehicle, params) - unsprung_mass(params) - params.payload_mass
    if mass <= 0:
        raise ValueError(
            f"mass_scale {vehicle.mass_scale} leaves no sprung mass: the unsprung parts alone weigh "
            f"{unsprung_mass(params):.2f} kg"
        )
    return mass


def wheel_offsets(params: VehicleParams) -> np.ndarray:
    """(N, 2) body-frame (forward, left) positions of the tractor's wheel centres in m, N =
    ``2 * road_wheels``, :func:`wheel_names` order."""
    forward = np.linspace(params.wheelbase / 2, -params.wheelbase / 2, params.road_wheels)
    return np.array([(fx, fy * params.track / 2) for fx in forward for fy in (1, -1)])


def ground_wheels(params: VehicleParams) -> tuple[str, ...]:
    """Every wheel that touches the ground: the tractor's (:func:`wheel_names`), then a trailer's."""
    return wheel_names(params) + (TRAILER_WHEELS if params.trailer is not None else ())


def trailer_rolling_torque(params: VehicleParams) -> float:
    """N m of rolling resistance per trailer wheel, at half the trailer's weight (0 without one)."""
    t = params.trailer
    if t is None:
        return 0.0
    return params.rolling_resistance * (t.mass + 2 * t.wheel_mass) * GRAVITY / 2 * params.wheel_radius


def rolling_torque(vehicle: VehicleConfig, params: VehicleParams) -> float:
    """N m of rolling resistance per tractor wheel at the static load (its 1/N share of the weight)."""
    share = len(wheel_names(params))
    return params.rolling_resistance * total_mass(vehicle, params) * GRAVITY / share * params.wheel_radius


def _wheel_body(name: str, params: VehicleParams, rolling: float) -> str:
    """MJCF of the wheel body (spin hinge with ``rolling`` N m of Coulomb friction, and sphere geom)."""
    return f"""
        <body name="wheel_{name}">
          <joint name="wheel_{name}" type="hinge" axis="0 1 0" damping="{params.wheel_damping}"
                 armature="{params.wheel_armature}" frictionloss="{rolling}"/>
          <geom name="wheel_{name}" type="sphere" size="{params.wheel_radius}" mass="{params.wheel_mass}"
                contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1"/>
        </body>"""


def _corner(name: str, pos: tuple[float, float, float], params: VehicleParams, vehicle: VehicleConfig) -> str:
    """MJCF of one corner: suspension carrier, (front, Ackermann) steering knuckle, wheel."""
    stiffness = params.spring_stiffness * vehicle.spring_scale
    solimp = " ".join(f"{v:g}" for v in params.stop_solimp)
    # The hinge's range lies past the servo's: a servo holding full lock never sits on a joint limit.
    lock = STEER_RANGE_MARGIN * MAX_STEER_RAD
    wheel = _wheel_body(name, params, rolling_torque(vehicle, params))
    if params.steering == "ackermann" and name in FRONT:
        wheel = f"""
        <body name="knuckle_{name}">
          <joint name="steer_{name}" type="hinge" axis="0 0 1" range="{-lock} {lock}"
                 damping="{params.steer_damping}" armature="{params.steer_armature}"/>
          <inertial pos="0 0 0" mass="{params.knuckle_mass}" diaginertia="2e-5 2e-5 2e-5"/>
          {wheel}
        </body>"""
    return f"""
      <body name="carrier_{name}" pos="{pos[0]} {pos[1]} {pos[2]}">
        <joint name="susp_{name}" type="slide" axis="0 0 1" range="0 {params.suspension_travel}"
               stiffness="{stiffness}" springref="0" damping="{params.spring_damping}"
               solreflimit="{params.stop_timeconst} 1" solimplimit="{solimp} 0.5 2"/>
        <inertial pos="0 0 0" mass="{params.carrier_mass}" diaginertia="2e-5 2e-5 2e-5"/>
        {wheel}
      </body>"""


def _trailer(p: VehicleParams) -> str:
    """MJCF of the trailer, a child of the chassis on a ball joint at the hitch (none without one)."""
    t = p.trailer
    if t is None:
        return ""
    length, width, height = t.size
    rolling = trailer_rolling_torque(p)
    wheels = "".join(
        f"""
        <body name="wheel_{n}" pos="{-t.drawbar} {side * t.track / 2} {-t.axle_drop}">
          <joint name="wheel_{n}" type="hinge" axis="0 1 0" damping="{p.wheel_damping}"
                 frictionloss="{rolling}"/>
          <geom name="wheel_{n}" type="sphere" size="{p.wheel_radius}" mass="{t.wheel_mass}"
                contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1"/>
        </body>"""
        for n, side in zip(TRAILER_WHEELS, (1, -1), strict=True)
    )
    return f"""
      <body name="trailer" pos="{-t.hitch_offset} 0 0">
        <joint name="hitch" type="ball" damping="{t.hitch_damping}"/>
        <geom name="trailer" type="box" size="{length / 2} {width / 2} {height / 2}"
              pos="{-t.drawbar} 0 {height / 2 - t.axle_drop}" mass="{t.mass}" contype="0" conaffinity="0"
              rgba="0.3 0.6 0.3 1"/>{wheels}
      </body>"""


def _payload(p: VehicleParams) -> str:
    """MJCF of the raised payload, a box geom on the chassis (none without a payload mass)."""
    if p.payload_mass == 0:
        return ""
    length, width, height = p.payload_size
    return (
        f'\n      <geom name="payload" type="box" size="{length / 2} {width / 2} {height / 2}" '
        f'pos="0 0 {p.payload_height}" mass="{p.payload_mass}" contype="0" conaffinity="0" '
        f'rgba="0.2 0.4 0.8 1"/>'
    )


def drive_actuators(params: VehicleParams) -> list[str]:
    """Names of the motor actuators, each taking a duty: one per wheel, per axle, or per side (tracks:
    left, right)."""
    if params.drivetrain == "independent":
        return [f"drive_{n}" for n in WHEELS]
    if params.drivetrain == "tracks":
        return [f"drive_{side}" for side in SIDES]
    return [f"drive_{a}" for a in AXLES]


def _motor(name: str, target: str, stall: float, omega_0: float) -> str:
    """MJCF of a DC motor on ``target`` (a joint's or a tendon's attribute) taking a duty in [-1, 1]:
    torque = stall * duty - (stall / omega_0) * omega, capped at the stall torque."""
    return (
        f'<general name="{name}" {target} gainprm="{stall}" biastype="affine" '
        f'biasprm="0 0 {-stall / omega_0}" ctrlrange="-1 1" forcerange="{-stall} {stall}"/>'
    )


def _tracks(p: VehicleParams, omega_0: float) -> tuple[str, str]:
    """(actuator MJCF, tendon and equality MJCF) of the tracks: a side motor on the mean speed of the
    side's road wheels, and every road wheel locked to the side's front one."""
    # Tendon force F puts F / n on each of the side's n wheels and moves at their mean speed: the
    # four-wheeler's two wheel motors of a side, F = 2 stall (duty - omega / omega_0), so the vehicle
    # gets the four-wheeler's drive torque at equal wheel speeds whatever n.
    stall = 2 * p.stall_torque
    n = p.road_wheels
    motors = "".join(_motor(f"drive_{side}", f'tendon="track_{side}"', stall, omega_0) for side in SIDES)
    wheels = wheel_names(p)
    tendons = "".join(
        f'<fixed name="track_{side}">'
        + "".join(f'<joint joint="wheel_{w}" coef="{1 / n}"/>' for w in wheels[k::2])
        + "</fixed>"
        for k, side in enumerate(SIDES)
    )
    locks = "".join(
        f'<joint name="track_{w}" joint1="wheel_{w}" joint2="wheel_{wheels[k]}" polycoef="0 1 0 0 0"/>'
        for k in range(2)
        for w in wheels[k + 2 :: 2]
    )
    return motors, f"\n  <tendon>{tendons}</tendon>\n  <equality>{locks}</equality>"


def _drivetrain(p: VehicleParams, omega_0: float) -> tuple[str, str]:
    """(actuator MJCF, tendon and equality MJCF) of the drivetrain (module docstring)."""
    if p.drivetrain == "tracks":
        return _tracks(p, omega_0)
    if p.drivetrain == "independent":
        motors = "".join(_motor(f"drive_{n}", f'joint="wheel_{n}"', p.stall_torque, omega_0) for n in WHEELS)
        return motors, ""
    # Tendon force F puts 0.5 F on each wheel and the tendon moves at the wheels' mean speed: F of two
    # wheel motors, 2 stall (duty - mean omega / omega_0), gives each wheel one motor's torque.
    stall = 2 * p.stall_torque
    motors = "".join(_motor(f"drive_{a}", f'tendon="axle_{a}"', stall, omega_0) for a in AXLES)
    tendons = "".join(
        f'<fixed name="axle_{a}"><joint joint="wheel_{left}" coef="0.5"/>'
        f'<joint joint="wheel_{right}" coef="0.5"/></fixed>'
        for a, (left, right) in AXLES.items()
    )
    locks = "".join(
        f'<joint name="lock_{a}" joint1="wheel_{left}" joint2="wheel_{right}" polycoef="0 1 0 0 0"/>'
        for a, (left, right) in AXLES.items()
    )
    extra = f"\n  <tendon>{tendons}</tendon>"
    if p.drivetrain == "locked":
        extra += f"\n  <equality>{locks}</equality>"
    return motors, extra


def build_mjcf(vehicle: VehicleConfig, world: World, params: VehicleParams | None = None) -> str:
    """MJCF of the vehicle of configuration ``vehicle`` on ``world``'s heightfield (grid only, no data)."""
    p = params or default_config()
    spec = world.spec
    half = spec.size_m / 2
    zmin = float(world.elevation.min())
    zrange = max(float(world.elevation.max()) - zmin, 1e-3)  # m; MuJoCo needs a positive height scale
    length, width, height = p.chassis_size
    corners = {
        name: (float(fx), float(fy), -p.wheel_drop)
        for name, (fx, fy) in zip(wheel_names(p), wheel_offsets(p), strict=True)
    }
    bodies = "".join(_corner(name, pos, p, vehicle) for name, pos in corners.items())
    omega_0 = p.no_load_speed_factor * MAX_SPEED_MPS / p.wheel_radius  # rad/s, motor no-load speed
    steer = "".join(
        f'<position name="steer_{n}" joint="steer_{n}" kp="{p.steer_kp}" '
        f'ctrlrange="{-MAX_STEER_RAD} {MAX_STEER_RAD}" '
        f'forcerange="{-p.steer_torque_limit} {p.steer_torque_limit}"/>'
        for n in (FRONT if p.steering == "ackermann" else ())
    )
    drive, axles = _drivetrain(p, omega_0)
    # The belly collides through spheres: sphere-heightfield collisions are cheap, a box's are not.
    skid_r = p.skid_radius
    skids = "".join(
        f'<geom name="skid_{i}" type="sphere" size="{skid_r}" pos="{x} 0 {skid_r - height / 2}" mass="0" '
        f'contype="2" conaffinity="1" condim="3" friction="{p.chassis_friction} 0.005 0.0001" '
        f'solref="{p.contact_timeconst} 1" group="3"/>'
        for i, x in enumerate((-(length / 2 - skid_r), 0.0, length / 2 - skid_r))
    )
    grounds = "".join(
        f'<body name="ground_{n}" mocap="true"><geom name="ground_{n}" type="plane" size="0 0 1" '
        f'contype="0" conaffinity="0" group="4" rgba="0.5 0.5 0.5 0"/></body>'
        for n in ground_wheels(p)
    )
    mu = vehicle.tire_friction
    solimp = " ".join(f"{v:g}" for v in p.tyre_solimp)
    tyres = "".join(
        f'<pair name="tyre_{n}" geom1="wheel_{n}" geom2="ground_{n}" condim="3" '
        f'friction="{mu} {mu} 0.005 0.0001 0.0001" solref="{p.tyre_timeconst} 1" solimp="{solimp} 0.5 2"/>'
        for n in ground_wheels(p)
    )
    return f"""<mujoco model="vertiakd-four-wheeler">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep}" integrator="implicitfast" iterations="{p.solver_iterations}"
          ls_iterations="{p.solver_ls_iterations}"/>
  <asset>
    <hfield name="terrain" nrow="{spec.cells}" ncol="{spec.cells}" size="{half} {half} {zrange} 0.1"/>
  </asset>
  <worldbody>
    <geom name="terrain" type="hfield" hfield="terrain" pos="0 0 {zmin}" contype="1" conaffinity="1"
          friction="{p.chassis_friction} 0.005 0.0001" solref="{p.contact_timeconst} 1"/>
    {grounds}
    <body name="chassis" pos="0 0 {p.wheel_drop + p.wheel_radius + zmin + zrange}">
      <freejoint name="chassis"/>
      <geom name="chassis" type="box" size="{length / 2} {width / 2} {height / 2}"
            mass="{sprung_mass(vehicle, p)}" contype="0" conaffinity="0" rgba="0.8 0.3 0.1 1"/>
      {skids}{_payload(p)}
      {bodies}{_trailer(p)}
    </body>
  </worldbody>
  <contact>
    {tyres}
  </contact>{axles}
  <actuator>
    {steer}
    {drive}
  </actuator>
</mujoco>
"""


def build_model(vehicle: VehicleConfig, world: World, params: VehicleParams | None = None) -> mujoco.MjModel:
    """Compile :func:`build_mjcf` and load the world's elevation into the heightfield."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(vehicle, world, params))
    zmin = float(world.elevation.min())
    zrange = float(model.hfield_size[0, 2])
    model.hfield_data[:] = ((world.elevation.astype(np.float64) - zmin) / zrange).ravel()
    return model
