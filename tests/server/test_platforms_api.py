"""A vehicle's platform through the server (issue 35): registered with a vehicle, named by a log's
metadata, kept with each prior; a platform without the paper's configuration gets the unconditional
prior. Bad names and a log of another platform are refused, and nothing is recorded for them."""

from dataclasses import replace

from tests.fleet_server_fixtures import assert_error, make_test_log, post_prior
from vertiakd.logs import log_bytes


def platform_log(name: str | None, seed: int = 0):
    """The fixtures' test log, its metadata naming platform ``name`` (None: naming none)."""
    log = make_test_log(200, seed=seed)
    extra = {} if name is None else {"platform": name}
    return replace(log, meta=log.meta.model_copy(update={"extra": extra}))


def test_a_platform_is_registered_read_back_and_kept_with_its_priors(fleet):
    towing = {"id": "towing-1", "name": "Towing rover", "platform": "trailer"}
    with fleet.client() as client:
        created = client.post("/v1/vehicles", json=towing)
        assert created.status_code == 201, created.text
        assert created.json()["platform"] == "trailer" and created.json()["configuration"] is None
        assert client.get("/v1/vehicles/towing-1").json()["platform"] == "trailer"
        # The vehicle names the platform for a log that names none; a log naming the same one agrees.
        from_vehicle = post_prior(client, platform_log(None), vehicle_id="towing-1").json()
        from_log = post_prior(client, platform_log("trailer", seed=1), vehicle_id="towing-1").json()
        # Without a registered vehicle the log alone names it; the fleet's kind names none.
        unregistered = post_prior(client, platform_log("tracked", seed=2)).json()
        plain = post_prior(client, platform_log(None, seed=3)).json()
        stored = client.get(f"/v1/priors/{from_log['request_id']}").json()
    assert (from_vehicle["platform"], from_log["platform"], unregistered["platform"]) == (
        "trailer",
        "trailer",
        "tracked",
    )
    assert plain["platform"] is None
    # No configuration anywhere: the paper's unconditional path.
    assert from_vehicle["conditional"] is False and from_vehicle["config_source"] is None
    assert stored["platform"] == "trailer"
    assert fleet.registry.get_prior(unregistered["request_id"]).platform == "tracked"
    assert fleet.registry.get_vehicle("towing-1").platform == "trailer"


def test_a_log_of_another_platform_is_refused_and_nothing_is_recorded(fleet):
    fleet.registry.create_vehicle("towing-2", "Towing rover", platform="trailer")
    with fleet.client("admin") as client:
        before = len(fleet.registry.list_priors())
        body = assert_error(
            post_prior(client, platform_log("tracked"), vehicle_id="towing-2"),
            422,
            "platform_mismatch",
            "log",
        )
        assert "'tracked'" in body["detail"] and "'trailer'" in body["detail"]
        assert len(fleet.registry.list_priors()) == before


def test_bad_platform_names_are_refused_naming_the_field(fleet):
    with fleet.client() as client:
        assert_error(
            client.post("/v1/vehicles", json={"id": "t3", "name": "T", "platform": "../trailer"}),
            422,
            "invalid_request",
            "platform",
        )
        body = assert_error(
            post_prior(client, log_bytes(platform_log("a b/c"))), 422, "invalid_log", "log.metadata.extra"
        )
        assert "platform 'a b/c'" in body["detail"]
    assert [v.id for v in fleet.registry.list_vehicles()] == []
