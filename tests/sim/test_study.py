import json

import numpy as np
import pytest

from sim.study import COMPARISONS, divergence_study, plot
from sim.terrain import WorldSpec, generate
from vertiakd.config import preset

PATCH = preset("quick").patch


def test_config_effects_dwarf_the_one_micrometre_baseline(tmp_path):
    world = generate(WorldSpec(seed=2, difficulty="mid", size_m=14.0))
    baseline, mass = COMPARISONS[0], COMPARISONS[1]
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


def test_trials_that_leave_the_map_are_redrawn_then_refused():
    tiny = generate(WorldSpec(seed=1, difficulty="flat", size_m=4.0))
    with pytest.raises(RuntimeError, match="drove off the map"):
        divergence_study(tiny, PATCH, trials=1, comparisons=COMPARISONS[:1], horizons_s=(2.0,))
