"""`vertiakd eval prediction` on the tiny library: one novel vehicle, one short world, 16-step windows."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from sim.terrain import WorldSpec
from tests.tiny import TINY_VEHICLES, tiny_preset
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.config import VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.experiments.prediction import (
    MODES,
    PredictionSettings,
    evaluate_vehicle,
    held_out_choice,
    horizon_diagnosis,
    minute_trajectories,
    nearest_training_vehicle,
    run_prediction,
    scratch_groups,
    shorter_horizons,
    split_episodes,
    training_vehicles,
)
from vertiakd.fe_training import TrajectorySegments
from vertiakd.prior import PriorEngine

# Heavier than any training vehicle: Table I takes configurations outside the training ranges too.
NOVEL = VehicleConfig.parse("2.4,0.7,1.0")
SETTINGS = PredictionSettings.from_preset(
    tiny_preset(),
    horizon=16,
    adapt_minutes=0.4,
    scratch_trajectories=12,
    heldout_windows=6,
    scratch_steps=2,
    scratch_seeds=2,
    minutes=3.0,
    episode_seconds=20.0,
    path_windows=2,
)

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def table(tiny_library, tmp_path_factory):
    _, bundle_dir = tiny_library
    out = tmp_path_factory.mktemp("eval_prediction")
    # One torch thread, as the command runs: two contending threads make these small batches crawl.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = run_prediction(bundle_dir, [NOVEL], out, SETTINGS, [WorldSpec.parse("1:low")])
    finally:
        torch.set_num_threads(threads)
    return out, results


def _floats(node):
    if isinstance(node, dict):
        for v in node.values():
            yield from _floats(v)
    elif isinstance(node, list):
        for v in node:
            yield from _floats(v)
    elif isinstance(node, float):
        yield node


def test_outputs_hold_every_model_and_finite_numbers(table, tiny_library):
    out, results = table
    for name in ("error_vs_horizon.png", "paths.png", "latent.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "results.json").read_text()) == results
    (vehicle,) = results["vehicles"]
    k = Bundle.open(tiny_library[1]).document("descriptors")["k"]
    expected = {f"vertiakd/{m}/{s}" for m in "cu" for s in ("trajectories", "minute")}
    expected |= {f"descriptor{i}" for i in range(k)}
    seed1 = f"scratch/seed{SETTINGS.seed + 1}"
    expected |= {"scratch", seed1, "fleet_mean", "own_alpha", "oracle_alpha", "oracle_eqn2", "zero_motion"}
    expected |= {"nearest_vehicle", "adapt_eqn2", "adapt_eqn2_centred"}
    assert set(vehicle["models"]) == expected
    # Eqn. 2 on three trajectories, its ridge pulled towards alpha_prior, lies between the two.
    prior = np.array(vehicle["priors"]["trajectories/c"]["alpha_prior"])
    plain, centred = (np.array(vehicle["models"][k]["alpha"]) for k in ("adapt_eqn2", "adapt_eqn2_centred"))
    assert np.linalg.norm(centred - prior) < np.linalg.norm(plain - prior)
    assert "Nearest training vehicle's descriptors" in vehicle["models"]["nearest_vehicle"]["label"]
    for a in vehicle["acceptance"].values():
        assert a["retained_count"] >= 1 and a["retained_mse_spread"] >= 1.0
        assert 1.0 <= a["retained_effective_number"] <= a["retained_count"] + 1e-9
    for model in vehicle["models"].values():
        assert model["errors"]["windows"] == SETTINGS.heldout_windows
        per_window = model["pose_mse_per_window"]
        assert len(per_window) == SETTINGS.heldout_windows
        assert np.mean(per_window) == pytest.approx(model["errors"]["pose"]["mse"], rel=1e-9)
        assert len(model["errors"]["pose"]["step_mse"]) == SETTINGS.horizon
        assert set(model["pose_mse_by_world"]) == {"w1-low"} and len(model["one_step_r2"]) == 6
    # alpha = 0 predicts no motion at all: it cannot explain any forward displacement.
    assert vehicle["models"]["zero_motion"]["one_step_r2"][0] < 0
    assert vehicle["models"]["zero_motion"]["errors"]["forward_travel_ratio"] == 0
    assert vehicle["models"]["oracle_eqn2"]["errors"]["forward_travel_ratio"] > 0
    assert all(math.isfinite(v) for v in _floats(results))
    report = (out / "report.md").read_text()
    assert "From Scratch" in report and NOVEL.label() in report
    assert vehicle["out_of_training_range"] == ["mass_scale=2.4 outside [0.5, 2]"]
    assert "Outside the training ranges: mass_scale=2.4 outside [0.5, 2]" in report
    assert {"collect", "priors", "scratch_training", "coefficients", "evaluation"} <= set(vehicle["wall_s"])
    assert set(results["phases_s"]) == {"collect_and_prepare", "scratch_training_and_scoring"}
    assert f"({SETTINGS.workers} processes)" in report
    # From Scratch and the fleet-basis references get their alphas as the library does: Eqn. 2, refined.
    refinement = vehicle["coefficient_refinement"]
    assert set(refinement) == {"scratch", seed1, "own_alpha", "oracle_alpha"}
    # Each training seed trains its own From Scratch basis on the same data.
    training = vehicle["scratch_training"]
    assert {k: r["seed"] for k, r in training.items()} == {"scratch": SETTINGS.seed, seed1: SETTINGS.seed + 1}
    assert vehicle["models"]["scratch"]["alpha"] != vehicle["models"][seed1]["alpha"]
    assert "From Scratch, mean of 2 training seeds" in report
    assert "identification: Spearman(SWD, MSE)" in report
    for rec in refinement.values():
        assert rec["windows"] >= 1 and rec["pose_mse_refined"] <= rec["pose_mse_eqn2"]


def test_acceptance_is_also_judged_on_the_first_quarter_and_half_of_the_horizon(table):
    assert shorter_horizons(64) == (16, 32)
    assert shorter_horizons(SETTINGS.horizon) == (4, 8)
    assert shorter_horizons(2) == (1,) and shorter_horizons(1) == ()
    out, results = table
    vehicle = results["vehicles"][0]
    assert set(vehicle["acceptance_by_horizon"]) == {"4", "8"}
    for h, modes in vehicle["acceptance_by_horizon"].items():
        # Each model's error over its first h steps is its per-step pose curve averaged over those steps.
        early = {
            key: float(np.mean(np.asarray(m["errors"]["pose"]["step_mse"])[: int(h)]))
            for key, m in vehicle["models"].items()
        }
        for mode, a in modes.items():
            ours = early[f"vertiakd/{mode}/trajectories"]
            assert a["vertiakd_mse"] == pytest.approx(ours, rel=1e-6)
            retained = vehicle["priors"][f"trajectories/{mode}"]["retained"]
            assert a["best_retained_mse"] == pytest.approx(
                min(early[f"descriptor{k}"] for k in retained), rel=1e-6
            )
            assert a["vertiakd_beats_best_retained"] == (ours < a["best_retained_mse"])
            scratch = np.mean([early[k] for k in a["scratch_seed_mse"]])
            assert a["scratch_mse"] == pytest.approx(scratch, rel=1e-6)
        # Errors grow along the rollout, so the first steps hold less than the whole horizon.
        assert modes["c"]["vertiakd_mse"] < vehicle["acceptance"]["c"]["vertiakd_mse"]
    assert set(results["acceptance"]["by_horizon"]) == {"4", "8"}
    report = (out / "report.md").read_text()
    assert "Over the first 8 steps only:" in report and "- Over the first 4 steps: VertiAKD beats" in report
    # The every-model table gives each model's error over the first quarter of the horizon.
    assert "| first 4 |" in report
    for m in vehicle["models"].values():
        first = float(np.mean(np.asarray(m["errors"]["pose"]["step_mse"])[:4]))
        row = next(line for line in report.splitlines() if line.startswith(f"| {m['label']} | "))
        assert f" | {first:.4f} | " in row


def test_the_report_says_how_the_full_horizon_winner_travels_and_scores_early(table):
    out, results = table
    vehicle = results["vehicles"][0]
    report = (out / "report.md").read_text()
    assert f"- Why, over the full {SETTINGS.horizon} steps:" in report
    for mode, a in vehicle["acceptance"].items():
        d = horizon_diagnosis(vehicle, mode)
        best = vehicle["models"][f"descriptor{a['best_retained_descriptor']}"]
        assert d["early_horizon"] == 4
        assert d["travel"]["best_retained"] == pytest.approx(
            best["errors"]["forward_travel_ratio"], rel=1e-12
        )
        # From Scratch is the mean of its training seeds, as in the acceptance.
        seeds = [vehicle["models"][k]["errors"]["forward_travel_ratio"] for k in a["scratch_seed_mse"]]
        assert len(seeds) == SETTINGS.scratch_seeds and d["travel"]["scratch"] == pytest.approx(
            np.mean(seeds)
        )
        early_scratch = vehicle["acceptance_by_horizon"]["4"][mode]["scratch_mse"]
        assert d["early_mse"]["scratch"] == pytest.approx(early_scratch, rel=1e-6)
        # The first-quarter errors are those the acceptance over the first 4 steps judges.
        early = vehicle["acceptance_by_horizon"]["4"][mode]
        assert d["early_mse"]["vertiakd"] == pytest.approx(early["vertiakd_mse"], rel=1e-6)
        oracle = np.mean(np.asarray(vehicle["models"]["oracle_alpha"]["errors"]["pose"]["step_mse"])[:4])
        assert d["oracle_early_gain_over_vertiakd"] == pytest.approx(
            1 - oracle / early["vertiakd_mse"], rel=1e-6
        )
        line = next(x for x in report.splitlines() if x.startswith(f"  - {MODES[mode]}: forward travel"))
        assert f"VertiAKD {d['travel']['vertiakd']:.2f}" in line
        assert f"{100 * d['oracle_early_gain_over_vertiakd']:+.1f}% over VertiAKD" in line


def test_priors_from_trajectories_and_from_more_data(table):
    priors = table[1]["vehicles"][0]["priors"]
    for mode in "cu":
        few, more = priors[f"trajectories/{mode}"], priors[f"minute/{mode}"]
        # Each adaptation trajectory is its own episode: exactly one embedding window each.
        assert few["windows"] == SETTINGS.adapt_trajectories
        assert more["windows"] == minute_trajectories(SETTINGS, tiny_preset().encoder.window) > few["windows"]
        assert few["conditional"] == (mode == "c") and few["retained"]
        assert abs(sum(d["weight"] for d in more["descriptors"]) - 1) < 1e-9


def test_acceptance_matches_the_table(table):
    vehicle = table[1]["vehicles"][0]
    mse = {key: m["errors"]["pose"]["mse"] for key, m in vehicle["models"].items()}
    for mode, a in vehicle["acceptance"].items():
        retained = vehicle["priors"][f"trajectories/{mode}"]["retained"]
        assert a["best_retained_mse"] == min(mse[f"descriptor{k}"] for k in retained)
        assert a["vertiakd_beats_best_retained"] == (
            mse[f"vertiakd/{mode}/trajectories"] < a["best_retained_mse"]
        )
        # From Scratch is the mean of its training seeds, each a basis of its own.
        seeds = {"scratch": SETTINGS.seed, f"scratch/seed{SETTINGS.seed + 1}": SETTINGS.seed + 1}
        assert a["scratch_seed_mse"] == {k: mse[k] for k in seeds}
        assert a["scratch_mse"] == pytest.approx(np.mean([mse[k] for k in seeds]), rel=1e-9)
        assert a["scratch_beats_vertiakd"] == (a["scratch_mse"] < mse[f"vertiakd/{mode}/trajectories"])
        diff = a["scratch_minus_vertiakd"]
        assert diff["mean"] == pytest.approx(a["scratch_mse"] - a["vertiakd_mse"], rel=1e-6, abs=1e-9)
        diff = a["vertiakd_minus_best_retained"]
        assert diff["mean"] == pytest.approx(a["vertiakd_mse"] - a["best_retained_mse"], rel=1e-6, abs=1e-9)
        choice = a["best_retained_held_out_choice"]
        assert choice["gain_over_hindsight_best"] <= choice["gain_over_chosen_on_other_half"] + 1e-12
        assert diff["ci95_low"] <= diff["mean"] <= diff["ci95_high"]


def test_reference_alphas_do_not_depend_on_how_many_scratch_seeds_ran(table, tiny_library):
    # The same collected data with one From Scratch seed instead of two: every fleet-basis model, its
    # refinement draw included, comes out the same. The table trained its From Scratch bases in two worker
    # processes, this run trains its one here: on the same seed and thread count they are the same basis.
    out, results = table
    engine = PriorEngine.from_bundle(Bundle.open(tiny_library[1]))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = evaluate_vehicle(
            engine, "novel-0", NOVEL, out / "novel" / "novel-0", replace(SETTINGS, scratch_seeds=1)
        )
    finally:
        torch.set_num_threads(threads)
    two = results["vehicles"][0]["models"]
    assert f"scratch/seed{SETTINGS.seed + 1}" not in one.record["models"]
    for key in ("own_alpha", "oracle_alpha", "scratch", "fleet_mean", "vertiakd/c/trajectories"):
        assert one.record["models"][key]["alpha"] == two[key]["alpha"], key
    assert one.record["scratch_training"]["scratch"] == results["vehicles"][0]["scratch_training"]["scratch"]


def test_held_out_choice_separates_selection_luck_from_a_real_best():
    rng = np.random.default_rng(2)
    shared = rng.exponential(2.0, size=200)
    # Six descriptors equal in truth: the hindsight best beats an equal VertiAKD by selection alone, a choice
    # made on other windows does not, and it agrees with the hindsight one about as often as chance (1/6).
    equal = shared + rng.normal(0, 0.3, size=(6, 200))
    ours = shared + rng.normal(0, 0.3, size=200)
    luck = held_out_choice(equal, ours, seed=0)
    assert luck["gain_over_hindsight_best"] < luck["gain_over_chosen_on_other_half"] - 0.01
    assert abs(luck["gain_over_chosen_on_other_half"]) < 0.02
    assert luck["choice_agreement"] < 0.5
    # One descriptor truly better: it is chosen on either half, so both gains agree.
    real = equal.copy()
    real[3] -= 0.5
    clear = held_out_choice(real, ours, seed=0)
    assert clear["choice_agreement"] > 0.95
    assert clear["gain_over_chosen_on_other_half"] == pytest.approx(
        clear["gain_over_hindsight_best"], abs=0.005
    )
    assert held_out_choice(real, ours, seed=0) == clear  # seeded
    with pytest.raises(ValueError, match="W >= 4"):
        held_out_choice(real[:, :3], ours[:3], seed=0)


def test_split_keeps_evaluation_episodes_apart(table):
    out, results = table
    logs = Dataset.load(out / "novel" / "novel-0").logs
    h, w = SETTINGS.horizon, tiny_preset().encoder.window
    split = split_episodes(logs, window=w, horizon=h, adaptation=4, scratch=12, heldout=6, seed=SETTINGS.seed)

    def rows(starts, length):
        return (starts[:, None] + np.arange(length)).reshape(-1)

    ep = split.row_episode
    adapt, scratch, held = (
        set(ep[rows(split.adapt_starts, w)]),
        set(ep[rows(split.scratch_starts, h)]),
        set(ep[rows(split.eval_starts, h)]),
    )
    assert held and not held & adapt and not held & scratch and not adapt & scratch
    # One adaptation trajectory per episode, and every trajectory inside one episode.
    assert len(adapt) == len(split.adapt_starts) == 4
    for starts, length in ((split.eval_starts, h), (split.scratch_starts, h), (split.adapt_starts, w)):
        assert np.all(ep[starts] == ep[starts + length - 1])
    assert len(split.scratch_starts) <= 12 and len(split.eval_starts) <= 6
    # The run recorded its assignment: no episode has two roles.
    roles = results["vehicles"][0]["split"]["episodes"]
    keys = [(e["log"], e["episode"]) for refs in roles.values() for e in refs]
    assert len(keys) == len(set(keys))


def test_split_refuses_too_little_data(table):
    logs = Dataset.load(table[0] / "novel" / "novel-0").logs
    with pytest.raises(ValueError, match="collect more minutes"):
        split_episodes(logs, window=64, horizon=16, adaptation=10**4, scratch=1, heldout=1, seed=0)


def test_a_training_vehicle_is_refused(tiny_library, tmp_path):
    fleet = training_vehicles(Bundle.open(tiny_library[1]))
    assert set(fleet) == {v for v, _ in TINY_VEHICLES}
    with pytest.raises(ValueError, match="equals training vehicle"):
        nearest_training_vehicle(TINY_VEHICLES[0][1], fleet)
    assert nearest_training_vehicle(NOVEL, fleet)["normalized_distance"] > 0
    args = ["eval", "prediction", "--bundle", str(tiny_library[1]), "--out", str(tmp_path)]
    result = CliRunner().invoke(app, [*args, "--novel", "0.6,0.65,0.8"])
    assert result.exit_code == 2 and "equals training vehicle" in result.output


def test_from_scratch_trains_on_its_worlds_as_groups():
    n = 10
    worlds = ("w1",) * 5 + ("w2",) * 4 + ("w3",)
    segments = TrajectorySegments(
        x=torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, 2, 8),
        u=torch.zeros(n, 2, 2),
        x_next=torch.zeros(n, 2, 6),
        poses=torch.zeros(n, 2, 6),
        world_ids=worlds,
        elev=torch.zeros(n, 2, 1, 2, 2),
        sem=torch.zeros(n, 2, 1, 2, 2),
    )
    groups = scratch_groups(segments, least=4)
    assert sorted(groups) == ["w1", "w2"]  # w3's one segment joins the largest world's group
    assert groups["w1"].world_ids == ("w1",) * 5 + ("w3",) and groups["w2"].world_ids == ("w2",) * 4
    assert sorted(int(v) for g in groups.values() for v in g.x[:, 0, 0]) == list(range(n))
    assert list(scratch_groups(segments, least=6)) == ["scratch"]
