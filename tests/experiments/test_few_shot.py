"""`vertiakd eval baselines` (Table II) on the tiny library: one novel vehicle, 16-step windows, a
least-squares baseline that stands for any :class:`vertiakd.experiments.baselines.Baseline`."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from sim.terrain import WorldSpec
from tests.experiments.lsq_baseline import LeastSquares
from tests.tiny import tiny_preset
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.dataset import read_manifest
from vertiakd.experiments.few_shot import FewShotSettings, episode_chunks, render_report, run_few_shot
from vertiakd.experiments.few_shot.run import require_same_recipe
from vertiakd.experiments.prediction import PredictionSettings

NOVEL = VehicleConfig.parse("2.4,0.7,1.0")
PREDICTION = PredictionSettings.from_preset(
    tiny_preset(),
    horizon=16,
    adapt_minutes=0.4,
    scratch_trajectories=12,
    heldout_windows=6,
    scratch_steps=2,
    minutes=3.0,
    episode_seconds=20.0,
    workers=1,  # in this process, so that LeastSquares.fits counts the fits
)
SETTINGS = FewShotSettings(PREDICTION, seeds=2, trajectories=(3, 12), baselines=("lsq",))
WORLDS = [WorldSpec.parse("1:low")]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def table(tiny_library, tmp_path_factory):
    data, bundle = tiny_library
    out = tmp_path_factory.mktemp("eval_baselines")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = run_few_shot(bundle, data, [NOVEL], out, SETTINGS, {"lsq": LeastSquares}, WORLDS)
    finally:
        torch.set_num_threads(threads)
    return out, results


def test_every_model_and_amount_of_data_is_scored_on_the_same_windows(table):
    _, results = table
    (vehicle,) = results["vehicles"]
    keys = [(r["model"], r["data"]) for r in vehicle["rows"]]
    # The tiny run streams 0.4 min, rounded up to whole trajectories: both stream rows see all 26 s.
    assert keys == [
        ("vertiakd", "3 trajectories"),
        ("unconditional", "3 trajectories"),
        ("plain_mean", "none"),
        ("nearest_descriptor", "3 trajectories"),
        ("rls_prior_30s", "26 s stream"),
        ("rls_zero_30s", "26 s stream"),
        ("rls_prior_60s", "26 s stream"),
        ("rls_zero_60s", "26 s stream"),
        ("rls_zero_12traj", "12 trajectories"),
        ("fleet_basis_eqn2", "12 trajectories"),
        ("lsq", "3 trajectories"),
        ("lsq", "12 trajectories"),
    ]
    by_model = {r["model"]: r for r in vehicle["rows"]}
    # RLS moved the prior, and from the prior it stays nearer to it than from zero does.
    assert by_model["rls_prior_30s"]["mean_mse"] != by_model["vertiakd"]["mean_mse"]
    assert by_model["vertiakd"]["adapt_s"][0] > 0 and by_model["rls_zero_12traj"]["adapt_s"][0] > 0
    assert vehicle["adaptation_transitions"]["12"] == 12 * 16
    for row in vehicle["rows"]:
        assert all(np.isfinite(row["mse"])) and row["mean_mse"] > 0
        assert row["vertiakd_reduction"] == pytest.approx(
            1 - vehicle["rows"][0]["mean_mse"] / row["mean_mse"]
        )
    lsq = [r for r in vehicle["rows"] if r["model"] == "lsq"]
    # Deterministic baseline: both seeds agree, so the spread is a point.
    assert all(r["spread"][0] == pytest.approx(r["spread"][1]) for r in lsq)
    assert all(len(r["paired_vs_vertiakd"]) == 2 for r in lsq)
    assert results["fleet"].keys() == {"tiny-a", "tiny-b", "tiny-c"}


def test_the_report_renders_from_the_results_file_alone(table):
    out, _ = table
    doc = json.loads((out / "results.json").read_text())
    assert render_report(doc) == (out / "report.md").read_text()
    assert "| **VertiAKD** | 3 trajectories |" in render_report(doc)
    assert (out / "few_shot.png").stat().st_size > 0


def test_a_rerun_resumes_from_the_kept_parts(table, tiny_library):
    out, results = table
    data, bundle = tiny_library
    before = LeastSquares.fits
    again = run_few_shot(bundle, data, [NOVEL], out, SETTINGS, {"lsq": LeastSquares}, WORLDS)
    assert LeastSquares.fits == before
    rows, kept = again["vehicles"][0]["rows"], results["vehicles"][0]["rows"]
    assert [r["mse"] for r in rows if r["model"] == "lsq"] == [r["mse"] for r in kept if r["model"] == "lsq"]
    assert rows[0]["mean_mse"] == pytest.approx(kept[0]["mean_mse"], rel=1e-5)
    # Other settings are another run: the kept part is not reused.
    other = replace(SETTINGS, segment_length=8)
    run_few_shot(bundle, data, [NOVEL], out, other, {"lsq": LeastSquares}, WORLDS)
    assert LeastSquares.fits == before + other.seeds


def test_worker_processes_give_the_in_process_numbers(table, tiny_library, tmp_path):
    out, results = table
    data, bundle = tiny_library
    parallel = replace(SETTINGS, prediction=replace(PREDICTION, workers=2))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # one torch thread per worker, as in the fixture's run
    try:
        again = run_few_shot(
            bundle, data, [NOVEL], tmp_path, parallel, {"lsq": LeastSquares}, WORLDS, novel_root=out / "novel"
        )
    finally:
        torch.set_num_threads(threads)
    rows, kept = again["vehicles"][0]["rows"], results["vehicles"][0]["rows"]
    lsq = [r["mse"] for r in rows if r["model"] == "lsq"]
    assert len(lsq) == 2 and lsq == [r["mse"] for r in kept if r["model"] == "lsq"]
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == ["lsq-seed0.json", "lsq-seed1.json"]


def test_bad_runs_are_refused(table, tiny_library, tmp_path):
    out, _ = table
    data, bundle = tiny_library
    with pytest.raises(ValueError, match="unknown baseline"):
        run_few_shot(bundle, data, [NOVEL], tmp_path, replace(SETTINGS, baselines=("nope",)), {}, WORLDS)
    factories = {"lsq": LeastSquares}
    with pytest.raises(ValueError, match="not a dataset"):
        run_few_shot(bundle, tmp_path / "elsewhere", [NOVEL], tmp_path, SETTINGS, factories, WORLDS)
    # A real dataset, but the novel vehicle's, not the fleet's the bundle was trained on.
    with pytest.raises(ValueError, match="not the dataset bundle .* --recollected-fleet"):
        run_few_shot(bundle, out / "novel" / "novel-0", [NOVEL], tmp_path, SETTINGS, factories, WORLDS)
    # Accepting a recollected dataset still needs the bundle's recipe: the novel vehicle's is not.
    with pytest.raises(ValueError, match="fleet dataset's vehicles .* are not the bundle's"):
        run_few_shot(
            bundle,
            out / "novel" / "novel-0",
            [NOVEL],
            tmp_path,
            SETTINGS,
            factories,
            WORLDS,
            recollected_fleet=True,
        )
    with pytest.raises(ValueError, match="trajectories"):
        FewShotSettings(PREDICTION, trajectories=())


def test_a_dataset_of_the_bundles_recipe_passes_and_another_is_named(tiny_library):
    data, bundle_dir = tiny_library
    bundle, manifest = Bundle.open(bundle_dir), read_manifest(data)
    require_same_recipe(manifest, bundle)  # the tiny library's own data
    other = manifest.model_copy(update={"worlds": manifest.worlds[:0]})
    with pytest.raises(ValueError, match="fleet dataset's worlds"):
        require_same_recipe(other, bundle)


def test_episode_chunks_stay_inside_episodes():
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2])
    starts = episode_chunks(episode, 3)
    assert starts.tolist() == [0, 5, 8, 11]
    for s in starts:
        assert len(set(episode[s : s + 3])) == 1
    assert episode_chunks(episode, 9).tolist() == []


def test_the_commands_refuse_bad_input_with_a_clear_error(tiny_library, tmp_path):
    from typer.testing import CliRunner

    from vertiakd.cli import app

    data, bundle = tiny_library
    runner = CliRunner()
    common = ["--bundle", str(bundle), "--data", str(data), "--out", str(tmp_path)]
    result = runner.invoke(
        app, ["eval", "baselines", *common, "--novel", "2.4,0.7,1.0", "--baseline", "nope"]
    )
    assert result.exit_code == 2 and "unknown baseline" in result.output
    # The tiny library is a quick-preset bundle; asking for the paper preset's tables is refused.
    result = runner.invoke(app, ["eval", "all", "--preset", "paper", *common])
    assert result.exit_code == 2 and "not paper" in result.output
