"""/v1/vehicles over HTTP: register, list, one with its prior history; scopes and bad input."""

import pytest

from tests.fleet_server_fixtures import assert_error, make_test_log, post_prior

ROVER = {
    "id": "rover-1",
    "name": "Rover one",
    "configuration": {"mass_scale": 1.4, "tire_friction": 0.8, "spring_scale": 0.9},
}


def test_register_list_and_read_with_history(fleet):
    with fleet.client("vehicle") as vehicle, fleet.client("admin") as admin:
        created = vehicle.post("/v1/vehicles", json=ROVER)
        assert created.status_code == 201, created.text
        assert {k: created.json()[k] for k in ROVER} == ROVER
        assert admin.post("/v1/vehicles", json={"id": "bare", "name": "No config"}).status_code == 201
        first = post_prior(vehicle, make_test_log(100), vehicle_id="rover-1").json()
        second = post_prior(vehicle, make_test_log(100, seed=1), vehicle_id="rover-1").json()
        listed = admin.get("/v1/vehicles").json()
        paged = admin.get("/v1/vehicles", params={"limit": 1, "offset": 1}).json()
        own = vehicle.get("/v1/vehicles").json()
        detail = vehicle.get("/v1/vehicles/rover-1").json()
        bare = admin.get("/v1/vehicles/bare").json()
    assert [v["id"] for v in listed] == ["rover-1", "bare"] and [v["id"] for v in paged] == ["bare"]
    # The vehicle key registered rover-1, so it is bound to it; the admin key needs no binding.
    assert [v["id"] for v in own] == ["rover-1"]
    assert fleet.registry.bound_vehicles(fleet.key_ids["vehicle"]) == ["rover-1"]
    assert fleet.registry.bound_vehicles(fleet.key_ids["admin"]) == []
    assert bare["configuration"] is None and bare["priors"] == []
    assert [p["request_id"] for p in detail["priors"]] == [second["request_id"], first["request_id"]]
    assert detail["priors"][1]["alpha_prior"] == first["alpha_prior"]
    assert fleet.registry.get_vehicle("rover-1").configuration.mass_scale == 1.4


def test_duplicate_unknown_and_invalid(fleet):
    with fleet.client() as client:
        assert client.post("/v1/vehicles", json=ROVER).status_code == 201
        assert_error(client.post("/v1/vehicles", json=ROVER), 409, "conflict", None)
        assert_error(client.get("/v1/vehicles/ghost"), 404, "not_found", "vehicle_id")
        assert_error(
            client.post("/v1/vehicles", json={**ROVER, "id": "has space"}), 422, "invalid_request", "id"
        )
        assert_error(client.post("/v1/vehicles", json={"id": "x"}), 422, "invalid_request", "name")
        bad_config = {
            **ROVER,
            "id": "r2",
            "configuration": {"mass_scale": -1, "tire_friction": 0.7, "spring_scale": 1},
        }
        assert_error(
            client.post("/v1/vehicles", json=bad_config), 422, "invalid_request", "configuration.mass_scale"
        )
        assert_error(
            client.post("/v1/vehicles", content=b"{not json", headers={"Content-Type": "application/json"}),
            422,
            "invalid_request",
            "body",
        )
        assert_error(client.get("/v1/vehicles", params={"offset": -1}), 422, "invalid_request", "offset")
    assert [v.id for v in fleet.registry.list_vehicles()] == ["rover-1"]


@pytest.mark.parametrize(("role", "status"), [(None, 401), ("revoked", 401)])
def test_reads_and_registration_need_a_valid_key(fleet, role, status):
    with fleet.client(role) as client:
        assert_error(client.get("/v1/vehicles"), status, "unauthorized", "X-API-Key")
        assert_error(client.get("/v1/vehicles/rover-1"), status, "unauthorized", "X-API-Key")
        assert_error(client.post("/v1/vehicles", json=ROVER), status, "unauthorized", "X-API-Key")
    assert fleet.registry.list_vehicles() == []


def test_unauthenticated_reads_when_allowed_leave_vehicles_and_priors_to_keys(make_fleet):
    fleet = make_fleet(allow_unauthenticated_reads=True)
    with fleet.client(None) as anonymous, fleet.client("revoked") as revoked:
        assert anonymous.get("/v1/libraries").status_code == 200
        assert anonymous.get("/v1/descriptors").status_code == 200
        for path in ["/v1/vehicles", "/v1/vehicles/rover-1", "/v1/priors", "/v1/priors/0123abcd"]:
            assert_error(anonymous.get(path), 401, "unauthorized", "X-API-Key")
        assert_error(anonymous.post("/v1/vehicles", json=ROVER), 401, "unauthorized", "X-API-Key")
        assert_error(revoked.get("/v1/libraries"), 401, "unauthorized", "X-API-Key")  # a key sent is checked
