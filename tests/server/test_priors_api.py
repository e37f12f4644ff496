"""POST/GET /v1/priors over HTTP (in process; on a socket where the connection matters): the prior, its
record, and every kind of bad input."""

import io
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from server.routes import priors
from tests.fleet_server_fixtures import (
    WINDOW,
    assert_error,
    chunked_upload,
    make_test_log,
    npy_header,
    post_prior,
    raw_log_bytes,
    with_members,
)
from vertiakd import logs
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.logs import log_bytes, read_log
from vertiakd.prior import PriorEngine


def test_prior_equals_the_engine_in_process_and_is_recorded(fleet):
    log = make_test_log(600, seed=3)
    with fleet.client() as client:
        response = post_prior(client, log, config="1.2,0.7,1.1")
        assert response.status_code == 201, response.text
        body = response.json()
        stored = client.get(f"/v1/priors/{body['request_id']}")

    engine = PriorEngine.from_bundle(Bundle.open(fleet.bundles[0]))
    local = engine.prior(read_log(log_bytes(log)), VehicleConfig.parse("1.2,0.7,1.1"))
    np.testing.assert_array_equal(body["alpha_prior"], local.alpha_prior)
    assert body["descriptors"] == [
        {"descriptor": d.descriptor, "swd": d.swd, "weight": d.weight, "retained": d.retained}
        for d in local.descriptors
    ]
    assert body["retained"] == [d.descriptor for d in local.descriptors if d.retained]
    assert body["library_version"] == fleet.active_version == engine.version
    assert body["conditional"] is True and body["config_source"] == "request"
    assert body["configuration"] == {"mass_scale": 1.2, "tire_friction": 0.7, "spring_scale": 1.1}
    assert (body["transitions"], body["windows"]) == (600, local.windows)
    assert body["out_of_distribution"] == local.out_of_distribution
    assert body["ood_score"] == local.ood_score
    assert body["requested_by"] == "test-vehicle"

    assert body["ood_threshold"] == local.ood_threshold
    assert set(body["phases_ms"]) == {"upload", "queue", "read", "engine"}

    assert stored.status_code == 200
    assert stored.json() == {k: v for k, v in body.items() if k in stored.json()}
    record = fleet.registry.get_prior(body["request_id"])
    assert record.api_key_id == fleet.key_ids["vehicle"] and record.alpha_prior == tuple(body["alpha_prior"])


def test_a_priors_window_embeddings_in_the_latent_plane(fleet):
    log = make_test_log(600, seed=3)
    with fleet.client() as client:
        body = post_prior(client, log, config="1.2,0.7,1.1").json()
        url = f"/v1/priors/{body['request_id']}/embeddings"
        first = client.get(url, params={"limit": 5}).json()
        rest = client.get(url, params={"offset": 5, "limit": 1000}).json()
    with fleet.client("operator") as operator:
        assert operator.get(url).status_code == 200  # operators read every prior
    engine = PriorEngine.from_bundle(Bundle.open(fleet.bundles[0]))
    local = engine.prior(read_log(log_bytes(log)), VehicleConfig.parse("1.2,0.7,1.1"))
    plane = engine.models.descriptors.project(local.embeddings)[:, :2]
    assert first["total"] == rest["total"] == body["windows"] == len(plane)
    assert (first["offset"], rest["offset"], first["library_version"]) == (0, 5, fleet.active_version)
    points = [[p["x"], p["y"]] for p in first["items"] + rest["items"]]
    np.testing.assert_allclose(points, plane, rtol=1e-12)
    with fleet.client(None) as anonymous:
        assert_error(anonymous.get(url), 401, "unauthorized", "X-API-Key")
    with fleet.client() as client:
        assert_error(client.get(f"/v1/priors/{'0' * 32}/embeddings"), 404, "not_found", "request_id")


def test_a_prior_says_where_its_time_went_in_server_timing(fleet):
    with fleet.client() as client:
        response = post_prior(client, make_test_log(600, seed=3))
    assert response.status_code == 201, response.text
    phases = dict(part.split(";dur=") for part in response.headers["Server-Timing"].split(", "))
    assert list(phases) == ["upload", "queue", "read", "engine", "record"]
    assert all(float(ms) >= 0 for ms in phases.values())
    # The engine's figure is the one the registry keeps for the request, in ms to the header's digits.
    stored = fleet.registry.get_prior(response.json()["request_id"]).latency_ms
    assert float(phases["engine"]) == pytest.approx(stored, abs=0.006)
    assert float(phases["upload"]) > 0  # measured from the request's arrival, before the multipart parse


