"""Probes, metrics and the OpenAPI page over real HTTP, without keys."""

from prometheus_client.parser import text_string_to_metric_families

from tests.fleet_server_fixtures import make_test_log, post_prior
from vertiakd import __version__


def test_healthz_and_readyz(make_fleet):
    empty, ready = make_fleet(active=False), make_fleet()
    with empty.client(None) as client:
        assert client.get("/healthz").json() == {"status": "ok", "version": __version__}
        not_ready = client.get("/readyz")
    assert not_ready.status_code == 503
    assert not_ready.json()["status"] == "not_ready" and "no library is active" in not_ready.json()["reason"]
    with ready.client(None) as client:
        assert client.get("/readyz").json() == {
            "status": "ready",
            "library_version": ready.active_version,
            "reason": None,
        }


def _samples(text):
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_metrics_count_requests_by_route_template_latency_and_upload_bytes(fleet):
    with fleet.client() as client:
        for _ in range(3):
            assert post_prior(client, make_test_log(100)).status_code == 201
        client.get("/v1/vehicles/ghost")
        client.get("/v1/vehicles/phantom")
        client.get("/no/such/route")
        samples = _samples(client.get("/metrics").text)
    route = (("method", "POST"), ("route", "/v1/priors"))
    assert samples[("vertiakd_http_requests_total", (*route, ("status", "201")))] == 3
    assert samples[("vertiakd_http_request_duration_seconds_count", route)] == 3
    ghost = (("method", "GET"), ("route", "/v1/vehicles/{vehicle_id}"), ("status", "404"))
    assert samples[("vertiakd_http_requests_total", ghost)] == 2  # one label for every id
    assert (
        samples[
            ("vertiakd_http_requests_total", (("method", "GET"), ("route", "unmatched"), ("status", "404")))
        ]
        == 1
    )
    assert samples[("vertiakd_prior_compute_seconds_count", ())] == 3
    for phase in ("upload", "read", "queue", "record"):
        assert samples[("vertiakd_prior_phase_seconds_count", (("phase", phase),))] == 3
    assert samples[("vertiakd_http_request_body_bytes_count", (("route", "/v1/priors"),))] == 3
    assert samples[("vertiakd_http_request_body_bytes_sum", (("route", "/v1/priors"),))] > 3 * 10_000


def test_openapi_lists_every_endpoint(fleet):
    with fleet.client(None) as client:
        assert client.get("/docs").status_code == 200
        paths = client.get("/openapi.json").json()["paths"]
    expected = {
        "/v1/priors": {"get", "post"},
        "/v1/priors/{request_id}": {"get"},
        "/v1/vehicles": {"get", "post"},
        "/v1/vehicles/{vehicle_id}": {"get"},
        "/v1/libraries": {"get", "post"},
        "/v1/libraries/active": {"get", "put"},
        "/v1/libraries/active/rollback": {"post"},
        "/v1/libraries/{version}": {"get"},
        "/v1/libraries/{version}/bundle": {"get"},
        "/v1/descriptors": {"get"},
        "/healthz": {"get"},
        "/readyz": {"get"},
        "/metrics": {"get"},
    }
    assert {path: set(ops) for path, ops in paths.items()} == expected
    prior = paths["/v1/priors"]["post"]
    assert prior["responses"]["201"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "PriorResponse"
    )
    assert prior["security"] == [{"APIKeyHeader": []}]
