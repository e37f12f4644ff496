import json

import numpy as np
import pytest

from sim.surface import smooth
from sim.terrain import World, generate, slope_deg
from sim.world_spec import DEFAULT_CLASSES, RELIEF, WorldFormatError, WorldSpec


@pytest.fixture(scope="module")
def high() -> World:
    return generate(WorldSpec.parse("3:high"))


def test_parse_names_and_ids():
    spec = WorldSpec.parse(" 3 : high ")
    assert (spec.seed, spec.difficulty) == (3, "high")
    assert spec.world_id == "w3-high"
    assert spec.cells == 513 and spec.size_m >= 20 and spec.resolution == 0.05
    other = WorldSpec(seed=3, difficulty="high", class_patch_m=5.0)
    assert other.world_id.startswith("w3-high-") and other.world_id != spec.world_id
    assert other.world_id == WorldSpec(seed=3, difficulty="high", class_patch_m=5.0).world_id


@pytest.mark.parametrize("text", ["", "3", "high", "3:extreme", "-1:low", "3:high:1", "x:mid", "3.5:low"])
def test_parse_refuses_bad_text(text):
    with pytest.raises(ValueError, match="SEED:DIFFICULTY"):
        WorldSpec.parse(text)


def test_spec_refuses_inconsistent_fields():
    with pytest.raises(ValueError, match="obstacle_class"):
        WorldSpec(seed=1, difficulty="low", obstacle_class="lava")
    with pytest.raises(ValueError, match="distinct"):
        WorldSpec(seed=1, difficulty="low", classes=(DEFAULT_CLASSES[0], DEFAULT_CLASSES[0]))


def test_spec_file_round_trip_and_refusals(tmp_path):
    spec = WorldSpec(seed=9, difficulty="mid", size_m=20.0)
    path = tmp_path / "w.json"
    spec.save(path)
    assert WorldSpec.load(path) == spec

    raw = json.loads(path.read_text())
    raw["format_version"] = 2
    path.write_text(json.dumps(raw))
    with pytest.raises(WorldFormatError, match="format_version 2 is not supported"):
        WorldSpec.load(path)

    path.write_text(json.dumps({"seed": 1, "difficulty": "low"}))
    with pytest.raises(WorldFormatError, match="not a world spec"):
        WorldSpec.load(path)
    path.write_text("{not json")
    with pytest.raises(WorldFormatError, match="not JSON"):
        WorldSpec.load(path)
    raw["format_version"] = 1
    raw["colour"] = "red"
    path.write_text(json.dumps(raw))
    with pytest.raises(WorldFormatError, match="colour"):
        WorldSpec.load(path)


def test_same_spec_gives_identical_maps(high):
    again = generate(WorldSpec.parse("3:high"))
    for name in ("elevation", "classes", "rgb"):
        np.testing.assert_array_equal(getattr(high, name), getattr(again, name), err_msg=name)
    other = generate(WorldSpec.parse("4:high"))
    assert not np.array_equal(high.elevation, other.elevation)
    assert not np.array_equal(high.classes, other.classes)


def test_four_classes_present_and_painted(high):
    fractions = np.bincount(high.classes.ravel(), minlength=len(DEFAULT_CLASSES)) / high.classes.size
    assert len(DEFAULT_CLASSES) >= 4 and (fractions > 0.1).all()
    assert len({c.friction for c in DEFAULT_CLASSES}) == len(DEFAULT_CLASSES)
    for index, cls in enumerate(DEFAULT_CLASSES):
        pixels = high.rgb[high.classes == index].astype(np.float64)
        np.testing.assert_allclose(pixels.mean(axis=0), cls.rgb, atol=6, err_msg=cls.name)
        assert pixels.std(axis=0).min() > 5, f"{cls.name} has no texture"


def test_rocks_and_boulders_are_rock(high):
    rock = high.spec.class_index("rock")
    bumps = high.elevation - smooth(high.elevation.astype(np.float64), 0.5, high.resolution)
    overall = (high.classes == rock).mean()
    assert (high.classes[bumps > 0.05] == rock).mean() > 2 * overall


@pytest.mark.parametrize("difficulty", ["low", "mid", "high"])
def test_slopes_bounded_per_difficulty(difficulty):
    world = generate(WorldSpec(seed=1, difficulty=difficulty))
    # Slope at the vehicle's scale: rocks and ledges are obstacles, not slopes.
    broad = slope_deg(smooth(world.elevation.astype(np.float64), 0.5, world.resolution), world.resolution)
    limit = RELIEF[difficulty].max_slope_deg
    assert 0.7 * limit <= broad.max() <= limit