def test_config_forms_and_the_vehicles_own_configuration(fleet):
    log = make_test_log(200)
    key = fleet.key_ids["vehicle"]
    fleet.registry.create_vehicle("rover-7", "Rover 7", VehicleConfig.parse("0.9,0.8,1.5"), bind_key=key)
    fleet.registry.create_vehicle("bare", "No config", bind_key=key)
    with fleet.client() as client:
        text = post_prior(client, log, config="0.9, 0.8, 1.5").json()
        as_list = post_prior(client, log, config="[0.9, 0.8, 1.5]").json()
        as_object = post_prior(
            client, log, config='{"mass_scale": 0.9, "tire_friction": 0.8, "spring_scale": 1.5}'
        ).json()
        from_vehicle = post_prior(client, log, vehicle_id="rover-7").json()
        overridden = post_prior(client, log, vehicle_id="rover-7", config="1,0.7,1").json()
        unconditional = post_prior(client, log, vehicle_id="bare").json()
        history = client.get("/v1/priors", params={"vehicle_id": "rover-7"}).json()
    assert (
        text["alpha_prior"]
        == as_list["alpha_prior"]
        == as_object["alpha_prior"]
        == from_vehicle["alpha_prior"]
    )
    assert from_vehicle["config_source"] == "vehicle" and from_vehicle["vehicle_id"] == "rover-7"
    assert overridden["config_source"] == "request" and overridden["alpha_prior"] != text["alpha_prior"]
    assert unconditional["conditional"] is False and unconditional["configuration"] is None
    assert unconditional["config_source"] is None
    assert [p["request_id"] for p in history] == [overridden["request_id"], from_vehicle["request_id"]]


def test_out_of_range_config_is_served_with_a_warning(fleet):
    with fleet.client() as client:
        body = post_prior(client, make_test_log(100), config="2.5,0.7,1").json()
    assert body["conditional"] is True
    assert any("mass_scale=2.5 outside [0.5, 2]" in w for w in body["warnings"]), body["warnings"]
    assert fleet.registry.get_prior(body["request_id"]).warnings == tuple(body["warnings"])


def test_out_of_range_config_is_refused_when_the_policy_says_so(make_fleet):
    fleet = make_fleet(out_of_range_config="reject")
    with fleet.client() as client:
        assert_error(
            post_prior(client, make_test_log(100), config="1,0.95,1"), 422, "config_out_of_range", "config"
        )
        assert post_prior(client, make_test_log(100), config="1,0.9,1").status_code == 201


@pytest.mark.parametrize(
    "text",
    [
        "1,2",
        "a,b,c",
        "[1, 2, 3, 4]",
        '{"mass_scale": 1}',
        "1,nan,1",
        "-1,0.7,1",
        "{oops",
        "1e308,1e308,1e308",
        "[" * 100_000 + "]" * 100_000,
        '{"mass_scale": ' + "[" * 100_000 + "]" * 100_000 + "}",
    ],
)
def test_bad_config_text_names_config(fleet, text):
    with fleet.client() as client:
        assert_error(post_prior(client, make_test_log(100), config=text), 422, "invalid_config", "config")


def test_a_configuration_is_bounded_and_an_empty_field_is_refused(fleet):
    with fleet.client() as client:
        huge = assert_error(
            post_prior(client, make_test_log(100), config="1e308,0.7,1"), 422, "invalid_config", "config"
        )
        assert "mass_scale: Input should be less than or equal to 10" in huge["detail"]
        assert post_prior(client, make_test_log(100), config="10,0.3,3").status_code == 201
        # FastAPI would read an empty field as one left out: config= gave an unconditional prior.
        for field in ("config", "vehicle_id"):
            assert_error(post_prior(client, make_test_log(100), **{field: ""}), 422, "invalid_request", field)
    assert len(fleet.registry.list_priors()) == 1


