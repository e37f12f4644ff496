"""Probes, metrics and the OpenAPI page over HTTP, without keys."""

import re

from prometheus_client.parser import text_string_to_metric_families

from tests.fleet_server_fixtures import assert_error, make_test_log, post_prior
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
        "/v1/priors/{request_id}/embeddings": {"get"},
        "/v1/vehicles": {"get", "post"},
        "/v1/vehicles/{vehicle_id}": {"get"},
        "/v1/libraries": {"get", "post"},
        "/v1/libraries/active": {"get", "put"},
        "/v1/libraries/active/rollback": {"post"},
        "/v1/libraries/activations": {"get"},
        "/v1/libraries/{version}": {"get"},
        "/v1/libraries/{version}/bundle": {"get"},
        "/v1/descriptors": {"get"},
        "/v1/descriptors/embeddings": {"get"},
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


def test_a_405_allows_every_method_of_its_path(fleet):
    """OPTIONS (and any other method a path does not answer) is 405 with an ``Allow`` that lists every
    documented method of the path: Starlette's named only those of the first route that matched
    (``Allow: POST`` on /v1/priors, which answers GET too). What make fuzz checks on every 405."""
    with fleet.client("admin") as client:
        paths = client.get("/openapi.json").json()["paths"]
        for path, operations in paths.items():
            concrete = re.sub(r"\{[a-z_]+\}", "x", path)
            for method in ("OPTIONS", "DELETE"):
                response = client.request(method, concrete)
                assert_error(response, 405, "method_not_allowed", None)
                assert set(response.headers["allow"].split(", ")) == {m.upper() for m in operations}, path


def test_an_unparseable_body_is_a_documented_400(fleet):
    """A JSON body that is not even text, or a broken multipart body: 400 naming ``body``, in the OpenAPI
    of every route that takes a body."""
    with fleet.client("admin") as client:
        paths = client.get("/openapi.json").json()["paths"]
        bad_json = client.put(
            "/v1/libraries/active", content=b"\x1fJ\xe7", headers={"Content-Type": "application/json"}
        )
        boundary = "b0undary"
        bad_form = client.post(
            "/v1/priors",
            content=f"--{boundary}\r\n-668--{boundary}--\r\n".encode(),
            headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        )
    assert_error(bad_json, 400, "bad_request", "body")
    assert_error(bad_form, 400, "bad_request", "body")
    for path, method in [
        ("/v1/libraries/active", "put"),
        ("/v1/libraries", "post"),
        ("/v1/priors", "post"),
        ("/v1/vehicles", "post"),
    ]:
        assert "400" in paths[path][method]["responses"], (path, method)
