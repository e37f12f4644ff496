"""The SDK against a live server over real HTTP (a socket: the SDK connects by URL): every method, typed
errors, the bundle cache and retries on connection errors only."""

import threading

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from client.sdk import ApiError, FleetClient
from fleet_registry.repository import Registry
from server.app import create_app
from tests.fleet_server_fixtures import LocalServer, make_test_log
from vertiakd import api
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.logs import log_bytes, write_log

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow


def test_every_method_returns_the_typed_models(make_fleet, tmp_path):
    fleet = make_fleet(socket=True)
    new = Bundle.open(fleet.bundles[1]).version
    config = VehicleConfig.parse("1.1,0.75,1.3")
    with FleetClient(fleet.url, fleet.keys["both"]) as sdk:
        assert sdk.health().status == "ok"
        assert sdk.ready().library_version == fleet.active_version
        vehicle = sdk.create_vehicle("rover-9", "Rover 9", config)
        assert isinstance(vehicle, api.Vehicle) and vehicle.configuration == config

        path = write_log(tmp_path / "novel.npz", make_test_log(300))
        from_path = sdk.request_prior(path, vehicle_id="rover-9")
        from_log = sdk.request_prior(make_test_log(300), config=config)
        from_bytes = sdk.request_prior(log_bytes(make_test_log(300)), config="1.1,0.75,1.3")
        assert isinstance(from_path, api.PriorResponse) and from_path.config_source == "vehicle"
        assert from_path.alpha_prior == from_log.alpha_prior == from_bytes.alpha_prior
        assert sdk.get_prior(from_log.request_id).alpha_prior == from_log.alpha_prior
        assert [p.request_id for p in sdk.list_priors(vehicle_id="rover-9")] == [from_path.request_id]
        assert [v.id for v in sdk.list_vehicles()] == ["rover-9"]
        assert [p.request_id for p in sdk.get_vehicle("rover-9").priors] == [from_path.request_id]

        published = sdk.publish(fleet.bundles[1])
        assert published.created and not published.activated and published.library.version == new
        assert {lib.version for lib in sdk.list_libraries()} == {new, fleet.active_version}
        assert sdk.get_library(new[:8]).version == new
        old = sdk.active_library().version
        assert sdk.set_active(new).library_version == new
        assert sdk.request_prior(path).library_version == new
        assert sdk.rollback().library_version == old
        assert sdk.descriptors().library_version == old
        assert sdk.descriptors(new).descriptors == Bundle.open(fleet.bundles[1]).document("descriptors")


def test_errors_are_typed(make_fleet):
    fleet = make_fleet(socket=True)
    with FleetClient(fleet.url, fleet.keys["vehicle"]) as sdk:
        with pytest.raises(ApiError) as missing:
            sdk.get_vehicle("ghost")
        with pytest.raises(ApiError) as bad_log:
            sdk.request_prior(b"not a log")
        with pytest.raises(ApiError) as scope:
            sdk.publish(fleet.bundles[1])
    assert (missing.value.status, missing.value.error, missing.value.field) == (
        404,
        "not_found",
        "vehicle_id",
    )
    assert (bad_log.value.status, bad_log.value.field) == (422, "log")
    assert (scope.value.status, scope.value.error) == (403, "forbidden")
    assert "ghost" in str(missing.value)
    with FleetClient(fleet.url) as anonymous, pytest.raises(ApiError, match="401 unauthorized"):
        anonymous.list_vehicles()


def _bundle_downloads(fleet):
    text = httpx.get(f"{fleet.url}/metrics").text
    return sum(
        s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "vertiakd_http_requests_total" and s.labels["route"] == "/v1/libraries/{version}/bundle"
    )


def test_download_bundle_is_verified_and_cached_by_version(make_fleet, tmp_path):
    fleet = make_fleet(socket=True)
    version = fleet.active_version
    with FleetClient(fleet.url, fleet.keys["vehicle"]) as sdk:
        path = sdk.download_bundle(version[:10], tmp_path / "cache")
        assert path == tmp_path / "cache" / version
        assert Bundle.open(path).version == version
        assert sdk.download_bundle(version, tmp_path / "cache") == path
        assert _bundle_downloads(fleet) == 1  # the second call used the cached copy
        (path / "coefficients.safetensors").write_bytes(b"damaged")
        assert Bundle.open(sdk.download_bundle(version, tmp_path / "cache")).version == version
        assert _bundle_downloads(fleet) == 2  # a copy that fails verification is fetched again
        with pytest.raises(ApiError) as unknown:
            sdk.download_bundle("0" * 64, tmp_path / "cache")
    assert (unknown.value.status, unknown.value.field) == (404, "version")
    assert not (tmp_path / "cache" / ("0" * 64)).exists()


def test_connection_errors_are_retried(fleet):
    server = LocalServer(create_app(fleet.settings))  # its port is bound but not listening yet
    starter = threading.Timer(0.2, server.__enter__)
    starter.start()
    try:
        with FleetClient(server.url, retries=0) as impatient, pytest.raises(httpx.ConnectError):
            impatient.health()
        with FleetClient(server.url, retries=4) as patient:
            assert patient.health().status == "ok"
    finally:
        starter.join()
        server.__exit__()


def test_a_server_error_is_not_retried(make_fleet, monkeypatch):
    fleet = make_fleet(socket=True)
    calls = []

    def fail(self, *args, **kwargs):
        calls.append(1)
        raise RuntimeError("disk full")

    monkeypatch.setattr(Registry, "create_vehicle", fail)
    with FleetClient(fleet.url, fleet.keys["vehicle"], retries=3) as sdk, pytest.raises(ApiError) as error:
        sdk.create_vehicle("rover-1", "Rover")
    assert (error.value.status, error.value.error) == (500, "internal_error")
    assert len(calls) == 1
