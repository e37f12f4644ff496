"""GET /v1/descriptors over HTTP: the active library's descriptor document, or a given version's."""

import numpy as np

from tests.fleet_server_fixtures import assert_error, make_test_bundle
from tests.tiny import TINY_VEHICLES
from vertiakd.bundle import Bundle
from vertiakd.library import TrainedModels


def test_descriptors_of_the_active_library_and_of_a_version(fleet):
    other = fleet.registry.publish_library(fleet.bundles[1]).library.version
    with fleet.client("vehicle") as client:
        active = client.get("/v1/descriptors").json()
        chosen = client.get("/v1/descriptors", params={"version": other[:9]}).json()
        assert_error(
            client.get("/v1/descriptors", params={"version": "ab" * 32}), 404, "not_found", "version"
        )
    document = Bundle.open(fleet.bundles[0]).document("descriptors")
    assert active == {"library_version": fleet.active_version, "descriptors": document}
    assert chosen["library_version"] == other
    clusters = active["descriptors"]["clusters"]
    assert len(clusters) == active["descriptors"]["k"] >= 2
    for cluster in clusters:  # what a person reads: size, centroid in PCA space, members
        assert cluster["size"] == sum(cluster["vehicles"].values()) > 0
        assert set(cluster["vehicles"]) <= {name for name, _ in TINY_VEHICLES}
        assert len(cluster["centroid"]) == active["descriptors"]["pca_dims"]


def test_the_fleets_training_windows_in_the_latent_plane(fleet):
    other = fleet.registry.publish_library(fleet.bundles[1]).library.version
    with fleet.client("vehicle") as client:
        first = client.get("/v1/descriptors/embeddings", params={"limit": 1000}).json()
        second = client.get("/v1/descriptors/embeddings", params={"limit": 1000, "offset": 1000}).json()
        loose = client.get("/v1/descriptors/embeddings", params={"mode": "unconditional", "limit": 3}).json()
        chosen = client.get("/v1/descriptors/embeddings", params={"version": other[:10], "limit": 3}).json()
        assert_error(
            client.get("/v1/descriptors/embeddings", params={"mode": "both"}), 422, "invalid_request", "mode"
        )
    descriptors = Bundle.open(fleet.bundles[0])
    models = TrainedModels.from_bundle(descriptors).descriptors
    a = models.arrays
    assert first["total"] == len(a["labels"]) and first["library_version"] == fleet.active_version
    items = first["items"] + second["items"]
    assert len(items) == min(first["total"], 2000)
    np.testing.assert_allclose([[p["x"], p["y"]] for p in items], a["coords_c"][: len(items), :2])
    assert [p["descriptor"] for p in items] == a["labels"][: len(items)].tolist()
    assert {p["vehicle"] for p in items} <= {name for name, _ in TINY_VEHICLES}
    assert {p["world"] for p in items} <= set(models.world_names)
    np.testing.assert_allclose([[p["x"], p["y"]] for p in loose["items"]], a["coords_u"][:3, :2])
    assert loose["mode"] == "unconditional" and chosen["library_version"] == other


def test_a_library_without_descriptors_and_no_active_library(make_fleet, tmp_path):
    fleet = make_fleet(active=False)
    bare = fleet.registry.publish_library(
        make_test_bundle(tmp_path / "bare", descriptors=False)
    ).library.version
    with fleet.client("vehicle") as client:
        assert_error(client.get("/v1/descriptors"), 409, "no_active_library", "version")
        assert_error(client.get("/v1/descriptors/embeddings"), 409, "no_active_library", "version")
        assert_error(client.get("/v1/descriptors", params={"version": bare}), 404, "not_found", "descriptors")
    with fleet.client(None) as anonymous:
        assert_error(anonymous.get("/v1/descriptors"), 401, "unauthorized", "X-API-Key")
