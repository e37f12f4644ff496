"""Client input that reaches the registry is refused as 4xx naming the field, on SQLite and PostgreSQL
(this folder's ``db_url``): PostgreSQL stores no NUL and no text longer than its column, and neither
database binds an integer past 64 bits; each once answered 500."""

import json
import shutil

from tests.fleet_server_fixtures import assert_error, make_test_log, post_prior
from vertiakd import bundle_tar

HUGE = "99999999999999999999"  # past 2**64


def test_ids_strings_offsets_and_configurations_are_refused_naming_the_field(db_url, make_fleet):
    fleet = make_fleet(registry_url=db_url)
    with fleet.client() as client, fleet.client("admin") as admin:
        assert client.post("/v1/vehicles", json={"id": "rover", "name": "Rover"}).status_code == 201
        for path, field in [
            ("/v1/vehicles/ro%00ver", "vehicle_id"),
            ("/v1/priors/ab%00cd", "request_id"),
            ("/v1/libraries/0123abcd%00", "version"),
            ("/v1/libraries/0123abcd%00/bundle", "version"),
            ("/v1/descriptors?version=0123abcd%00", "version"),
            ("/v1/priors?vehicle_id=ro%00ver", "vehicle_id"),
        ]:
            assert_error(client.get(path), 422, "invalid_input", field)
        for path in ("/v1/priors", "/v1/libraries", "/v1/vehicles"):
            assert_error(client.get(path, params={"offset": HUGE}), 422, "invalid_request", "offset")
        assert_error(
            post_prior(client, make_test_log(100), vehicle_id="ro\0ver"), 422, "invalid_input", "vehicle_id"
        )
        assert_error(
            client.post("/v1/vehicles", json={"id": "nul", "name": "a\0b"}), 422, "invalid_input", "name"
        )
        assert_error(
            admin.put("/v1/libraries/active", json={"version": "0123abcd\0"}), 422, "invalid_input", "version"
        )
        # Such a configuration made every embedding NaN, and every prior for the vehicle failed.
        huge = {"mass_scale": 1e308, "tire_friction": 0.7, "spring_scale": 1.0}
        assert_error(
            client.post("/v1/vehicles", json={"id": "heavy", "name": "Heavy", "configuration": huge}),
            422,
            "invalid_request",
            "configuration.mass_scale",
        )
        assert post_prior(client, make_test_log(100), vehicle_id="rover").status_code == 201
    assert [v.id for v in fleet.registry.list_vehicles()] == ["rover"]


def test_manifest_strings_the_registry_cannot_store_are_refused(db_url, make_fleet, tmp_path):
    fleet = make_fleet(registry_url=db_url)
    with fleet.client("admin") as admin:
        for field, value in [("preset", "p" * 201), ("config_digest", "digest\0")]:
            bundle = shutil.copytree(fleet.bundles[1], tmp_path / field)
            manifest = json.loads((bundle / "manifest.json").read_text())
            (bundle / "manifest.json").write_text(json.dumps({**manifest, field: value}))
            response = admin.post("/v1/libraries", files={"bundle": ("b.tar", bundle_tar.pack_dir(bundle))})
            assert_error(response, 422, "invalid_input", f"manifest.{field}")
        empty = admin.post("/v1/libraries", files={"bundle": ("b.tar", b"")}, data={"activate": ""})
        assert_error(empty, 422, "invalid_request", "activate")
    assert [lib.version for lib in fleet.registry.list_libraries()] == [fleet.active_version]
