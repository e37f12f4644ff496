import math

import mujoco
import numpy as np
import pytest

from sim.env import VehicleSim
from sim.terrain import World, WorldSpec, generate
from sim.vehicle import default_config, sprung_mass
from vertiakd.config import MAX_SPEED_MPS, VehicleConfig, preset

PATCH = preset("quick").patch
NOMINAL = "1.25,0.75,1.2"


@pytest.fixture(scope="module")
def flat() -> World:
    return generate(WorldSpec(seed=0, difficulty="flat", size_m=16.0))


@pytest.fixture(scope="module")
def rock(flat) -> World:
    return flat.with_uniform_class("rock")


@pytest.fixture(scope="module")
def rough() -> World:
    return generate(WorldSpec(seed=5, difficulty="high", size_m=12.0))


def drive(
    config: str, world: World, u: tuple[float, float], steps: int, start=(-6.0, 0.0, 0.0)
) -> tuple[VehicleSim, np.ndarray, np.ndarray]:
    """Hold ``u`` for ``steps`` control steps; returns the sim, poses (steps, 6) and states (steps, 8)."""
    sim = VehicleSim(VehicleConfig.parse(config), world, PATCH)
    sim.reset(*start)
    poses, states = [], []
    for _ in range(steps):
        sim.step(np.array(u))
        poses.append(sim.pose())
        states.append(sim.state())
    return sim, np.array(poses), np.array(states)


def slope(degrees: float) -> World:
    """A rock plane rising along +x at ``degrees``."""
    base = generate(WorldSpec(seed=0, difficulty="flat", size_m=16.0)).with_uniform_class("rock")
    cells = base.spec.cells
    x = base.origin[0] + np.arange(cells) * base.resolution
    elevation = np.broadcast_to(np.tan(np.radians(degrees)) * x, (cells, cells)).astype(np.float32)
    return World(base.spec, np.ascontiguousarray(elevation), base.classes, base.rgb, base.origin)


@pytest.mark.parametrize("throttle", [0.2, 0.5, 0.8, -0.2])
def test_throttle_sets_a_steady_speed_below_the_no_load_speed(throttle, rock):
    # Open-loop ESC: the steady speed is where motor torque meets the losses, under the rims'
    # no-load speed (1.15 x throttle x 5 m/s), and straight on.
    start = (-6.0, 0.0, 0.0) if throttle > 0 else (6.0, 0.0, 0.0)
    _, poses, states = drive(NOMINAL, rock, (0.0, throttle), 30, start)
    no_load = default_config().no_load_speed_factor * throttle * MAX_SPEED_MPS
    steady = states[-10:, 7].mean()
    assert 0.6 * abs(no_load) < abs(steady) < abs(no_load) and np.sign(steady) == np.sign(throttle)
    assert abs(poses[-1, 1]) < 0.05 and abs(poses[-1, 5]) < 0.02


def test_reset_settles_at_rest_with_the_static_sag(rock):
    params = default_config()
    sim = VehicleSim(VehicleConfig.parse(NOMINAL), rock, PATCH)
    sim.reset(2.0, -1.0, 0.7)
    assert sim.time == 0.0 and not sim.rolled_over
    np.testing.assert_allclose(sim.pose()[[0, 1, 5]], [2.0, -1.0, 0.7], atol=2e-3)
    assert abs(sim.state()[7]) < 1e-3
    corner_load = sprung_mass(VehicleConfig.parse(NOMINAL), params) * 9.81 / 4  # N, sprung load per corner
    sag = corner_load / (params.spring_stiffness * 1.2)  # m
    np.testing.assert_allclose(sim.suspension(), sag, rtol=0.1)
    with pytest.raises(ValueError, match="inside the 16.0 m map"):
        sim.reset(7.5, 0.0)
    with pytest.raises(ValueError, match="finite"):
        sim.reset(float("nan"), 0.0)


