"""The platforms of sim/vehicle.py (issue 35): wheel motors, an open and a locked differential, each
showing its signature with one wheel lifted off the ground, a raised payload, a trailer, and a tracked
vehicle that skid-steers on road wheels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from sim.vehicle import (
    PLATFORMS,
    WHEELS,
    TrailerParams,
    VehicleParams,
    build_mjcf,
    drive_actuators,
    ground_wheels,
    platform,
    rolling_torque,
    total_mass,
    tracked,
    unsprung_mass,
    wheel_names,
    wheel_offsets,
)
from vertiakd.config import DT, MAX_SPEED_MPS, VehicleConfig, preset
from vertiakd.exploration import (
    EXPLORATIONS,
    SKID_V_MAX_MPS,
    SKID_V_MIN_MPS,
    SinusoidalExploration,
    SkidSteerExploration,
    exploration_for,
)

VEHICLE = VehicleConfig.parse("1.2,0.75,1.1")
LIFT_M = 0.3  # m the front-left tyre's ground sinks: the wheel hangs in the air


@pytest.fixture(scope="module")
def flat():
    return generate(WorldSpec.parse("0:flat"))


class LiftedFrontLeft(VehicleSim):
    """A vehicle whose front-left wheel has no ground under it (as on a rock or a ditch edge)."""

    def _place_ground(self) -> np.ndarray:
        touching = super()._place_ground()
        self.data.mocap_pos[self._ground[0], 2] -= LIFT_M
        touching[0] = False
        return touching


def drive(sim: VehicleSim, throttle: float = 0.6, steps: int = 10) -> tuple[np.ndarray, float]:
    """(4,) wheel rim speeds (m/s) after ``steps`` control steps of straight throttle, and the metres
    driven."""
    sim.reset(0.0, 0.0, 0.0)
    for _ in range(steps):
        sim.step(np.array([0.0, throttle]))
    return sim.wheel_speeds(), float(np.hypot(*sim.pose()[:2]))


def build(kind: str, world, lifted: bool = False) -> VehicleSim:
    cls = LiftedFrontLeft if lifted else VehicleSim
    return cls(VEHICLE, world, preset("quick").patch, VehicleParams(drivetrain=kind))


def test_wheel_motors_stay_the_default_and_the_axle_motors_equal_them_on_even_ground(flat):
    assert VehicleParams().drivetrain == "independent"
    default = build_mjcf(VEHICLE, flat)
    assert "<tendon>" not in default and "<equality>" not in default
    assert drive_actuators(VehicleParams(drivetrain="open")) == ["drive_f", "drive_r"]
    driven = {kind: drive(build(kind, flat))[1] for kind in ("independent", "open", "locked")}
    # Straight on flat ground every wheel turns alike: the same car whatever the differential.
    assert driven["open"] == pytest.approx(driven["independent"], rel=0.03)
    assert driven["locked"] == pytest.approx(driven["independent"], rel=0.03)
    assert driven["independent"] > 1.0


def test_an_open_differential_spins_the_lifted_wheel_and_a_locked_one_keeps_both_turning(flat):
    open_speeds, open_m = drive(build("open", flat, lifted=True))
    locked_speeds, locked_m = drive(build("locked", flat, lifted=True))
    wheel_speeds, wheel_m = drive(build("independent", flat, lifted=True))
    # Open: the same torque on both front wheels, which the unloaded one spends spinning up.
    assert open_speeds[0] > 2.0 * open_speeds[1]
    # Locked: both front wheels at one speed, the grounded one still pulling.
    assert locked_speeds[0] == pytest.approx(locked_speeds[1], rel=1e-3)
    assert locked_m > open_m
    # Wheel motors: the lifted wheel spins free on its own motor; the others pull as before.
    assert wheel_speeds[0] > wheel_speeds[1] and wheel_m > open_m


def test_a_raised_payload_rolls_the_vehicle_more_in_a_turn(flat):
    def turn_roll(height: float) -> float:
        params = VehicleParams(drivetrain="locked", payload_mass=1.5, payload_height=height)
        sim = VehicleSim(VEHICLE, flat, preset("quick").patch, params)
        sim.reset(0.0, 0.0, 0.0)
        rolls = []
        for k in range(30):
            sim.step(np.array([1.0 if k >= 5 else 0.0, 0.5]))  # full left lock after 0.5 s
            rolls.append(abs(sim.pose()[3]))
        return float(np.mean(rolls[15:]))  # rad, once the turn is steady

    low, raised = turn_roll(0.0), turn_roll(0.2)
    assert raised > 1.5 * low > 0  # measured 0.0395 against 0.0197 rad
    assert total_mass(VEHICLE, platform("heavy-payload")) == pytest.approx(
        total_mass(VEHICLE, VehicleParams()) + 1.5
    )


def test_platforms_are_named_and_an_unknown_one_is_refused(flat):
    names = {"four-wheeler", "open-diff", "locked-diff", "heavy-payload", "tracked", "trailer"}
    assert set(PLATFORMS) == names
    assert platform("four-wheeler") == VehicleParams()
    for name in PLATFORMS:
        assert ('name="payload"' in build_mjcf(VEHICLE, flat, platform(name))) == (name == "heavy-payload")
    with pytest.raises(ValueError, match="unknown platform 'hovercraft'; known: four-wheeler, open-diff"):
        platform("hovercraft")


def test_a_trailer_articulates_in_a_turn_and_slows_the_tractor(flat):
    towing = VehicleSim(VEHICLE, flat, preset("quick").patch, platform("trailer"))
    alone = build("independent", flat)
    assert alone.articulation is None
    towing.reset(0.0, 0.0, 0.0)
    for _ in range(10):
        towing.step(np.array([0.0, 0.5]))
    straight = towing.articulation
    for _ in range(30):
        towing.step(np.array([1.0, 0.5]))  # 3 s at full left lock
    # Turning left, the trailer's heading lags the tractor's: it points to the right of it.
    assert abs(straight) < 0.01 and towing.articulation < -0.2  # measured 2e-4 and -0.46 rad
    assert not towing.rolled_over
    # The tractor pulls 1.2 kg more on the same motors: it covers less ground in the same second.
    assert drive(VehicleSim(VEHICLE, flat, preset("quick").patch, platform("trailer")))[1] < drive(alone)[1]
    assert platform("trailer").trailer == TrailerParams()


def test_one_command_collects_a_fleet_of_platforms(tmp_path):
    from typer.testing import CliRunner

    from vertiakd.cli import app
    from vertiakd.dataset import Dataset

    def run(*extra: str):
        args = ["collect", "--out", str(tmp_path / "fleet"), "--world", "2:low", "--minutes", "0.1"]
        return CliRunner().invoke(app, [*args, "--workers", "1", *extra], env={"COLUMNS": "250"})

    result = run("--platform", "trailer", "--platform", "four-wheeler")
    assert result.exit_code == 0, result.output
    logs = {log.meta.vehicle_id: log for log in Dataset.load(tmp_path / "fleet").logs}
    assert set(logs) == {"trailer", "four-wheeler"} and all(len(log) == 60 for log in logs.values())
    # Named in the log when it is not the fleet's four-wheeler (whose logs stay as they were).
    assert logs["trailer"].meta.extra["platform"] == "trailer"
    assert "platform" not in logs["four-wheeler"].meta.extra
    refused = run("--platform", "hovercraft")
    assert refused.exit_code == 2 and "unknown platform 'hovercraft'" in refused.output
    mismatch = run("--vehicle", "1,1,1", "--vehicle", "1,0.8,1", *("--platform", "trailer") * 3)
    assert mismatch.exit_code == 2 and "--platform given 3 times for 2 vehicles" in mismatch.output


def test_the_same_commands_move_another_platform_otherwise(tmp_path):
    from sim.collect import collect
    from vertiakd.dataset import Dataset

    vehicles = [("towing", VEHICLE), ("alone", VEHICLE)]
    collect(
        vehicles,
        [WorldSpec.parse("2:low")],
        tmp_path,
        minutes=0.1,
        workers=1,
        show_progress=False,
        shared_commands=True,
        platforms={"towing": "trailer"},
    )
    towing, alone = Dataset.load(tmp_path).logs
    np.testing.assert_array_equal(towing.u[:10], alone.u[:10])  # the same exploration signal
    assert not np.allclose(towing.x_next, alone.x_next, atol=1e-3)


def hold(sim: VehicleSim, u: tuple[float, float], steps: int = 20) -> tuple[float, np.ndarray, np.ndarray]:
    """Hold ``u`` from rest for ``steps`` control steps: the yaw turned (rad), and per step the measured
    yaw rate and the kinematic ``(v_right - v_left) / track`` of the side rim speeds (rad/s)."""
    sim.reset(0.0, 0.0, 0.0)
    rates, kinematic = [], []
    for _ in range(steps):
        sim.step(np.array(u))
        rim = sim.wheel_speeds()
        rates.append(sim.state()[6])
        kinematic.append((rim[1::2].mean() - rim[0::2].mean()) / sim.params.track)
    return float(np.sum(rates) * DT), np.array(rates), np.array(kinematic)


def test_the_tracked_platform_builds_on_road_wheels_and_drives_forward(flat):
    params = platform("tracked")
    assert wheel_names(VehicleParams()) == WHEELS == ("fl", "fr", "rl", "rr")
    assert wheel_names(params) == ("l0", "r0", "l1", "r1", "l2", "r2", "l3", "r3")
    offsets = wheel_offsets(params)  # front to rear over the wheelbase, left before right
    assert offsets.shape == (8, 2)
    np.testing.assert_allclose(offsets[::2, 0], [0.165, 0.055, -0.055, -0.165])
    assert ground_wheels(params) == wheel_names(params)
    assert drive_actuators(params) == ["drive_left", "drive_right"]
    mjcf = build_mjcf(VEHICLE, flat, params)
    assert "knuckle_" not in mjcf and "steer_" not in mjcf
    # Eight road wheels and carriers, no knuckles; each wheel rolls on an eighth of the weight.
    assert unsprung_mass(params) == pytest.approx(8 * (params.wheel_mass + params.carrier_mass))
    weight = total_mass(VEHICLE, params) * 9.81
    assert rolling_torque(VEHICLE, params) == pytest.approx(0.03 * weight / 8 * params.wheel_radius)
    sim = VehicleSim(VEHICLE, flat, preset("quick").patch, params)
    assert sim.wheel_speeds().shape == sim.suspension().shape == (8,)
    # The four-wheeler's drive torque and weight: about as far in the same second, straight on.
    speeds, metres = drive(sim)
    assert metres == pytest.approx(drive(build("independent", flat))[1], rel=0.05)  # measured 1.35, 1.32 m
    assert abs(sim.pose()[5]) < 1e-3 and np.ptp(speeds) < 1e-2


def test_tracked_parameters_must_fit_together():
    with pytest.raises(ValueError, match="drivetrain 'tracks' and steering 'skid' go together"):
        VehicleParams(steering="skid")
    with pytest.raises(ValueError, match="road_wheels 4 needs drivetrain 'tracks'"):
        VehicleParams(road_wheels=4)
    with pytest.raises(ValueError, match="at least 2 road wheels per side, got road_wheels=1"):
        tracked(1)
    assert wheel_offsets(tracked(3)).shape == (6, 2)
    # Only the skid-steered platform turns on the spot, which the stuck rules count as progress.
    assert [name for name in PLATFORMS if platform(name).pivots] == ["tracked"]


def test_skid_steering_turns_by_scrubbing_and_pivots_on_the_spot(flat):
    sim = VehicleSim(VEHICLE, flat, preset("quick").patch, platform("tracked"))
    _, rates, kinematic = hold(sim, (1.0, 0.5))
    # A steady left turn: the yaw rate falls well short of the rim speeds' (the scrub of the road wheels).
    rate, kin = rates[10:].mean(), kinematic[10:].mean()
    assert 0 < rate < 0.8 * kin  # measured 4.41 against 7.45 rad/s (0.59)
    yaw, _, _ = hold(sim, (1.0, 0.0))
    rim = sim.wheel_speeds()
    # Zero speed, full left steer: the sides counter-rotate and the vehicle turns about its centre.
    assert yaw > 0.5 and float(np.hypot(*sim.pose()[:2])) < 0.15  # measured 2.76 rad, 0.004 m
    # The track: all left road wheels at one speed, backwards, against the right side's forwards.
    assert np.ptp(rim[0::2]) < 0.01 and rim[0::2].max() < -0.1 < 0.1 < rim[1::2].min()  # 1.4e-3, -0.35 m/s


def test_the_skid_exploration_is_slower_deterministic_and_picked_by_steering():
    assert exploration_for("ackermann") is EXPLORATIONS["sinusoidal"] is SinusoidalExploration
    assert exploration_for("skid") is EXPLORATIONS["skid"] is SkidSteerExploration
    with pytest.raises(ValueError, match="unknown steering 'tank'; known: ackermann, skid"):
        exploration_for("tank")
    draws = [SkidSteerExploration.sample(np.random.default_rng(7)) for _ in range(2)]
    assert draws[0] == draws[1]
    rng = np.random.default_rng(0)
    times = np.linspace(0, 20, 400)
    slowest = math.inf
    for _ in range(200):
        s = SkidSteerExploration.sample(rng)
        assert (
            SKID_V_MIN_MPS[0] <= s.v_min <= SKID_V_MIN_MPS[1]
            and SKID_V_MAX_MPS[0] <= s.v_max <= SKID_V_MAX_MPS[1]
        )
        assert 0.1 <= s.steer_hz <= 0.5 and 0.1 <= s.speed_hz <= 2.5
        u = np.array([s.command(t) for t in times])
        assert np.abs(u[:, 0]).max() <= 1 and u[:, 1].max() <= SKID_V_MAX_MPS[1] / MAX_SPEED_MPS + 1e-9
        slowest = min(slowest, float(u[:, 1].min()))
    assert 0 <= slowest < 0.01  # near-zero speeds, where it pivots


def test_collection_drives_the_tracked_platform_on_its_own_exploration():
    from sim.collect import CollectJob, record

    patch = preset("quick").patch
    world = generate(WorldSpec.parse("2:low"))
    job = CollectJob(VEHICLE, "t", world.spec, minutes=0.05, seed=3, episode_seconds=10.0, platform="tracked")
    logs = [record(VehicleSim(VEHICLE, world, patch, platform("tracked")), job, patch) for _ in range(2)]
    np.testing.assert_array_equal(logs[0].u, logs[1].u)
    np.testing.assert_array_equal(logs[0].x_next, logs[1].x_next)
    # record()'s draws: the start radius, bearing and yaw, then the episode's signal (near the centre,
    # so the edge guard leaves it alone).
    rng = np.random.default_rng(job.seed)
    rng.uniform(size=3)
    first = SkidSteerExploration.sample(rng).command(0.0)
    np.testing.assert_array_equal(logs[0].u[0], first.astype(logs[0].u.dtype))  # logs keep float32
