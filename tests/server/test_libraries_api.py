"""/v1/libraries over HTTP: publish (validated, atomic, optional activation), list and read,
switch and roll back the active library (the engine follows), download a bundle."""

import io
import tarfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from fleet_registry.repository import Registry
from tests.fleet_server_fixtures import (
    assert_error,
    chunked_upload,
    make_test_bundle,
    make_test_log,
    post_prior,
)
from vertiakd import bundle_tar
from vertiakd.bundle import Bundle


def _publish(client, bundle_dir, activate=False, data=None):
    payload = data if data is not None else bundle_tar.pack_dir(bundle_dir)
    return client.post(
        "/v1/libraries", files={"bundle": ("b.tar", payload)}, data={"activate": str(activate).lower()}
    )


def _versions(registry):
    return sorted(lib.version for lib in registry.list_libraries())


def _served_version(fleet):
    with fleet.client("vehicle") as client:
        return post_prior(client, make_test_log(100)).json()["library_version"]


def test_publish_then_publish_again_and_read(fleet):
    new = Bundle.open(fleet.bundles[1]).version
    with fleet.client("admin") as admin:
        created = _publish(admin, fleet.bundles[1])
        again = _publish(admin, fleet.bundles[1])
        listed = admin.get("/v1/libraries").json()
        one = admin.get(f"/v1/libraries/{new[:10]}").json()
        active = admin.get("/v1/libraries/active").json()
    assert created.status_code == 201 and created.json()["created"] is True
    assert created.json()["activated"] is False and created.json()["library"]["active"] is False
    assert again.status_code == 200 and again.json()["created"] is False
    assert [lib["version"] for lib in listed] == [new, fleet.active_version]  # newest first
    assert one["version"] == new and one["preset"] == "quick" and one["has_descriptors"] is True
    assert set(one["files"]) == set(Bundle.open(fleet.bundles[1]).manifest.files)
    assert active["version"] == fleet.active_version != new
    assert _served_version(fleet) == fleet.active_version


def test_publish_with_activation_switches_the_engine(fleet):
    new = Bundle.open(fleet.bundles[1]).version
    with fleet.client("admin") as admin:
        published = _publish(admin, fleet.bundles[1], activate=True).json()
    assert published["activated"] is True and published["library"]["active"] is True
    assert fleet.active_version == new == _served_version(fleet)


def test_switch_and_roll_back_the_active_library(fleet):
    old, new = (Bundle.open(b).version for b in fleet.bundles)
    with fleet.client("admin") as admin:
        assert _publish(admin, fleet.bundles[1]).status_code == 201
        switched = admin.put("/v1/libraries/active", json={"version": new[:12]})
        assert switched.status_code == 200, switched.text
        assert switched.json()["library_version"] == new and switched.json()["actor"] == "test-admin"
        assert _served_version(fleet) == new
        rolled = admin.post("/v1/libraries/active/rollback")
        assert rolled.json()["library_version"] == old and rolled.json()["action"] == "rollback"
        assert _served_version(fleet) == old
        assert_error(
            admin.put("/v1/libraries/active", json={"version": "f" * 64}), 404, "not_found", "version"
        )
        assert_error(
            admin.put("/v1/libraries/active", json={"version": "abc"}), 422, "invalid_request", "version"
        )
        assert_error(admin.put("/v1/libraries/active", json={}), 422, "invalid_request", "version")
    assert fleet.active_version == old
    with fleet.client("operator") as operator:
        history = operator.get("/v1/libraries/activations").json()
        page = operator.get("/v1/libraries/activations", params={"limit": 1, "offset": 1}).json()
    # Newest first: the rollback, the switch, the first activation (the fleet's set-up).
    assert [(a["action"], a["library_version"]) for a in history["items"]] == [
        ("rollback", old),
        ("activate", new),
        ("activate", old),
    ]
    assert (history["total"], history["offset"], page["total"], page["offset"]) == (3, 0, 3, 1)
    assert page["items"] == history["items"][1:2]


