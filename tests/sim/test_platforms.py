"""The platforms of sim/vehicle.py (issue 35, first part): wheel motors, an open and a locked
differential, each showing its signature with one wheel lifted off the ground, and a raised payload."""

from __future__ import annotations

import numpy as np
import pytest

from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from sim.vehicle import (
    PLATFORMS,
    TrailerParams,
    VehicleParams,
    build_mjcf,
    drive_actuators,
    platform,
    total_mass,
)
from vertiakd.config import VehicleConfig, preset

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
    assert set(PLATFORMS) == {"four-wheeler", "open-diff", "locked-diff", "heavy-payload", "trailer"}
    assert platform("four-wheeler") == VehicleParams()
    for name in PLATFORMS:
        assert ('name="payload"' in build_mjcf(VEHICLE, flat, platform(name))) == (name == "heavy-payload")
    with pytest.raises(ValueError, match="unknown platform 'tracked'; known: four-wheeler, open-diff"):
        platform("tracked")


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
    refused = run("--platform", "tracked")
    assert refused.exit_code == 2 and "unknown platform 'tracked'" in refused.output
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
