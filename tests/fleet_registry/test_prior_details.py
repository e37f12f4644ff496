"""What the registry keeps of a prior for the console (revision 0003): the OOD score and threshold, the
request's phases and the log's window embeddings in the library's latent plane, on SQLite and
PostgreSQL, and older priors after the migration."""

import math

import pytest
from alembic import command

from fleet_registry import InvalidInput, NotFound, Registry, open_registry
from fleet_registry.records import MAX_LATENT_POINTS
from fleet_registry.repository import alembic_config, create_registry_engine
from fleet_registry.store import ArtifactStore
from tests.fleet_registry.old_revisions import insert_prior_before_0003
from tests.fleet_registry.test_registry import _prior


def test_a_priors_details_and_its_embeddings_page_by_page(registry, make_bundle):
    version = registry.publish_library(make_bundle(0)).library.version
    points = [[0.1 * i, -0.2 * i] for i in range(250)]
    phases = {"upload": 1.5, "read": 4.0, "queue": 0.0, "engine": 20.25}
    stored = registry.record_prior(
        _prior(version, ood_score=0.8, ood_threshold=1.9, phases_ms=phases), latent=points
    )
    got = registry.get_prior(stored.id)
    assert (got.ood_score, got.ood_threshold, got.phases_ms) == (0.8, 1.9, phases)
    assert registry.prior_latent(stored.id) == (250, points[:100])
    assert registry.prior_latent(stored.id, limit=60, offset=200) == (250, points[200:])
    assert registry.prior_latent(stored.id, offset=400) == (250, [])
    with pytest.raises(NotFound):
        registry.prior_latent("0" * 32)
    # Listing priors does not read their embeddings (a deferred column): the record is the same.
    assert registry.list_priors()[0] == got


@pytest.mark.parametrize(
    ("latent", "fields", "problem"),
    [
        ([[0.0, 1.0]] * (MAX_LATENT_POINTS + 1), {}, "more than"),
        ([[0.0, math.nan]], {}, "not finite"),
        ([[0.0, 1.0, 2.0]], {}, "two coordinates"),
        (None, {"ood_score": -1.0}, "finite number >= 0"),
        (None, {"phases_ms": {"engine": math.inf}}, "not finite"),
    ],
)
def test_bad_details_are_refused_and_nothing_is_stored(registry, make_bundle, latent, fields, problem):
    version = registry.publish_library(make_bundle(0)).library.version
    with pytest.raises(InvalidInput, match=problem):
        registry.record_prior(_prior(version, **fields), latent=latent)
    assert registry.list_priors() == []


def test_priors_recorded_before_revision_0003_read_as_unknown(db_url, tmp_path, make_bundle):
    engine = create_registry_engine(db_url)
    config = alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, "0002")
    old = Registry(engine, ArtifactStore(tmp_path / "artifacts"))
    version = old.publish_library(make_bundle(0)).library.version
    old.close()
    prior_id = insert_prior_before_0003(engine, _prior(version))
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        got = registry.get_prior(prior_id)
        assert (got.ood_score, got.ood_threshold, got.phases_ms) == (None, None, None)
        assert got.alpha_prior == (0.1,) * 8
        assert registry.prior_latent(prior_id) == (0, [])
