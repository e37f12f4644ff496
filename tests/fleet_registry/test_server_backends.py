"""The fleet server's main flow over HTTP on each registry backend: this folder's ``db_url``
fixture gives SQLite and PostgreSQL (skipped, saying why, only when PostgreSQL is absent)."""

import hashlib
import io
import shutil
import tarfile
import tempfile

import pytest

from fleet_registry.scratch import locked_temp_dir
from tests.fleet_server_fixtures import (
    assert_error,
    list_in_manifest,
    make_test_log,
    post_prior,
    stalled_writer,
)
from vertiakd import bundle_tar
from vertiakd.bundle import Bundle


@pytest.mark.slow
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


def _tar(directory):
    """The files of ``directory`` as a tar, whatever its manifest says (bundle_tar.pack_dir checks it)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for path in sorted(directory.iterdir()):
            tar.add(path, arcname=path.name)
    return buf.getvalue()


def test_a_bundle_naming_a_server_path_is_refused_alike_whether_it_exists_or_not(
    db_url, make_fleet, tmp_path
):
    fleet = make_fleet(registry_url=db_url)
    secret = tmp_path / "secret.json"
    content = b'{"token": "a file of the server"}'
    with fleet.client("admin") as admin:
        # Absolute, and relative past the root from wherever the server unpacks.
        for name in [str(secret), "../" * 32 + str(secret).lstrip("/")]:
            details = set()
            for data, exists in [(content, True), (b"{}", True), (b"{}", False)]:
                if exists:
                    secret.write_bytes(content)
                else:
                    secret.unlink()
                bundle = shutil.copytree(fleet.bundles[1], tmp_path / "evil", dirs_exist_ok=True)
                list_in_manifest(bundle, name, data)
                response = admin.post("/v1/libraries", files={"bundle": ("b.tar", _tar(bundle))})
                detail = assert_error(response, 422, "invalid_bundle", "bundle")["detail"]
                details.add(detail)
            assert len(details) == 1 and "not a bundle file name" in details.pop()
    assert [lib.version for lib in fleet.registry.list_libraries()] == [fleet.active_version]
    assert not fleet.registry.store.has(hashlib.sha256(content).hexdigest())


def test_a_library_stored_with_a_path_for_a_file_name_is_never_written_or_served(
    db_url, make_fleet, store_unchecked, tmp_path, monkeypatch
):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # where the server loads libraries
    (tmp_path / "tmp").mkdir()
    fleet = make_fleet(registry_url=db_url)
    escape = tmp_path / "escaped.json"
    files = {"config.json": b"{}", str(escape): b"overwritten", "../../escaped.json": b"overwritten"}
    version = store_unchecked(fleet.registry, files)
    with fleet.client("admin") as admin:
        body = assert_error(
            admin.put("/v1/libraries/active", json={"version": version}), 422, "invalid_library", "version"
        )
        assert "stored before file names were checked" in body["detail"]
        body = assert_error(admin.get(f"/v1/libraries/{version}/bundle"), 500, "corrupt_artifact", None)
        assert "not a bundle file name" in body["detail"]
        assert admin.get(f"/v1/libraries/{version}").json()["version"] == version  # still listed
        fleet.registry.set_active(version)  # as a server start with it active finds it
        ready = admin.get("/readyz")
    assert ready.status_code == 503 and "stored before file names were checked" in ready.json()["reason"]
    assert not escape.exists() and not (tmp_path / "tmp" / "escaped.json").exists()


@pytest.mark.slow
def test_a_restart_removes_what_a_killed_publish_left_and_keeps_what_live_ones_use(
    db_url, make_fleet, tmp_path, monkeypatch
):
    temp_dir, artifacts, prefix = tmp_path / "tmp", tmp_path / "artifacts", "vertiakd-publish-"
    temp_dir.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp_dir))  # the server's temp dir
    with stalled_writer(artifacts, temp_dir, prefix):
        pass  # SIGKILLed mid-publish: its blob written, not renamed
    [temp] = artifacts.glob("??/.tmp-*")
    [killed] = temp_dir.glob(f"{prefix}*")
    with locked_temp_dir(prefix) as live:  # another worker's publish under way
        fleet = make_fleet(registry_url=db_url, artifact_dir=artifacts)
        assert live.is_dir()
    assert not temp.exists() and not killed.exists()
    assert fleet.active_version is not None and list(temp_dir.iterdir()) == []
