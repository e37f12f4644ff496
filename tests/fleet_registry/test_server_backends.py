"""The fleet server's main flow over real HTTP on each registry backend: this folder's ``db_url``
fixture gives SQLite and PostgreSQL (skipped, saying why, only when PostgreSQL is absent)."""

from tests.fleet_server_fixtures import make_test_log, post_prior
from vertiakd import bundle_tar
from vertiakd.bundle import Bundle


def test_publish_switch_register_and_serve_priors(db_url, make_fleet):  # the server stops first
    fleet = make_fleet(registry_url=db_url)
    first, second = (Bundle.open(b).version for b in fleet.bundles)
    with fleet.client("admin") as admin, fleet.client("vehicle") as vehicle:
        archive = bundle_tar.pack_dir(fleet.bundles[1])
        published = admin.post(
            "/v1/libraries", files={"bundle": ("b.tar", archive)}, data={"activate": "true"}
        )
        assert published.status_code == 201, published.text
        assert vehicle.post("/v1/vehicles", json={"id": "pg-rover", "name": "Rover"}).status_code == 201
        prior = post_prior(vehicle, make_test_log(128), vehicle_id="pg-rover", config="1,0.7,1").json()
        assert prior["library_version"] == second and prior["conditional"] is True
        assert admin.put("/v1/libraries/active", json={"version": first}).status_code == 200
        assert post_prior(vehicle, make_test_log(128)).json()["library_version"] == first
        history = vehicle.get("/v1/vehicles/pg-rover").json()["priors"]
        assert [p["request_id"] for p in history] == [prior["request_id"]]
        assert vehicle.get("/v1/descriptors").json()["library_version"] == first
    assert fleet.registry.get_prior(prior["request_id"]).alpha_prior == tuple(prior["alpha_prior"])
