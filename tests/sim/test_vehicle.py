import itertools

import mujoco
import numpy as np
import pytest

from sim.env import VehicleSim
from sim.terrain import World, WorldSpec, generate
from sim.vehicle import WHEELS, build_mjcf, build_model, default_config, sprung_mass, total_mass
from vertiakd.config import CONFIG_FIELDS, CONFIG_RANGES, SIM_RANGES, ConfigRangeError, VehicleConfig, preset

PATCH = preset("quick").patch


@pytest.fixture(scope="module")
def rough() -> World:
    return generate(WorldSpec(seed=2, difficulty="high", size_m=8.0))


@pytest.mark.parametrize("corner", list(itertools.product(*(CONFIG_RANGES[f] for f in CONFIG_FIELDS))))
def test_builds_for_every_corner_of_the_config_box(corner, rough):
    vehicle = VehicleConfig.from_array(corner)
    params = default_config()
    model = mujoco.MjModel.from_xml_string(build_mjcf(vehicle, rough))
    chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    assert model.body_mass[chassis] == pytest.approx(sprung_mass(vehicle, params))
    # mass_scale scales the whole car as a payload would; the unsprung parts keep their mass.
    assert model.body_subtreemass[chassis] == pytest.approx(total_mass(vehicle, params))
    assert total_mass(vehicle, params) == pytest.approx(
        vehicle.mass_scale * total_mass(VehicleConfig.parse("1,0.75,1"), params)
    )
    for name in WHEELS:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"susp_{name}")
        assert model.jnt_stiffness[joint] == pytest.approx(params.spring_stiffness * vehicle.spring_scale)
        pair = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PAIR, f"tyre_{name}")
        assert model.pair_friction[pair, 0] == pytest.approx(vehicle.tire_friction)
    assert model.nu == 6  # two steering servos and four wheel drives


@pytest.mark.parametrize("corner", list(itertools.product(*(SIM_RANGES[f] for f in CONFIG_FIELDS))))
def test_drives_every_corner_of_the_simulator_ranges(corner, rough):
    # Novel vehicles may lie outside the training ranges: the simulator must still give finite,
    # physical states at the extremes it accepts (the heaviest, softest car sits on its travel stops).
    sim = VehicleSim(VehicleConfig.from_array(corner), rough, PATCH)
    start = sim.pose()
    for k in range(30):
        sim.step(np.array([0.6 * np.sin(k / 5), 0.8]))
        assert np.isfinite(sim.state()).all() and np.isfinite(sim.pose()).all()
        # MuJoCo's joint limits are soft: impacts overshoot them by up to ~6 mm inside the training
        # ranges too, and under MuJoCo 4.2.0 the lightest, stiffest, grippiest car rebounds 16 mm past
        # its droop stop; a blow-up would leave the travel by far more.
        travel = sim.suspension()
        assert (travel >= -0.025).all() and (travel <= default_config().suspension_travel + 0.025).all()
    assert np.hypot(*(sim.pose()[:2] - start[:2])) > 0.5  # it drove


@pytest.mark.parametrize(
    ("values", "field"),
    [
        ((0.2, 0.75, 1.2), "mass_scale"),
        ((1.0, 1.6, 1.2), "tire_friction"),
        ((1.0, 0.75, 4.0), "spring_scale"),
    ],
)
def test_refuses_configs_outside_the_simulator_ranges(values, field, rough):
    with pytest.raises(ConfigRangeError, match=f"simulator supports: {field}=.* outside"):
        VehicleSim(VehicleConfig.from_array(values), rough, PATCH)


def test_heightfield_reproduces_the_elevation(rough):
    model = build_model(VehicleConfig.parse("1,0.75,1.2"), rough)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    zmin = float(rough.elevation.min())
    heights = zmin + model.hfield_data.reshape(rough.elevation.shape) * model.hfield_size[0, 2]
    np.testing.assert_allclose(heights, rough.elevation, atol=1e-5)
    # Rows follow +y and columns +x, as in the world maps: cast rays down onto a few cells.
    terrain = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "terrain")
    for i, j in [(10, 140), (70, 120), (150, 20)]:  # away from the car at (0, 0)
        x, y = rough.origin[0] + j * rough.resolution, rough.origin[1] + i * rough.resolution
        geomid = np.zeros(1, dtype=np.int32)
        top = np.array([x, y, 5.0])
        geomgroup = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # group 0 only: the terrain
        dist = mujoco.mj_ray(model, data, top, np.array([0.0, 0.0, -1.0]), geomgroup, 1, -1, geomid)
        assert geomid[0] == terrain
        assert 5.0 - dist == pytest.approx(float(rough.elevation[i, j]), abs=1e-4)
