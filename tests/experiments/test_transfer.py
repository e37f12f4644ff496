import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.config import RLSConfig, VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.descriptors import swd_weights
from vertiakd.experiments.identification import descriptor_owners
from vertiakd.experiments.prediction import OneStep
from vertiakd.experiments.transfer import (
    _refined,
    config_distances,
    gain,
    leave_one_out,
    prior_without,
    reweighted,
    summarize,
)
from vertiakd.function_encoder import alpha_prior
from vertiakd.prior import PriorEngine

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow


def test_gain_is_positive_when_the_model_is_better():
    assert gain(0.8, 1.0) == pytest.approx(20.0)
    assert gain(1.2, 1.0) == pytest.approx(-20.0)


def test_refinement_runs_algorithm_1_over_the_transitions_towards_their_fit():
    gen = torch.Generator().manual_seed(0)
    G = torch.randn(200, 6, 4, generator=gen, dtype=torch.float64)
    truth = torch.tensor([1.0, -0.5, 0.25, 2.0], dtype=torch.float64)
    prior = torch.zeros(4, dtype=torch.float64)
    exact = RLSConfig(forgetting=1.0, noise=1e-4, outlier_chi2=math.inf)  # noiseless: no gate needed
    alpha = _refined(prior, OneStep(G, G @ truth), exact)
    np.testing.assert_allclose(alpha, truth.numpy(), atol=1e-3)
    # No transitions: the prior unchanged.
    np.testing.assert_array_equal(_refined(truth, OneStep(G[:0], G[:0] @ truth), RLSConfig()), truth.numpy())


def test_config_distances_average_over_each_descriptors_windows():
    configs = {"a": VehicleConfig.parse("0.5,0.6,0.6"), "b": VehicleConfig.parse("2.0,0.9,1.8")}
    composition = [
        {"descriptor": 0, "vehicles": {"a": 10}},
        {"descriptor": 1, "vehicles": {"a": 1, "b": 3}},
    ]
    # a is the corner (0, 0, 0) of the normalised ranges, b the opposite corner at sqrt(3).
    distance = config_distances(composition, configs, configs["a"])
    np.testing.assert_allclose(distance, [0.0, 0.75 * math.sqrt(3)])
    with pytest.raises(ValueError, match=r"vehicles \['c'\] of unknown configuration"):
        config_distances([{"descriptor": 0, "vehicles": {"c": 2}}], configs, configs["a"])


def test_a_prior_without_some_descriptors_never_uses_them(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    logs = Dataset.load(data).logs[:1]
    k = engine.models.descriptors.k
    full = engine.prior(logs, None)
    removed = {full.retained[0]}
    prior = prior_without(engine, logs, None, removed)
    assert sorted(prior.kept.tolist()) == sorted(set(range(k)) - removed)
    assert not removed & set(prior.retained.tolist())
    # SWDs are the full library's; weights are the paper's, normalised over the descriptors kept.
    full_swd = {d.descriptor: d.swd for d in full.descriptors}
    np.testing.assert_allclose(prior.swd, [full_swd[int(j)] for j in prior.kept])
    np.testing.assert_allclose(prior.weights, swd_weights(prior.swd))
    rank = {int(j): i for i, j in enumerate(prior.kept)}
    w = torch.from_numpy(prior.weights[[rank[int(j)] for j in prior.retained]])
    want = alpha_prior(w, engine.models.alphas[torch.from_numpy(prior.retained)].double())
    torch.testing.assert_close(prior.alpha, want)
    # Removing nothing gives the served prior.
    np.testing.assert_allclose(prior_without(engine, logs, None, ()).alpha.numpy(), full.alpha_prior)
    with pytest.raises(ValueError, match="leaves none"):
        prior_without(engine, logs, None, range(k))
    # Sharper weights keep the ranking and put more weight on the top descriptor.
    sharp = reweighted(engine, prior, 8.0)
    np.testing.assert_allclose(sharp.weights, swd_weights(prior.swd, 8.0))
    assert np.argmax(sharp.weights) == np.argmax(prior.weights)
    assert sharp.weights.max() >= prior.weights.max()


def test_each_vehicle_is_scored_without_its_own_descriptors(tiny_library, tmp_path):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    owners = descriptor_owners(engine.models.descriptors.composition())
    rows = leave_one_out(engine, Dataset.load(data), trajectories=2, windows=4, seed=0)
    assert rows and {r["mode"] for r in rows} == {"c", "u"}
    for r in rows:
        assert r["own"] == sorted(k for k, v in owners.items() if v == r["vehicle"])
        assert not set(r["own"]) & set(r["kept"]) and set(r["retained"]) <= set(r["kept"])
        assert sum(r["weights"]) == pytest.approx(1.0)
        assert 1 <= r["heldout_windows"] <= 4
        scored = {int(k): v for k, v in r["descriptors"].items()}
        assert r["best_retained"]["horizon"] == min(scored[k]["horizon"] for k in r["retained"])
        assert r["own_best"]["horizon"] == min(scored[k]["horizon"] for k in r["own"])
        assert r["top_weighted"]["descriptor"] == r["retained"][0]
        assert all(np.isfinite(v["horizon"]) and v["horizon"] > 0 for v in scored.values())
        alternatives = r["alternatives"]
        assert {"swd^-4", "swd^-8", "uniform", "eqn2_adaptation", "rls", "config^-2"} <= set(alternatives)
        mixes = {n for n in (2, 3, 4) if n <= len(r["kept"])}
        assert {k for k in alternatives if k.startswith("hindsight")} == {f"hindsight_best{n}" for n in mixes}
        assert all(np.isfinite(v["horizon"]) and v["horizon"] > 0 for v in alternatives.values())
    summary = summarize(rows)
    for mode in ("c", "u"):
        group = [r for r in rows if r["mode"] == mode]
        assert summary[mode]["vehicles"] == len(group)
        assert summary[mode]["beats_best_retained"] == sum(
            r["vertiakd"]["horizon"] < r["best_retained"]["horizon"] for r in group
        )
        uniform = summary[mode]["alternatives"]["uniform"]
        assert uniform["beats_vertiakd"] == sum(
            r["alternatives"]["uniform"]["horizon"] < r["vertiakd"]["horizon"] for r in group
        )
        assert uniform["mean_horizon"] == pytest.approx(
            np.mean([r["alternatives"]["uniform"]["horizon"] for r in group])
        )

    out = tmp_path / "transfer"
    args = ["study", "transfer", "--bundle", str(bundle_dir), "--data", str(data), "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--trajectories", "2", "--windows", "4"])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "transfer.json").read_text())
    assert doc["training_data"] and doc["rows"] == json.loads(json.dumps(rows))
    assert (out / "transfer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(app, ["study", "transfer", "--data", str(tmp_path / "missing")])
    assert bad.exit_code == 2