def _bad_logs():
    log = make_test_log(100)
    x_nan = log.x.copy()
    x_nan[5, 3] = np.nan
    inf_next = log.x_next.copy()
    inf_next[0, 0] = np.inf
    return {
        "not an archive": (b"this is not a log", "log"),
        "empty file": (b"", "log"),
        "truncated": (log_bytes(log)[:500], "log"),
        "NaN in x": (raw_log_bytes(log, x=x_nan), "log.x"),
        "Inf in x_next": (raw_log_bytes(log, x_next=inf_next), "log.x_next"),
        "wrong shape of u": (raw_log_bytes(log, u=np.zeros((100, 3), np.float32)), "log.u"),
        "rows disagree": (raw_log_bytes(log, t=np.zeros(99, np.float32)), "log.t"),
        "patch shape": (raw_log_bytes(log, elev_patch=np.zeros((100, 4, 4), np.float16)), "log.elev_patch"),
    }


def _deep_metadata(log) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.frombuffer(b'{"extra": {"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}}", np.uint8))
    return with_members(log_bytes(log), metadata=buf.getvalue())


def test_a_header_claiming_2_40_rows_is_422_naming_the_member_and_its_shape(fleet):
    data = with_members(log_bytes(make_test_log(4)), x=npy_header("<f4", (2**40, 8)))
    assert len(data) < 32 << 10
    with fleet.client() as client:
        body = assert_error(post_prior(client, data), 422, "invalid_log", "log.x")
        assert "(1099511627776, 8)" in body["detail"]
        assert_error(
            post_prior(client, _deep_metadata(make_test_log(100))), 422, "invalid_log", "log.metadata"
        )


def test_a_log_over_the_row_limit_is_refused_before_its_arrays_are_decompressed(make_fleet, monkeypatch):
    fleet = make_fleet(max_transitions=300)
    read, real = [], logs._read_array
    monkeypatch.setattr(logs, "_read_array", lambda zf, name: read.append(name) or real(zf, name))
    with fleet.client() as client:
        body = assert_error(post_prior(client, make_test_log(301)), 422, "transitions_out_of_range", "log")
        assert "301 transitions" in body["detail"]
        assert set(read) == {"metadata"}  # the JSON, read to learn the patch size; no array
        assert post_prior(client, make_test_log(300)).status_code == 201
    assert "x" in read


@pytest.mark.parametrize("case", sorted(_bad_logs()))
def test_malformed_logs_are_422_naming_the_field(fleet, case):
    data, field = _bad_logs()[case]
    with fleet.client() as client:
        assert_error(post_prior(client, data), 422, "invalid_log", field)
    assert fleet.registry.list_priors() == []


def test_transition_bounds(make_fleet):
    fleet = make_fleet(max_transitions=300)
    with fleet.client() as client:
        too_few = assert_error(
            post_prior(client, make_test_log(WINDOW - 1)), 422, "transitions_out_of_range", "log"
        )
        assert f"L={WINDOW}" in too_few["detail"]
        assert post_prior(client, make_test_log(WINDOW)).status_code == 201
        assert post_prior(client, make_test_log(300)).status_code == 201
        assert_error(post_prior(client, make_test_log(301)), 422, "transitions_out_of_range", "log")
        # Enough transitions in all, but no episode long enough for one window: the engine says so.
        assert_error(
            post_prior(client, make_test_log(4 * WINDOW - 4, episodes=4)), 422, "invalid_prior_input", "log"
        )


def test_a_log_the_library_cannot_read_names_the_field(fleet):
    with fleet.client() as client:
        body = assert_error(
            post_prior(client, make_test_log(100, patch=4)), 422, "invalid_prior_input", "log.elev_patch"
        )
    assert "4 px" in body["detail"]


def test_uploads_over_the_limit_are_413_while_streaming(make_fleet):
    # On a socket: the server stops reading a body chunked over the wire, and answers on that connection.
    fleet = make_fleet(max_upload_bytes=1 << 20, socket=True)
    chunk = b"\0" * (64 << 10)
    with fleet.client() as client:
        declared = client.post("/v1/priors", files={"log": ("big.npz", chunk * 32)})
        body = assert_error(declared, 413, "too_large", "log")
        assert "1048576 bytes" in body["detail"]
        streamed = chunked_upload(client, "/v1/priors", "log", iter([chunk] * 1000))  # 64 MiB, no length
        assert streamed.request.headers.get("transfer-encoding") == "chunked"
        assert "content-length" not in streamed.request.headers
        assert_error(streamed, 413, "too_large", "log")
        assert post_prior(client, make_test_log(100)).status_code == 201  # the server is fine


def test_unknown_vehicle_is_404_naming_vehicle_id(fleet):
    with fleet.client() as client:
        body = assert_error(
            post_prior(client, make_test_log(100), vehicle_id="ghost"), 404, "not_found", "vehicle_id"
        )
        assert "ghost" in body["detail"]
        assert_error(client.get("/v1/priors/0123abcd"), 404, "not_found", "request_id")
        assert_error(client.get("/v1/priors", params={"vehicle_id": "ghost"}), 404, "not_found", "vehicle_id")
        assert_error(client.get("/v1/priors", params={"limit": 0}), 422, "invalid_request", "limit")


def test_an_unexpected_error_is_500_closing_the_connection(make_fleet, monkeypatch):
    fleet = make_fleet(socket=True)  # the connection the 500 closes, and a new one after it

    def broken(self, log, config=None):
        raise RuntimeError("a bug")

    monkeypatch.setattr(PriorEngine, "prior", broken)
    with fleet.client() as client:
        response = post_prior(client, make_test_log(100))
        assert_error(response, 500, "internal_error", None)
        assert response.headers["connection"] == "close"
        monkeypatch.undo()
        assert post_prior(client, make_test_log(100)).status_code == 201  # on a new connection


def test_missing_log_field(fleet):
    with fleet.client() as client:
        assert_error(client.post("/v1/priors", data={"config": "1,0.7,1"}), 422, "invalid_request", "log")


def test_no_active_library_is_409(make_fleet):
    fleet = make_fleet(active=False)
    with fleet.client() as client:
        assert_error(post_prior(client, make_test_log(100)), 409, "no_active_library", "library")


@pytest.mark.parametrize(
    ("role", "headers", "status"),
    [
        (None, {}, 401),
        (None, {"X-API-Key": "vak_000000000000_not-a-real-secret"}, 401),
        (None, {"X-API-Key": "garbage"}, 401),
        ("revoked", {}, 401),
        ("operator", {}, 403),
    ],
)
def test_prior_auth_failures(fleet, role, headers, status):
    with fleet.client(role, headers=headers) as client:
        response = post_prior(client, make_test_log(100))
    assert_error(response, status, "unauthorized" if status == 401 else "forbidden", "X-API-Key")
    assert fleet.registry.list_priors() == []


@pytest.mark.slow
def test_32_concurrent_requests_all_succeed(make_fleet):
    fleet = make_fleet(socket=True)  # 32 connections to the real server at once
    data = log_bytes(make_test_log(128, seed=5))
    with fleet.client() as client, ThreadPoolExecutor(32) as pool:
        responses = list(pool.map(lambda _: post_prior(client, data), range(32)))
    assert [r.status_code for r in responses] == [201] * 32
    bodies = [r.json() for r in responses]
    assert len({b["request_id"] for b in bodies}) == 32
    assert all(b["alpha_prior"] == bodies[0]["alpha_prior"] for b in bodies)
    assert len(fleet.registry.list_priors()) == 32


@pytest.mark.slow
def test_a_request_over_the_timeout_is_503_and_the_server_recovers(make_fleet, monkeypatch):
    # 1 s of margin on both sides: under the full suite a 100-row upload once took over 0.3 s to arrive.
    fleet = make_fleet(request_timeout_s=1.0, socket=True)
    fast = PriorEngine.prior
    abandoned = threading.Event()

    def slow(self, log, config=None):
        time.sleep(2.0)
        try:
            return fast(self, log, config)
        finally:
            abandoned.set()

    monkeypatch.setattr(PriorEngine, "prior", slow)
    with fleet.client() as client:
        assert_error(post_prior(client, make_test_log(100)), 503, "timeout", None)
        monkeypatch.setattr(PriorEngine, "prior", fast)
        # The computation the timed-out request abandoned keeps its prior slot (and core) until it ends;
        # then the server answers as before.
        assert abandoned.wait(5.0)
        assert post_prior(client, make_test_log(100)).status_code == 201


@pytest.mark.slow
def test_a_timed_out_prior_is_not_recorded_and_queued_ones_are_not_computed(make_fleet, monkeypatch):
    """One prior slot, two requests over the timeout: the running one finishes but records nothing, the
    queued one never reaches the engine; neither client's 503 hides a recorded prior."""
    fleet = make_fleet(request_timeout_s=1.0, prior_slots=1, socket=True)
    fast = PriorEngine.prior
    calls, finished = [], threading.Event()

    def slow(self, log, config=None):
        calls.append(1)
        time.sleep(2.0)
        try:
            return fast(self, log, config)
        finally:
            finished.set()

    monkeypatch.setattr(PriorEngine, "prior", slow)

    def request(_):
        with fleet.client() as client:
            return post_prior(client, make_test_log(100))

    with ThreadPoolExecutor(2) as pool:
        answers = list(pool.map(request, range(2)))
    for answer in answers:
        assert_error(answer, 503, "timeout", None)
    assert finished.wait(5.0)
    time.sleep(0.5)  # the queued request's turn at the slot, had it not been skipped
    assert len(calls) == 1 and fleet.registry.list_priors() == []
    monkeypatch.setattr(PriorEngine, "prior", fast)
    with fleet.client() as client:
        assert post_prior(client, make_test_log(100)).status_code == 201
    assert len(fleet.registry.list_priors()) == 1


@pytest.mark.parametrize("slots", [1, 2])
@pytest.mark.slow
def test_prior_slots_bound_how_many_logs_are_read_and_priors_computed_at_once(make_fleet, monkeypatch, slots):
    fleet = make_fleet(prior_slots=slots)
    lock, running, peak = threading.Lock(), [0], [0]

    def counted(work):
        def run(*args, **kwargs):
            with lock:
                running[0] += 1
                peak[0] = max(peak[0], running[0])
            try:
                time.sleep(0.05)  # long enough for the other requests to arrive meanwhile
                return work(*args, **kwargs)
            finally:
                with lock:
                    running[0] -= 1

        return run

    monkeypatch.setattr(PriorEngine, "prior", counted(PriorEngine.prior))
    monkeypatch.setattr(priors, "read_log", counted(priors.read_log))
    data = log_bytes(make_test_log(100))
    with fleet.client() as client, ThreadPoolExecutor(6) as pool:
        codes = [r.status_code for r in pool.map(lambda _: post_prior(client, data), range(6))]
    assert codes == [201] * 6
    assert peak[0] == slots


def test_a_one_minute_prior_does_not_wait_behind_longer_logs_queued_before_it(make_fleet, monkeypatch):
    """One prior slot, busy; a long log queued, then a short one: the short one computes first (the
    slots take the fewest declared transitions first), so a one-minute prior never queues behind
    hour-long logs (bench.server_load: first come, first served, valid priors waited 20+ s)."""
    from server.slots import PriorSlots

    fleet = make_fleet(prior_slots=1)
    fast, submit = PriorEngine.prior, PriorSlots.submit
    order, submitted, gate = [], threading.Semaphore(0), threading.Event()

    def gated(self, log, config=None):
        order.append(len(log))
        assert gate.wait(10.0)
        return fast(self, log, config)

    def counted(self, fn, *, size):
        try:
            return submit(self, fn, size=size)
        finally:
            submitted.release()

    monkeypatch.setattr(PriorEngine, "prior", gated)
    monkeypatch.setattr(PriorSlots, "submit", counted)

    def request(n):
        with fleet.client() as client:
            return post_prior(client, make_test_log(n, seed=n)).status_code

    with ThreadPoolExecutor(3) as pool:
        answers = []
        for n in (WINDOW + 1, 3000, WINDOW + 2):  # the slot's, then a long one, then a short one
            answers.append(pool.submit(request, n))
            assert submitted.acquire(timeout=10.0)
        gate.set()
        assert [a.result() for a in answers] == [201] * 3
    assert order == [WINDOW + 1, WINDOW + 2, 3000]