def test_flat_world_and_start_clearing(high):
    flat = generate(WorldSpec.parse("0:flat"))
    assert np.ptp(flat.elevation) == 0.0
    ticks = high.origin[0] + np.arange(high.spec.cells) * high.resolution
    xs, ys = np.meshgrid(ticks, ticks)
    clearing = np.hypot(xs, ys) <= high.spec.start_clear_m
    assert np.ptp(high.elevation[clearing]) < 1e-6
    assert np.ptp(high.elevation) > 0.5


def test_lookups_follow_the_map_convention(high):
    i, j = 300, 120  # row follows +y, column +x
    x, y = high.origin[0] + j * high.resolution, high.origin[1] + i * high.resolution
    assert high.class_at(x + 0.01, y - 0.01) == high.classes[i, j]
    assert high.contains(12.0, -12.0) and not high.contains(12.0, 0.0, margin=1.0)
    grid = high.grid_map()
    assert grid is high.grid_map() and grid.shape == high.elevation.shape


def test_maps_round_trip_and_refuse_other_worlds(tmp_path, high):
    high.save_maps(tmp_path / "m.npz")
    high.spec.save(tmp_path / "s.json")
    loaded = World.load(tmp_path / "s.json", tmp_path / "m.npz")
    np.testing.assert_array_equal(loaded.elevation, high.elevation)
    np.testing.assert_array_equal(loaded.rgb, high.rgb)
    with pytest.raises(WorldFormatError, match="belong to world w3-high"):
        World.load(WorldSpec.parse("4:high"), tmp_path / "m.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(WorldFormatError, match="not a world map file"):
        World.load(high.spec, tmp_path / "bad.npz")


def test_world_refuses_bad_maps(high):
    with pytest.raises(WorldFormatError, match="elevation must be"):
        World(high.spec, high.elevation[:-1], high.classes, high.rgb, high.origin)
    classes = high.classes.copy()
    classes[0, 0] = 7
    with pytest.raises(WorldFormatError, match="index 7"):
        World(high.spec, high.elevation, classes, high.rgb, high.origin)


def test_uniform_class_variant_keeps_the_relief(high):
    mud = high.with_uniform_class("mud")
    assert mud.elevation is high.elevation
    assert (mud.classes == high.spec.class_index("mud")).all()
    np.testing.assert_allclose(mud.rgb.reshape(-1, 3).mean(axis=0), DEFAULT_CLASSES[3].rgb, atol=3)
    with pytest.raises(ValueError, match="unknown surface class 'lava'"):
        high.with_uniform_class("lava")


def test_wheel_surface_rests_a_sphere_on_the_terrain():
    spec = WorldSpec(seed=0, difficulty="flat", size_m=4.0)
    flat = generate(spec)
    elevation = flat.elevation.copy()
    elevation[38:43, 38:43] = 0.1  # a 0.2 m square ledge centred on (x, y) = (0, 0)
    ledge = World(spec, elevation, flat.classes, flat.rgb, flat.origin)
    radius = 0.06
    far = flat.wheel_surface(radius, 0.05).query(np.array([[1.0, -1.0]]))
    np.testing.assert_allclose(far[:, :3], [[radius, 0.0, 0.0]], atol=1e-9)
    top, side, away = ledge.wheel_surface(radius, 0.05).query(np.array([[0.0, 0.0], [0.15, 0.0], [0.5, 0.0]]))
    assert top[0] == pytest.approx(0.1 + radius, abs=1e-3)
    assert radius + 0.01 < side[0] < top[0] - 0.01 and side[1] < -0.5  # off the ledge's +x edge it falls away
    np.testing.assert_allclose(away[:3], [radius, 0.0, 0.0], atol=1e-5)


def test_wheel_surface_friction_blends_across_a_class_boundary():
    spec = WorldSpec(seed=0, difficulty="flat", size_m=4.0)
    flat = generate(spec)
    classes = np.full_like(flat.classes, spec.class_index("rock"))
    classes[:, : spec.cells // 2] = spec.class_index("mud")  # mud for x < 0, rock beyond
    half = World(spec, flat.elevation, classes, flat.rgb, flat.origin)
    xs = np.linspace(-0.5, 0.5, 1001)  # 1 mm apart across the boundary at x = 0
    mu = half.wheel_surface(0.06, 0.05).query(np.stack([xs, np.zeros_like(xs)], axis=1))[:, 3]
    rock, mud = (spec.classes[spec.class_index(n)].friction for n in ("rock", "mud"))
    assert mu[0] == pytest.approx(mud, abs=1e-3) and mu[-1] == pytest.approx(rock, abs=1e-3)
    assert (np.diff(mu) >= -1e-5).all()  # monotone (up to the FFT blur's ringing), no jump
    assert np.abs(np.diff(mu)).max() < 0.02 * (rock - mud)
    with pytest.raises(ValueError, match="positive"):
        half.wheel_surface(0.06, 0.0)
