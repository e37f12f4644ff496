import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.env import VehicleSim
from sim.study import (
    KINDS,
    NOMINAL,
    DivergenceStudy,
    Perturbation,
    WorldResult,
    build_sims,
    check_inputs,
    decade_ratios,
    divergence_study,
    drive_arms,
    linear_counts,
)
from sim.terrain import WorldSpec, generate
from sim.vehicle import SIMULATOR
from vertiakd.cli import app
from vertiakd.config import DT, VehicleConfig, preset
from vertiakd.exploration import SinusoidalExploration

PATCH = preset("quick").patch
SMALL = dict(kinds=("yaw", "speed", "mass_scale"), magnitudes=(1e-3, 1e-6, 1e-5), steps=24)


@pytest.fixture(scope="module")
def flat():
    return generate(WorldSpec(seed=0, difficulty="flat", size_m=16.0))


@pytest.fixture(scope="module")
def study(flat):
    return divergence_study([flat], PATCH, trials=2, seed=0, **SMALL)


def test_a_zero_perturbation_retraces_the_nominal_path_exactly(flat):
    signal = SinusoidalExploration.sample(np.random.default_rng(0))
    commands = np.array([signal.command(k * DT) for k in range(20)])
    # A perturbed arm first, so that the zero arms reuse simulators another start has just driven.
    perturbations = [Perturbation("yaw", 1e-3), *(Perturbation(kind, 0.0) for kind in KINDS)]
    sims = build_sims(flat, PATCH, NOMINAL, perturbations)
    paths, _ = drive_arms(sims, NOMINAL, perturbations, 0.3, 1.0, commands)
    assert paths.shape == (1 + len(perturbations), 21, 2)
    assert np.abs(paths[1, -1] - paths[0, -1]).max() > 1e-6  # the yaw arm moved, so the rest can fail
    np.testing.assert_array_equal(paths[2:], np.broadcast_to(paths[0], paths[2:].shape))
    fresh, _ = drive_arms({NOMINAL: VehicleSim(NOMINAL, flat, PATCH)}, NOMINAL, [], 0.3, 1.0, commands)
    np.testing.assert_array_equal(fresh[0], paths[0])


@pytest.mark.slow
def test_distances_grow_with_the_magnitude_on_flat(study):
    (w,) = study.worlds
    assert study.magnitudes == (1e-6, 1e-5, 1e-3)  # sorted
    assert w.curves.shape == (3, 3, 2, 25) and w.end.shape == (3, 3, 2)
    assert (w.end > 0).all() and (np.diff(w.end, axis=1) > 0).all()
    # The same draws on every arm: the smallest step's 10x growth holds on this smooth, flat world.
    assert (linear_counts(w.end, study.magnitudes)[:, 0] == 2).all()
    assert w.exploration_contacts.shape == (2,) and w.steady_turn_contacts >= 0


@pytest.mark.slow
def test_the_same_seed_gives_identical_json_and_another_seed_other_draws(flat, study):
    again = divergence_study([flat], PATCH, trials=2, seed=0, **SMALL)
    assert json.dumps(again.to_json()) == json.dumps(study.to_json())
    other = divergence_study([flat], PATCH, trials=1, seed=1, kinds=("yaw",), magnitudes=(1e-3,), steps=4)
    assert other.worlds[0].start_yaw[0] != study.worlds[0].start_yaw[0]


def test_linearity_counts_on_synthetic_distances():
    # (K=1, M=3, N=6) per trial: 10x twice; 10x then 40x; 3x then 10x; 3.4x then 29.4x, just inside the
    # factor 3; 0 then 1 (inf); 0 throughout (nan).
    d = np.array([[[1, 1, 1, 3, 0, 0], [10, 10, 3, 10.2, 1, 0], [100, 400, 30, 300, 10, 0]]], dtype=float)
    ratios = decade_ratios(d)
    assert ratios.shape == (1, 2, 6) and np.isinf(ratios[0, 0, 4]) and np.isnan(ratios[0, 0, 5])
    np.testing.assert_array_equal(linear_counts(d, (1e-6, 1e-5, 1e-4)), [[3, 4]])
    # The expected growth is the magnitude ratio: for x2, growth by 2 and 3 is linear, by 10 not.
    np.testing.assert_array_equal(linear_counts(np.array([[[1, 1, 1], [2, 3, 10]]]), (1e-6, 2e-6)), [[2]])


def _world(difficulty: str, end: np.ndarray, steady: float) -> WorldResult:
    n = end.shape[-1]
    curves = np.stack([np.zeros_like(end), end], axis=-1)
    return WorldResult(
        f"w-{difficulty}", difficulty, curves, list(range(n)), [0.0] * n, np.zeros(n), steady, 0
    )


