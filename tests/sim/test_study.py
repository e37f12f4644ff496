import json

import numpy as np
import pytest

from sim.study import COMPARISONS, Comparison, StudyResult, Track, divergence_study, plot
from sim.terrain import WorldSpec, generate
from vertiakd.config import preset

PATCH = preset("quick").patch


def test_config_effects_dwarf_the_one_micrometre_baseline(tmp_path):
    world = generate(WorldSpec(seed=2, difficulty="mid", size_m=14.0))
    baseline, mass = COMPARISONS[0], COMPARISONS[2]
    kept = []
    result = divergence_study(
        world, PATCH, trials=2, comparisons=(baseline, mass), horizons_s=(0.5, 1.5), on_trial=kept.append
    )
    assert result.trials == 2 and kept.count(True) == 2
    chaos, effect = result.distances(baseline), result.distances(mass)
    assert chaos.shape == effect.shape == (2, 2)
    assert chaos.max() < 1e-4 and effect[:, 1].min() > 0.2  # m
    light, heavy = result.arm_stats("mass 0.5"), result.arm_stats("mass 2.0")
    assert heavy["suspension_mm_mean"] > 2 * light["suspension_mm_mean"]

    summary = json.loads(json.dumps(result.to_json()))
    assert summary["world_id"] == world.spec.world_id and summary["trials"] == 2
    assert summary["divergence_m"]["mass 0.5 vs 2.0"]["1.5s"]["mean"] == pytest.approx(effect[:, 1].mean())
    assert set(summary["arms"]) == {"nominal", "nominal +1 um", "mass 0.5", "mass 2.0"}
    plot(result, tmp_path / "d.png")
    assert (tmp_path / "d.png").stat().st_size > 1000
    np.testing.assert_allclose(result.curves(mass)[:, 15], effect[:, 1])
    # Table I's pose MSE between the arms: an arm against itself scores 0, the 1 um twin next to nothing,
    # the mass extremes a visible share of the zero-motion error.
    same = Comparison("self", mass.a, mass.a)
    assert np.all(result.pose_mse(same, 15) == 0)
    zero = result.zero_motion_pose_mse("nominal", 15)
    assert zero.shape == (2,) and zero.min() > 0
    assert result.pose_mse(baseline, 15).max() < 1e-6 < result.pose_mse(mass, 15).min()
    assert summary["pose_mse"]["mass 0.5 vs 2.0"]["1.5s"] == pytest.approx(result.pose_mse(mass, 15).mean())
    assert summary["zero_motion_pose_mse"]["1.5s"] == pytest.approx(zero.mean())


def test_pose_mse_is_table_ones_metric_on_known_poses():
    result = StudyResult("w", 0, (0.2,), COMPARISONS[:1])
    a = np.zeros((3, 6))
    b = a.copy()
    b[1:, 0] = [1.0, 2.0]  # x: 1 m then 2 m ahead
    b[1:, 5] = [0.5, 2 * np.pi - 0.5]  # yaw: +0.5 rad, then -0.5 rad once wrapped
    result.tracks = {
        "nominal": [Track(a, np.zeros((3, 4)), np.zeros(3), np.zeros(3))],
        "nominal +1 um": [Track(b, np.zeros((3, 4)), np.zeros(3), np.zeros(3))],
    }
    expected = (1.0 + 0.25 + 4.0 + 0.25) / (2 * 6)
    assert result.pose_mse(COMPARISONS[0], 2) == pytest.approx([expected])
    assert result.zero_motion_pose_mse("nominal +1 um", 2) == pytest.approx([expected])


def test_trials_that_leave_the_map_are_redrawn_then_refused():
    tiny = generate(WorldSpec(seed=1, difficulty="flat", size_m=4.0))
    with pytest.raises(RuntimeError, match="drove off the map"):
        divergence_study(tiny, PATCH, trials=1, comparisons=COMPARISONS[:1], horizons_s=(2.0,))
