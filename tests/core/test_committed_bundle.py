import numpy as np
import pytest

from sim.vehicle import SIMULATOR
from vertiakd.bundle import Bundle
from vertiakd.config import preset
from vertiakd.dataset import Dataset
from vertiakd.experiments.demo import COMMITTED_BUNDLE
from vertiakd.prior import PriorEngine

# The fleet library the demo serves, and the platform library of Tables IV and V (`vertiakd eval all`).
PLATFORM_BUNDLE = COMMITTED_BUNDLE.with_name("quick-platforms")
PLATFORM_FLEET = {name: name for name in ("locked-diff", "open-diff", "heavy-payload", "tracked")}


def test_the_platform_library_names_its_four_platforms():
    prov = Bundle.open(PLATFORM_BUNDLE).manifest.provenance
    assert prov["platforms"] == PLATFORM_FLEET and set(prov["vehicles"]) == set(PLATFORM_FLEET)


@pytest.mark.parametrize("where", [COMMITTED_BUNDLE, PLATFORM_BUNDLE], ids=["quick", "quick-platforms"])
def test_committed_quick_bundle_loads_and_serves_a_prior(tiny_library, where):
    bundle = Bundle.open(where)  # verifies every file's hash
    assert bundle.manifest.preset == "quick"
    prov = bundle.manifest.provenance
    assert prov["seed"] == 0 and prov["commit"] and prov["dataset_sha256"]
    # Trained on data of today's physics: a change to the simulator without a retrained bundle fails here.
    assert prov["simulator"] == SIMULATOR
    # Trained with today's quick preset: a change to a training section without a retrained bundle fails
    # here (run-time sections such as rls and eval, and the evaluation's novel_minutes, may change without
    # retraining).
    engine = PriorEngine.from_bundle(bundle)
    today = preset("quick")
    for section in ("patch", "autoencoder", "encoder", "descriptors", "function_encoder", "coefficients"):
        assert getattr(engine.models.preset, section) == getattr(today, section), section
    trained, now = engine.models.preset.collect, today.collect
    assert trained.model_dump(exclude={"novel_minutes"}) == now.model_dump(exclude={"novel_minutes"})
    log = Dataset.load(tiny_library[0]).logs[0]
    res = engine.prior(log, log.meta.vehicle_config)
    assert res.alpha_prior.shape == (engine.models.preset.function_encoder.n_basis,)
    assert np.isfinite(res.alpha_prior).all()
    assert abs(sum(d.weight for d in res.descriptors) - 1) < 1e-9
