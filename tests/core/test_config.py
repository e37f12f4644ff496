import numpy as np
import pytest

from vertiakd.config import CONFIG_RANGES, ConfigRangeError, VehicleConfig, preset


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
