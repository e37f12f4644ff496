import numpy as np
import pytest

from vertiakd.config import (
    CONFIG_RANGES,
    ConfigRangeError,
    StuckRule,
    VehicleConfig,
    is_vehicle_id,
    preset,
    with_overrides,
)


def test_parse_normalise_and_range_check():
    c = VehicleConfig.parse("0.5, 0.9, 1.2")
    np.testing.assert_allclose(c.normalized(), [0.0, 1.0, 0.5])
    assert c.require_simulable() is c and c.out_of_range() == []
    # Outside the training ranges but simulable: named by out_of_range, accepted by the simulator.
    novel = VehicleConfig.parse("3,0.3,0.4")
    assert novel.require_simulable() is novel
    assert [p.split("=")[0] for p in novel.out_of_range()] == ["mass_scale", "tire_friction", "spring_scale"]
    with pytest.raises(ConfigRangeError, match=r"simulator supports: tire_friction=1.6 outside \[0.2, 1.5\]"):
        VehicleConfig.parse("1,1.6,1").require_simulable()
    with pytest.raises(ValueError, match="3 comma-separated"):
        VehicleConfig.parse("1,2")
    with pytest.raises(ValueError, match="not numeric"):
        VehicleConfig.parse("a,b,c")
    with pytest.raises(ValueError):
        VehicleConfig(mass_scale=float("nan"), tire_friction=0.7, spring_scale=1.0)


def test_presets_are_distinct_and_hashed():
    quick, paper = preset("quick"), preset("paper")
    assert quick.patch.size < paper.patch.size == 128
    assert paper.autoencoder.feature_shape == (18, 16, 16)
    assert paper.encoder.max_iters == 100_000 and paper.function_encoder.steps == 2000
    assert quick.digest == preset("quick").digest != paper.digest
    changed = quick.model_copy(update={"seed": 1})
    assert changed.digest != quick.digest
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
    assert set(CONFIG_RANGES) == {"mass_scale", "tire_friction", "spring_scale"}


def test_overrides_set_nested_values_and_name_the_bad_assignment():
    quick = preset("quick")
    changed = with_overrides(
        quick,
        ["seed=3", "function_encoder.steps=1200", "function_encoder.history=0", 'collect.worlds=["4:low"]'],
    )
    assert (
        changed.seed == 3 and changed.function_encoder.steps == 1200 and changed.function_encoder.history == 0
    )
    assert changed.collect.worlds == ("4:low",) and changed.digest != quick.digest
    assert quick.function_encoder.steps == 3000  # the preset itself is untouched
    assert with_overrides(quick, []) == quick
    with pytest.raises(
        ValueError, match=r"'function_encoder.histroy=0': the preset has no function_encoder.histroy"
    ):
        with_overrides(quick, ["function_encoder.histroy=0"])
    with pytest.raises(ValueError, match="the preset has no seed.x"):
        with_overrides(quick, ["seed.x=1"])
    with pytest.raises(ValueError, match="must read SECTION.FIELD=VALUE"):
        with_overrides(quick, ["function_encoder.steps"])
    with pytest.raises(
        ValueError, match="function_encoder.history: Input should be greater than or equal to 0"
    ):
        with_overrides(quick, ["function_encoder.history=-1"])
    with pytest.raises(ValueError, match="function_encoder.steps: Input should be a valid integer"):
        with_overrides(quick, ["function_encoder.steps=many"])


@pytest.mark.parametrize("vehicle_id", ["a", "veh-1", "V.2_x", "9" * 64])
def test_vehicle_ids_of_the_one_rule_pass(vehicle_id):
    assert is_vehicle_id(vehicle_id)


@pytest.mark.parametrize(
    "vehicle_id", ["", ".", "..", "-a", "a/b", "a*", "a$", "a b", "veh\n", "9" * 65, 7, None]
)
def test_anything_else_is_no_vehicle_id(vehicle_id):
    assert not is_vehicle_id(vehicle_id)


def test_the_stuck_rule_needs_both_too_little_motion_and_a_command_to_move():
    rule = StuckRule()
    assert rule.is_stuck(0.1, 1.0)
    assert not rule.is_stuck(0.3, 1.0)  # moved enough
    assert not rule.is_stuck(0.1, 0.2)  # told to stand still
    assert rule.is_stuck(0.0, rule.command_mps) and not rule.is_stuck(rule.distance_m, 5.0)
    # A vehicle pivoting on the spot turns: it is not stuck (a car passes no rotation and is).
    assert not rule.is_stuck(0.05, 1.0, turned_rad=1.0) and rule.is_stuck(0.05, 1.0, turned_rad=0.1)