def test_a_switch_by_another_process_is_picked_up(fleet):
    fleet.registry.publish_library(fleet.bundles[1], activate=True)  # as another worker would
    assert _served_version(fleet) == Bundle.open(fleet.bundles[1]).version


def test_a_worker_without_a_library_serves_the_first_activation_at_once(make_fleet):
    from server.active import NO_LIBRARY_CHECK_S

    fleet = make_fleet(active=False, active_check_s=3600.0)  # a switch would wait an hour to be seen
    with fleet.client("vehicle") as vehicle:
        assert vehicle.get("/readyz").status_code == 503
        fleet.registry.publish_library(fleet.bundles[0], activate=True)  # as another worker would
        time.sleep(NO_LIBRARY_CHECK_S)
        assert vehicle.get("/readyz").json()["library_version"] == Bundle.open(fleet.bundles[0]).version


def test_requests_during_a_workers_first_library_load_wait_for_it(make_fleet, monkeypatch):
    """Two vehicles asking at once: the second request arrives while the first loads the library (seconds
    on a busy machine); it waits for that load instead of answering 409 (fleet runs saw it)."""
    from server.active import NO_LIBRARY_CHECK_S, ActiveLibrary

    fleet = make_fleet(active=False, active_check_s=3600.0, socket=True)
    loading, release = threading.Event(), threading.Event()
    load = ActiveLibrary.load

    def slow_load(self, version):
        loading.set()
        assert release.wait(30)
        return load(self, version)

    monkeypatch.setattr(ActiveLibrary, "load", slow_load)
    fleet.registry.publish_library(fleet.bundles[0], activate=True)
    # The worker read the registry at start-up; a request within NO_LIBRARY_CHECK_S of that read would be
    # answered without a load (the full suite got there in time and waited 30 s for a load never begun).
    time.sleep(NO_LIBRARY_CHECK_S)
    log = make_test_log(600, seed=1)
    with fleet.client("vehicle") as first, fleet.client("vehicle") as second, ThreadPoolExecutor(2) as pool:
        ahead = pool.submit(post_prior, first, log)
        assert loading.wait(30)
        behind = pool.submit(post_prior, second, log)  # within NO_LIBRARY_CHECK_S of the first's check
        time.sleep(0.05)
        release.set()
        assert ahead.result().status_code == behind.result().status_code == 201, behind.result().text