def test_targets_hold_each_world_to_its_thresholds():
    n = 12
    end = np.ones((2, 3, n)) * np.array([1e-6, 1e-5, 1e-3])[:, None]  # (yaw, mass_scale) x magnitudes
    end[1, 1, :3] = 2e-6  # mass_scale: 9 of 12 trials linear 1e-6 -> 1e-5, yaw all 12
    flat, high = end.copy(), end.copy()
    flat[1, 2], high[1, 2] = 0.06, 0.15  # m, median at 1e-3: above 5 cm, below 0.2 m
    worlds = [_world("flat", flat, 10.0), _world("high", high, 60.0)]
    study = DivergenceStudy(NOMINAL, ("yaw", "mass_scale"), (1e-6, 1e-5, 1e-3), 0, 1, 1.0, worlds)
    got = {(t["world"], t["target"].split(":")[0]): (t["measured"], t["pass"]) for t in study.targets}
    assert got == {
        ("w-flat", "mass_scale x (1 + 0.001)"): (pytest.approx(0.06), False),
        ("w-flat", "yaw"): (12, True),
        ("w-flat", "mass_scale"): (9, False),
        ("w-flat", "steady turn"): (10.0, True),
        ("w-high", "mass_scale x (1 + 0.001)"): (pytest.approx(0.15), True),
        ("w-high", "steady turn"): (60.0, False),
    }  # no distance target for yaw, no linearity target on high
    assert study.to_json()["targets_passed"] is False


@pytest.mark.parametrize(
    ("magnitudes", "kinds", "vehicle", "message"),
    [
        ((0.0,), KINDS, NOMINAL, r"magnitudes must lie in \(0, 0.1\], got 0"),
        ((float("nan"), 1e-3), KINDS, NOMINAL, "magnitudes must lie in .*got nan, 0.001"),
        ((1e-3, 1e-3), KINDS, NOMINAL, "magnitudes must be distinct"),
        ((1e-3,), ("yaw", "mass"), NOMINAL, "kinds must be distinct entries of yaw, speed"),
        ((1e-3,), KINDS, VehicleConfig.parse("4,0.75,1.2"), r"mass_scale x \(1 \+ 0.001\): .*outside"),
    ],
)
def test_inputs_the_study_cannot_use_are_refused(magnitudes, kinds, vehicle, message):
    with pytest.raises(ValueError, match=message):
        check_inputs(vehicle, magnitudes, kinds, 1.0)


def test_the_cli_refuses_a_bad_magnitude_or_world_with_exit_2(flat, tmp_path):
    for args, message in (
        (["--magnitude", "0.5"], "magnitudes must lie in (0, 0.1], got 0.5"),
        (["--world", "1:steep"], "world must be SEED:DIFFICULTY"),
        (["--world", "1:flat", "--world", "1:flat"], "each --world once"),
    ):
        result = CliRunner().invoke(app, ["study", "divergence", *args, "--out", str(tmp_path)])
        assert result.exit_code == 2 and message in " ".join(result.output.split()), result.output
    assert not any(tmp_path.iterdir())
    with pytest.raises(ValueError, match="worlds must be distinct"):
        divergence_study([flat, flat], PATCH, trials=1)


@pytest.mark.slow
def test_json_report_and_plot(study, tmp_path):
    doc = json.loads(json.dumps(study.to_json(), allow_nan=False))
    assert doc["simulator"] == SIMULATOR and doc["vehicle"] == NOMINAL.model_dump()
    assert doc["trials"] == 2 and doc["seed"] == 0 and doc["magnitudes"] == [1e-6, 1e-5, 1e-3]
    world = doc["worlds"][study.worlds[0].world_id]
    assert world["distance_m"]["mass_scale"]["0.001"]["trials"] == study.worlds[0].end[2, 2].tolist()
    assert len(world["distance_m"]["yaw"]["1e-06"]["median_curve"]) == 25
    assert world["decade_ratios"]["speed"]["1e-06->1e-05"]["linear_trials"] == 2
    assert [t["world"] for t in doc["targets"]] == [study.worlds[0].world_id] * len(doc["targets"])

    report = study.report()
    assert SIMULATOR in report and "| mass_scale |" in report and "## Targets" in report
    assert report.count("PASS") + report.count("FAIL") == len(doc["targets"])
    study.plot(tmp_path / "d.png")
    assert (tmp_path / "d.png").stat().st_size > 1000


def test_trials_that_leave_the_map_are_redrawn_then_refused():
    tiny = generate(WorldSpec(seed=1, difficulty="flat", size_m=4.0))
    with pytest.raises(RuntimeError, match="drove off the map"):
        divergence_study([tiny], PATCH, trials=1, kinds=("yaw",), magnitudes=(1e-3,), steps=20)
