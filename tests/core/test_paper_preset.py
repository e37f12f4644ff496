"""The paper preset is for a GPU, but every stage must build at its sizes and run a few steps here: a
short 128 px dataset, each stage's step count cut to a handful, the architecture left as the paper's."""

import warnings

import numpy as np
import pytest

from sim.collect import collect
from sim.terrain import WorldSpec
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig, preset, with_overrides
from vertiakd.dataset import Dataset
from vertiakd.pipeline import train
from vertiakd.prior import PriorEngine

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow


def test_every_stage_of_the_paper_preset_runs_at_the_papers_sizes(tmp_path):
    paper = preset("paper")
    vehicles = [("p-a", VehicleConfig.parse("0.6,0.65,0.8")), ("p-b", VehicleConfig.parse("1.8,0.85,1.6"))]
    data = tmp_path / "data"
    collect(
        vehicles,
        [WorldSpec.parse("1:low")],
        data,
        preset_name="paper",
        minutes=0.5,
        seed=0,
        show_progress=False,
        episode_seconds=15.0,
    )
    few_steps = with_overrides(
        paper,
        [
            "autoencoder.steps=3",
            "encoder.max_iters=4",
            "encoder.eval_every=2",
            "encoder.pool_refresh=2",
            "encoder.eval_windows=16",
            "descriptors.k_max=3",
            "descriptors.ood_repeats=4",
            "function_encoder.steps=2",
            "coefficients.refine_steps=1",
            "coefficients.refine_trajectories=2",
        ],
    )
    with warnings.catch_warnings():  # k_max is cut to 3 as well: the silhouette may peak at the top
        warnings.filterwarnings("ignore", "the silhouette is highest", UserWarning)
        report = train(data, tmp_path / "train", few_steps)

    engine = PriorEngine.from_bundle(Bundle.open(report.bundle))
    models = engine.models
    assert models.preset.name == "paper" and models.preset.patch.size == 128
    assert models.terrain.feature_shape == (18, 16, 16)  # Sec. IV-A: 128 x 128 -> 18 x 16 x 16
    assert models.basis.n_basis == 8 and models.alphas.shape == (models.descriptors.k, 8)
    log = Dataset.load(data).logs[0]
    result = engine.prior(log, vehicles[0][1])
    assert result.conditional and result.windows > 0
    assert np.isfinite(result.alpha_prior).all() and result.alpha_prior.shape == (8,)
    assert sum(d.weight for d in result.descriptors) == pytest.approx(1.0)