def test_step_refuses_bad_commands_and_clips(rock):
    sim = VehicleSim(VehicleConfig.parse(NOMINAL), rock, PATCH)
    with pytest.raises(ValueError, match="finite"):
        sim.step(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        sim.step(np.array([0.0, 0.5, 0.1]))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        sim.step(np.array([[0.0, 0.5]]))
    _, clipped, _ = drive(NOMINAL, rock, (3.0, 7.0), 5)
    _, limit, _ = drive(NOMINAL, rock, (1.0, 1.0), 5)
    np.testing.assert_array_equal(clipped, limit)


def test_observations_have_the_contract_shapes(rough):
    sim, _, _ = drive(NOMINAL, rough, (0.3, 0.4), 5, start=(0.0, 0.0, 0.0))
    pose, state = sim.pose(), sim.state()
    assert pose.shape == (6,) and pose.dtype == np.float64
    assert state.shape == (8,) and state.dtype == np.float64
    np.testing.assert_array_equal(state[[0, 1, 2, 5]], 0.0)
    np.testing.assert_allclose(state[3:5], pose[3:5])
    elevation, rgb = sim.patches()
    assert elevation.shape == (PATCH.size, PATCH.size) and elevation.dtype == np.float16
    assert rgb.shape == (PATCH.size, PATCH.size, 3) and rgb.dtype == np.uint8
    centre = PATCH.size // 2
    assert abs(float(elevation[centre - 1 : centre + 1, centre - 1 : centre + 1].mean())) < 0.02
    assert sim.suspension().shape == (4,) and sim.wheel_speeds().shape == (4,)
    assert sim.time == pytest.approx(0.5)


def test_same_commands_give_the_same_trajectory(rough):
    _, a, _ = drive(NOMINAL, rough, (0.6, 0.6), 20, start=(0.0, 0.0, 1.0))
    _, b, _ = drive(NOMINAL, rough, (0.6, 0.6), 20, start=(0.0, 0.0, 1.0))
    np.testing.assert_array_equal(a, b)


def test_heavier_car_accelerates_slower_and_sags_more(rock):
    light, light_poses, _ = drive("0.5,0.75,1.2", rock, (0.0, 0.8), 15)
    heavy, heavy_poses, _ = drive("2.0,0.75,1.2", rock, (0.0, 0.8), 15)
    assert light_poses[-1, 0] - heavy_poses[-1, 0] > 0.8  # m further after 1.5 s from rest
    light.reset(-6.0, 0.0)
    heavy.reset(-6.0, 0.0)
    assert heavy.suspension().mean() > 3 * light.suspension().mean()


def test_mass_shows_on_a_slope_and_in_stopping(rock):
    # No speed loop hides the mass: on a 15 degree climb the heavy car tops out far slower, and from
    # the same speed it rolls further before it stops.
    hill = slope(15.0)
    climb = {m: drive(f"{m},0.75,1.2", hill, (0.0, 1.0), 25)[2][-5:, 7].mean() for m in (0.5, 2.0)}
    assert climb[0.5] > 1.3 * climb[2.0] > 0
    stops = {}
    for m in (0.5, 2.0):
        sim = VehicleSim(VehicleConfig.parse(f"{m},0.75,1.2"), rock, PATCH)
        sim.reset(-6.0, 0.0, 0.0, speed=3.0)
        for _ in range(30):
            sim.step(np.array([0.0, 0.0]))
        assert abs(sim.state()[7]) < 0.01  # the brake holds it
        stops[m] = sim.pose()[0] + 6.0
    assert stops[2.0] > 1.2 * stops[0.5] > 0.3


def test_start_speed_rolls_without_slip(rock):
    sim = VehicleSim(VehicleConfig.parse(NOMINAL), rock, PATCH)
    sim.reset(-6.0, 0.0, 0.0, speed=2.0)
    assert sim.longitudinal_speed() == pytest.approx(2.0, rel=1e-3)
    np.testing.assert_allclose(sim.wheel_speeds(), 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="start speed"):
        sim.reset(0.0, 0.0, 0.0, speed=9.0)


def test_no_contact_chatter_in_a_steady_turn(rock):
    sim, _, states = drive(NOMINAL, rock, (0.5, 0.5), 40, start=(0.0, -3.0, 0.0))
    assert states[-1, 6] > 0.5  # turning
    assert sim.physics_steps == 40 * 25
    assert sim.contact_changes <= 0.05 * sim.physics_steps


def test_a_small_configuration_change_moves_the_trajectory_a_little(flat):
    # Smooth in every parameter: 1e-5 and 1e-4 of tyre friction move the end point in proportion.
    u = (0.5, 0.7)
    _, base, _ = drive(NOMINAL, flat, u, 30, start=(0.0, 0.0, 0.3))
    moved = [
        np.hypot(
            *(
                drive(f"1.25,{0.75 * (1 + eps)},1.2", flat, u, 30, start=(0.0, 0.0, 0.3))[1][-1, :2]
                - base[-1, :2]
            )
        )
        for eps in (1e-5, 1e-4)
    ]
    assert 0 < moved[0] < 1e-3
    assert moved[1] / moved[0] == pytest.approx(10.0, rel=0.3)


def test_softer_springs_sag_and_roll_more(rock):
    soft, soft_poses, _ = drive("1.25,0.75,0.6", rock, (0.5, 0.5), 30, start=(0.0, -3.0, 0.0))
    stiff, stiff_poses, _ = drive("1.25,0.75,1.8", rock, (0.5, 0.5), 30, start=(0.0, -3.0, 0.0))
    # Turning left, the body rolls out of the turn (positive roll).
    soft_roll, stiff_roll = soft_poses[-10:, 3].mean(), stiff_poses[-10:, 3].mean()
    assert soft_roll > 1.8 * stiff_roll > 0
    soft.reset(0.0, 0.0)
    stiff.reset(0.0, 0.0)
    assert soft.suspension().mean() == pytest.approx(3 * stiff.suspension().mean(), rel=0.1)


def test_grippier_tyres_corner_harder(rock):
    lateral = []
    for config in ("1.25,0.6,1.2", "1.25,0.9,1.2"):
        _, _, states = drive(config, rock, (1.0, 0.6), 30, start=(0.0, -3.0, 0.0))
        lateral.append(float(np.mean(states[-15:, 6] * states[-15:, 7])))  # m/s^2, yaw rate * speed
    assert lateral[1] > 1.3 * lateral[0] > 0


def test_mud_slips_more_than_rock(flat):
    results = {}
    for name in ("rock", "mud"):
        sim = VehicleSim(VehicleConfig.parse(NOMINAL), flat.with_uniform_class(name), PATCH)
        sim.reset(-6.0, 0.0)
        slip = []
        for _ in range(15):
            sim.step(np.array([0.0, 0.8]))
            slip.append(sim.wheel_speeds().mean() - sim.longitudinal_speed())  # m/s, rim minus ground speed
        mu = 0.75 * flat.spec.classes[flat.spec.class_index(name)].friction
        np.testing.assert_allclose(sim.model.pair_friction[:, :2], mu)
        results[name] = (float(np.mean(slip)), sim.pose()[0])
    assert results["mud"][0] > 0.5 > 3 * results["rock"][0]
    assert results["rock"][1] - results["mud"][1] > 0.5  # m further on rock after 1.5 s


def test_rollover_detection(rock):
    sim = VehicleSim(VehicleConfig.parse(NOMINAL), rock, PATCH)
    assert not sim.rolled_over
    sim.data.qpos[3:7] = [math.cos(math.pi / 2), math.sin(math.pi / 2), 0.0, 0.0]  # rolled 180 degrees
    mujoco.mj_forward(sim.model, sim.data)
    assert sim.rolled_over