def test_invalid_bundles_are_refused_and_leave_nothing(fleet, tmp_path):
    before = _versions(fleet.registry)
    members = {}
    with tarfile.open(fileobj=io.BytesIO(bundle_tar.pack_dir(fleet.bundles[1]))) as tar:
        for info in tar:
            members[info.name] = tar.extractfile(info).read()
    members["coefficients.safetensors"] = members["coefficients.safetensors"][:-1] + b"!"
    tampered = io.BytesIO()
    with tarfile.open(fileobj=tampered, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    unservable = make_test_bundle(tmp_path / "unservable", seed=7)
    with fleet.client("admin") as admin:
        assert_error(_publish(admin, None, data=b"not a tar"), 422, "invalid_bundle", "bundle")
        body = assert_error(_publish(admin, None, data=tampered.getvalue()), 422, "invalid_bundle", "bundle")
        assert "coefficients.safetensors" in body["detail"]
        body = assert_error(_publish(admin, unservable, activate=True), 422, "invalid_bundle", "bundle")
        assert "cannot serve priors" in body["detail"]
        assert_error(admin.post("/v1/libraries", data={"activate": "true"}), 422, "invalid_request", "bundle")
        maybe = admin.post(
            "/v1/libraries",
            files={"bundle": ("b.tar", bundle_tar.pack_dir(fleet.bundles[1]))},
            data={"activate": "maybe"},
        )
        assert_error(maybe, 422, "invalid_request", "activate")
    assert _versions(fleet.registry) == before


def test_switching_to_a_library_the_engine_refuses_is_422(fleet, tmp_path):
    unservable = make_test_bundle(tmp_path / "unservable", seed=7)
    version = fleet.registry.publish_library(unservable).library.version  # stored by other means
    with fleet.client("admin") as admin:
        body = assert_error(
            admin.put("/v1/libraries/active", json={"version": version}), 422, "invalid_library", "version"
        )
    assert "cannot serve priors" in body["detail"]
    assert fleet.active_version != version and _served_version(fleet) == fleet.active_version


def test_a_publish_interrupted_by_an_exception_leaves_the_registry_as_it_was(fleet, monkeypatch):
    before, active = _versions(fleet.registry), fleet.active_version

    def fail(*_args, **_kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(Registry, "_activate", fail)  # after the library rows, inside the transaction
    with fleet.client("admin") as admin:
        assert_error(_publish(admin, fleet.bundles[1], activate=True), 500, "internal_error", None)
    assert _versions(fleet.registry) == before and fleet.active_version == active
    assert _served_version(fleet) == active


def test_bundle_upload_over_the_limit_is_413(make_fleet):
    fleet = make_fleet(max_bundle_bytes=128 << 10)
    with fleet.client("admin") as admin:
        response = chunked_upload(admin, "/v1/libraries", "bundle", iter([b"\0" * (64 << 10)] * 64))
    assert_error(response, 413, "too_large", "bundle")
    assert len(fleet.registry.list_libraries()) == 1


def test_download_the_bundle(fleet, tmp_path):
    version = fleet.active_version
    with fleet.client("vehicle") as client:
        response = client.get(f"/v1/libraries/{version[:8]}/bundle")
        assert_error(client.get(f"/v1/libraries/{'0' * 64}/bundle"), 404, "not_found", "version")
        assert_error(client.get("/v1/libraries/nothing-like-it"), 404, "not_found", "version")
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/x-tar"
    assert response.headers["etag"] == f'"{version}"'
    assert response.content == bundle_tar.pack_dir(fleet.bundles[0])
    assert bundle_tar.unpack(response.content, tmp_path / "copy").version == version


@pytest.mark.parametrize(
    ("role", "status"), [(None, 401), ("revoked", 401), ("vehicle", 403), ("operator", 403)]
)
def test_publishing_and_switching_need_the_admin_scope(fleet, role, status):
    error = "unauthorized" if status == 401 else "forbidden"
    with fleet.client(role) as client:
        assert_error(_publish(client, fleet.bundles[1], activate=True), status, error, "X-API-Key")
        assert_error(
            client.put("/v1/libraries/active", json={"version": fleet.active_version}),
            status,
            error,
            "X-API-Key",
        )
        assert_error(client.post("/v1/libraries/active/rollback"), status, error, "X-API-Key")
    assert len(fleet.registry.list_libraries()) == 1


def test_reads_without_an_active_library(make_fleet):
    fleet = make_fleet(active=False)
    with fleet.client("admin") as admin:
        assert admin.get("/v1/libraries").json() == []
        assert_error(admin.get("/v1/libraries/active"), 409, "no_active_library", "library")
        assert_error(admin.post("/v1/libraries/active/rollback"), 409, "conflict", None)


def test_a_switch_committed_by_another_worker_before_the_install_is_what_gets_served(make_fleet, monkeypatch):
    """A publish-and-activate whose switch is overtaken (another worker commits its own switch between
    this one's commit and its install) must not serve its library against the registry's word."""
    from server.active import ActiveLibrary

    fleet = make_fleet(active_check_s=3600.0)  # no periodic check to hide a wrong install
    old, new = (Bundle.open(b).version for b in fleet.bundles)
    install = ActiveLibrary.install

    def overtaken(self, version, engine):
        fleet.registry.set_active(old, actor="another-worker")
        install(self, version, engine)

    monkeypatch.setattr(ActiveLibrary, "install", overtaken)
    with fleet.client("admin") as admin:
        assert _publish(admin, fleet.bundles[1], activate=True).status_code == 201
    assert fleet.active_version == old != new
    assert _served_version(fleet) == old
