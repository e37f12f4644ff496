"""The repository API, each test on SQLite and on PostgreSQL (see conftest.py)."""

import json
import math
import os
import re
import threading
from datetime import UTC, datetime

import pytest
import torch
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, event, func, inspect, select
from sqlalchemy.orm import Session

from fleet_registry import (
    MAX_OFFSET,
    Conflict,
    CorruptArtifactError,
    InvalidInput,
    NewPrior,
    NotFound,
    open_registry,
)
from fleet_registry import models as m
from fleet_registry.repository import alembic_config, create_registry_engine
from tests.fleet_server_fixtures import list_in_manifest
from vertiakd.bundle import Bundle, BundleError
from vertiakd.config import VehicleConfig


def _count(engine: Engine, model: type[m.Base]) -> int:
    with engine.connect() as connection:
        return connection.execute(select(func.count()).select_from(model)).scalar_one()


def _prior(library_version, vehicle_id=None, **overrides):
    fields = dict(
        library_version=library_version,
        conditional=True,
        configuration=VehicleConfig(mass_scale=1.2, tire_friction=0.7, spring_scale=1.0),
        descriptor_ids=[3, 0, 1],
        swd=[0.2, 0.5, 1.5],
        weights=[0.8, 0.15, 0.05],
        retained=[3, 0],
        alpha_prior=[0.1] * 8,
        latency_ms=12.5,
        vehicle_id=vehicle_id,
        warnings=["tire_friction near the edge of the training range"],
        requested_by="team-a",
    )
    fields.update(overrides)
    return NewPrior(**fields)


# --- vehicles --------------------------------------------------------------------------------


def test_vehicles_create_get_list_and_errors(registry):
    config = VehicleConfig(mass_scale=1.6, tire_friction=0.8, spring_scale=1.6)
    a = registry.create_vehicle("rover-1", "Rover one", config)
    b = registry.create_vehicle("rover_2.b", "Rover two")
    assert a.configuration == config and b.configuration is None
    assert a.created_at.tzinfo is not None
    assert registry.get_vehicle("rover-1") == a
    assert [v.id for v in registry.list_vehicles()] == ["rover-1", "rover_2.b"]
    assert [v.id for v in registry.list_vehicles(limit=1, offset=1)] == ["rover_2.b"]
    with pytest.raises(Conflict, match="vehicle 'rover-1' already exists"):
        registry.create_vehicle("rover-1", "again")
    with pytest.raises(NotFound, match="vehicle 'ghost' not found"):
        registry.get_vehicle("ghost")
    for bad in ["", "has space", "../x", "-lead", "x" * 65]:
        with pytest.raises(InvalidInput, match="vehicle_id"):
            registry.create_vehicle(bad, "n")
    with pytest.raises(InvalidInput, match="name: must be 1 to 200"):
        registry.create_vehicle("ok", "   ")
    with pytest.raises(InvalidInput, match="limit"):
        registry.list_vehicles(limit=0)
    assert len(registry.list_vehicles()) == 2


# --- libraries -------------------------------------------------------------------------------


def test_publish_get_list_and_export_round_trip(registry, make_bundle, tmp_path):
    path = make_bundle(0)
    original = Bundle.open(path)
    published = registry.publish_library(path)
    lib = published.library
    assert published.created and not lib.active
    assert lib.version == original.version and lib.manifest == original.manifest
    assert (lib.preset, lib.config_digest, lib.metrics) == ("quick", "digest-0", {"val_mse": 0.01})
    assert (
        lib.descriptors == original.document("descriptors") and lib.descriptors["clusters"][0]["size"] == 40
    )
    for name, entry in original.manifest.files.items():
        assert registry.store.get(entry.sha256) == original.file_bytes(name)
    assert registry.get_library(lib.version[:8]) == lib
    with pytest.raises(NotFound, match="library"):
        registry.get_library("0" * 64)

    files = registry.bundle_files(lib.version)
    assert files.manifest == original.manifest
    assert files.files == {name: original.file_bytes(name) for name in original.manifest.files}
    exported = Bundle.open(registry.export_bundle(lib.version, tmp_path / "export" / "b"))
    assert exported.version == lib.version
    assert torch.equal(exported.tensors("basis")["weight"], original.tensors("basis")["weight"])
    assert exported.document("descriptors") == lib.descriptors
    with pytest.raises(InvalidInput, match="already exists"):
        registry.export_bundle(lib.version, tmp_path / "export" / "b")

    second = registry.publish_library(make_bundle(1, descriptors=False)).library
    assert second.descriptors is None
    assert [x.version for x in registry.list_libraries()] == [second.version, lib.version]


def test_publishing_the_same_version_twice_is_idempotent(registry, make_bundle):
    path = make_bundle(0)
    first = registry.publish_library(path)
    again = registry.publish_library(path, activate=True)
    assert first.created and not again.created
    assert again.library.version == first.library.version and again.library.active
    assert again.library.created_at == first.library.created_at
    assert len(registry.list_libraries()) == 1
    assert _count(registry.engine, m.LibraryArtifact) == len(first.library.manifest.files)


def test_concurrent_publishes_of_one_bundle_create_it_once(registry, make_bundle):
    path = make_bundle(0)
    results, errors = [], []

    def publish():
        try:
            results.append(registry.publish_library(path))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=publish) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sorted(r.created for r in results) == [False, False, False, True]
    assert len(registry.list_libraries()) == 1


def test_a_bundle_that_fails_verification_is_refused(registry, make_bundle):
    path = make_bundle(0)
    (path / "config.json").write_text('{"seed": 99}')
    with pytest.raises(BundleError, match="config.json: content hash mismatch"):
        registry.publish_library(path)
    assert registry.list_libraries() == []
    assert not any(registry.store.root.iterdir()), "nothing is stored from a bundle that fails to verify"


class Injected(RuntimeError):
    pass


def _raise(*_args, **_kwargs):
    raise Injected("injected failure")


@pytest.mark.parametrize("where", ["store put", "library row", "artifact row", "activation", "commit"])
def test_a_publish_interrupted_anywhere_leaves_the_registry_as_it_was(
    registry, make_bundle, monkeypatch, where
):
    before = registry.publish_library(make_bundle(0), activate=True).library
    history = registry.activation_history()
    counts = {
        model: _count(registry.engine, model) for model in (m.Library, m.LibraryArtifact, m.ActiveLibrary)
    }
    path = make_bundle(1)

    target, name = {
        "library row": (m.Library, "before_insert"),
        "artifact row": (m.LibraryArtifact, "before_insert"),
        "activation": (m.LibraryActivation, "before_insert"),
        "commit": (Session, "before_commit"),
    }.get(where, (None, ""))
    if target is None:
        puts = []
        real_put = registry.store.put

        def failing_put(data):
            puts.append(data)
            if len(puts) == 2:
                raise Injected("disk full")
            return real_put(data)

        monkeypatch.setattr(registry.store, "put", failing_put)
    else:
        event.listen(target, name, _raise)
    try:
        with pytest.raises(Injected):
            registry.publish_library(path, activate=True)
    finally:
        if target is None:
            monkeypatch.undo()
        else:
            event.remove(target, name, _raise)

    assert [lib.version for lib in registry.list_libraries()] == [before.version]
    assert registry.active_library() == before
    assert registry.activation_history() == history
    assert {model: _count(registry.engine, model) for model in counts} == counts
    # The blobs it stored went with it; the one it shares with the first library stays.
    assert {sha for sha, _ in registry.store.blobs()} == _referenced(before)
    retried = registry.publish_library(path, activate=True)
    assert retried.created and registry.active_library() == retried.library


def _referenced(*libraries):
    return {entry.sha256 for lib in libraries for entry in lib.manifest.files.values()}


def test_gc_removes_the_blobs_no_library_refers_to_and_waits_for_publishes(registry, make_bundle):
    kept = registry.publish_library(make_bundle(0), activate=True).library
    orphan = registry.store.put(b"left by a publish that was killed")
    event.listen(m.Library, "before_insert", _raise)
    try:
        # While another publish is under way (it may share blobs) a failed one leaves its blobs to gc.
        with registry.store.locked(exclusive=False), pytest.raises(Injected):
            registry.publish_library(make_bundle(1))
    finally:
        event.remove(m.Library, "before_insert", _raise)
    stored = {sha: size for sha, size in registry.store.blobs()}
    garbage = sorted((sha, size) for sha, size in stored.items() if sha not in _referenced(kept))
    assert orphan in dict(garbage) and len(garbage) > 1

    assert sorted(registry.collect_garbage(dry_run=True)) == garbage
    assert dict(registry.store.blobs()) == stored, "a dry run removes nothing"

    results = []
    with registry.store.locked(exclusive=False):  # a publish between its first put and its commit
        gc = threading.Thread(target=lambda: results.append(registry.collect_garbage()))
        gc.start()
        gc.join(0.5)
        assert gc.is_alive() and not results, "gc waits for publishes under way"
    gc.join()
    assert sorted(results[0]) == garbage
    assert {sha for sha, _ in registry.store.blobs()} == _referenced(kept)
    assert registry.collect_garbage() == []
    assert registry.bundle_files(kept.version).manifest == kept.manifest


def test_active_switch_history_and_rollback(registry, make_bundle):
    assert registry.active_library() is None
    with pytest.raises(Conflict, match="no library is active"):
        registry.rollback_active()
    a, b, c = (registry.publish_library(make_bundle(seed)).library.version for seed in range(3))
    registry.set_active(a, actor="ops")
    with pytest.raises(Conflict, match="first active one"):
        registry.rollback_active()
    registry.set_active(b[:10])
    registry.set_active(c)
    assert registry.set_active(c).library_version == c, "activating the active library is a no-op"
    assert registry.active_library().version == c
    assert {lib.version: lib.active for lib in registry.list_libraries()} == {a: False, b: False, c: True}
    assert registry.rollback_active(actor="ops").library_version == b
    assert registry.active_library().version == b
    assert registry.rollback_active().library_version == a
    with pytest.raises(Conflict, match="nothing before it"):
        registry.rollback_active()
    assert registry.active_library().version == a
    history = registry.activation_history()
    assert [(h.library_version, h.action) for h in history] == [
        (a, "rollback"),
        (b, "rollback"),
        (c, "activate"),
        (b, "activate"),
        (a, "activate"),
    ]
    assert history[-1].actor == "ops"
    with pytest.raises(NotFound, match="library 'deadbeefdeadbeef' not found"):
        registry.set_active("deadbeefdeadbeef")
    assert registry.active_library().version == a


def test_version_prefixes_resolve_only_when_unique_and_long_enough(registry):
    shared = "abcdef01"
    versions = [
        shared + tail * 56 for tail in "01"
    ]  # rows written directly: no two real hashes share 8 digits
    with Session(registry.engine) as session, session.begin():
        for v in versions:
            manifest = {"version": v, "preset": "quick", "config_digest": "d", "files": {}}
            session.add(
                m.Library(version=v, preset="quick", config_digest="d", manifest=manifest, metrics={})
            )
    with pytest.raises(Conflict, match="prefix 'abcdef01' is ambiguous"):
        registry.get_library(shared)
    assert registry.get_library(shared + "1").version == versions[1]
    assert registry.get_library(versions[0]).version == versions[0]
    with pytest.raises(NotFound, match="library 'bcdef01' not found"):
        registry.get_library("bcdef01")  # unique, but shorter than 8 digits
    with pytest.raises(NotFound):
        registry.get_library("ABCDEF01")


def test_a_corrupted_artifact_is_detected_and_never_served(registry, make_bundle, tmp_path):
    lib = registry.publish_library(make_bundle(0), activate=True).library
    entry = lib.manifest.files["basis.safetensors"]
    blob = registry.store.path(entry.sha256)
    os.chmod(blob, 0o644)
    blob.write_bytes(blob.read_bytes()[:-1] + b"\x00")
    with pytest.raises(CorruptArtifactError, match=entry.sha256):
        registry.bundle_files(lib.version)
    with pytest.raises(CorruptArtifactError):
        registry.export_bundle(lib.version, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert registry.publish_library(make_bundle(0)).created is False  # re-publishing repairs the blob
    assert Bundle.open(registry.export_bundle(lib.version, tmp_path / "out")).version == lib.version


def test_a_manifest_naming_a_path_outside_the_bundle_is_refused_and_stores_nothing(
    registry, make_bundle, tmp_path
):
    secret = tmp_path / "secret.json"
    content = b'{"token": "a file of the server"}'
    for name in [str(secret), "../../secret.json"]:  # the bundle is tmp_path/bundles/b0-1
        refusals = set()
        for data, exists in [(content, True), (b"{}", True), (b"{}", False)]:
            if exists:
                secret.write_bytes(content)
            else:
                secret.unlink()
            path = make_bundle(0)
            list_in_manifest(path, name, data)
            with pytest.raises(BundleError, match="not a bundle file name") as info:
                registry.publish_library(path)
            refusals.add(str(info.value))
        assert len(refusals) == 1, "the answer tells nothing of the path"
    assert registry.list_libraries() == [] and list(registry.store.blobs()) == []


def test_a_library_stored_with_a_path_for_a_file_name_is_never_exported_or_served(
    registry, store_unchecked, tmp_path
):
    escape = tmp_path / "escaped.json"
    for name in [str(escape), "../../escaped.json"]:  # export writes tmp_path/out/.b.XXXX/<name>
        version = store_unchecked(registry, {"config.json": b"{}", name: b"overwritten"})
        assert registry.get_library(version).manifest.files.keys() == {"config.json", name}
        with pytest.raises(
            CorruptArtifactError, match="not a bundle file name.*before file names were checked"
        ):
            registry.bundle_files(version)
        with pytest.raises(CorruptArtifactError, match=re.escape(repr(name))):
            registry.export_bundle(version, tmp_path / "out" / "b")
        assert not escape.exists() and not (tmp_path / "out").exists()


# --- prior requests --------------------------------------------------------------------------


def test_prior_requests_are_recorded_per_vehicle(registry, make_bundle):
    version = registry.publish_library(make_bundle(0)).library.version
    registry.create_vehicle("v1", "one")
    registry.create_vehicle("v2", "two")
    first = registry.record_prior(_prior(version, "v1"))
    second = registry.record_prior(_prior(version, "v1", conditional=False, configuration=None, ood=True))
    other = registry.record_prior(_prior(version, "v2"))
    anonymous = registry.record_prior(_prior(version))

    got = registry.get_prior(first.id)
    assert got == first
    assert got.descriptor_ids == (3, 0, 1) and got.swd == (0.2, 0.5, 1.5) and got.retained == (3, 0)
    assert got.configuration == VehicleConfig(mass_scale=1.2, tire_friction=0.7, spring_scale=1.0)
    assert got.latency_ms == 12.5 and not got.ood and got.requested_by == "team-a"
    assert (datetime.now(UTC) - got.created_at).total_seconds() < 60

    assert [p.id for p in registry.list_priors(vehicle_id="v1")] == [second.id, first.id]
    assert registry.list_priors(vehicle_id="v1")[0].ood
    assert [p.id for p in registry.list_priors(vehicle_id="v2")] == [other.id]
    assert {p.id for p in registry.list_priors()} == {first.id, second.id, other.id, anonymous.id}
    with pytest.raises(NotFound, match="vehicle 'ghost'"):
        registry.list_priors(vehicle_id="ghost")
    with pytest.raises(NotFound, match="vehicle 'ghost'"):
        registry.record_prior(_prior(version, "ghost"))
    with pytest.raises(NotFound, match="library"):
        registry.record_prior(_prior("f" * 64, "v1"))
    with pytest.raises(NotFound, match="api key 'nokey'"):
        registry.record_prior(_prior(version, api_key_id="nokey"))
    with pytest.raises(NotFound, match="prior request"):
        registry.get_prior("0" * 32)
    assert len(registry.list_priors()) == 4


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"swd": [0.1, 0.2]}, "swd"),
        ({"weights": [0.5, math.nan, 0.5]}, "weights"),
        ({"alpha_prior": [math.inf]}, "alpha_prior"),
        ({"alpha_prior": []}, "alpha_prior"),
        ({"retained": [7]}, "retained"),
        ({"descriptor_ids": [1, 1, 2]}, "descriptor_ids"),
        ({"latency_ms": -1.0}, "latency_ms"),
        ({"configuration": None}, "configuration"),
    ],
)
def test_malformed_prior_records_name_the_field(overrides, field):
    with pytest.raises(InvalidInput, match=f"^{field}: ") as info:
        _prior("a" * 64, **overrides)
    assert info.value.field == field


def test_concurrent_writers_do_not_fail(registry, make_bundle):
    version = registry.publish_library(make_bundle(0)).library.version
    registry.create_vehicle("v1", "one")
    errors = []

    def write(n):
        try:
            for _ in range(10):
                registry.record_prior(_prior(version, "v1", latency_ms=float(n)))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(n,)) for n in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    priors = registry.list_priors(vehicle_id="v1", limit=1000)
    assert len(priors) == 80
    assert sorted({p.latency_ms for p in priors}) == [float(n) for n in range(8)]


# --- API keys --------------------------------------------------------------------------------


def test_api_keys_create_authenticate_revoke(registry):
    key_id, token = registry.create_api_key("ops", ["vehicle", "admin", "admin"])
    vehicle_id, vehicle_token = registry.create_api_key("rover", ["vehicle"])
    assert token.startswith(f"vak_{key_id}_") and len(token) > 40
    key = registry.authenticate(token)
    assert key is not None and key.id == key_id and key.name == "ops"
    assert key.scopes == ("admin", "vehicle") and key.has_scope("admin")
    rover = registry.authenticate(vehicle_token)
    assert rover is not None and rover.has_scope("vehicle") and not rover.has_scope("admin")

    wrong_secret = token[:-4] + ("AAAA" if not token.endswith("AAAA") else "BBBB")
    other_id = f"vak_{vehicle_id}_{token.split('_', 2)[2]}"  # a real secret under another key's id
    for bad in [wrong_secret, other_id, "", "vak_", "nonsense", "vak_zzzzzzzzzzzz_x", f"vak_{'0' * 12}_abc"]:
        assert registry.authenticate(bad) is None, bad

    with Session(registry.engine) as session:
        row = session.get(m.ApiKey, key_id)
        stored = [str(getattr(row, c.key)) for c in inspect(m.ApiKey).columns]
    assert not any(token.split("_", 2)[2] in value for value in stored), "the secret itself is never stored"

    revoked = registry.revoke_api_key(key_id)
    assert revoked.revoked_at is not None
    assert registry.authenticate(token) is None
    assert registry.revoke_api_key(key_id).revoked_at == revoked.revoked_at
    assert registry.authenticate(vehicle_token) is not None
    assert {k.id: k.revoked_at is not None for k in registry.list_api_keys()} == {
        key_id: True,
        vehicle_id: False,
    }
    with pytest.raises(NotFound, match="api key 'nope'"):
        registry.revoke_api_key("nope")
    choices = r"choose from \['admin', 'operator', 'vehicle'\]"
    with pytest.raises(InvalidInput, match=rf"scopes: \['root'\]: {choices}"):
        registry.create_api_key("x", ["root", "admin"])
    with pytest.raises(InvalidInput, match="scopes: none given"):
        registry.create_api_key("x", [])


# --- schema and connection -------------------------------------------------------------------


def test_migrations_build_exactly_the_models_and_downgrade_cleanly(registry):
    with registry.engine.connect() as connection:
        context = MigrationContext.configure(connection)
        assert compare_metadata(context, m.Base.metadata) == []
        head = ScriptDirectory.from_config(alembic_config()).get_current_head()
        assert context.get_current_revision() == head
    config = alembic_config()
    with registry.engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "base")
    assert set(inspect(registry.engine).get_table_names()) == {"alembic_version"}


def test_reopening_keeps_the_data(db_url, tmp_path, make_bundle):
    with open_registry(db_url, tmp_path / "artifacts") as reg:
        version = reg.publish_library(make_bundle(0), activate=True).library.version
    with open_registry(db_url, tmp_path / "artifacts") as reg:
        assert reg.active_library().version == version


def test_bad_registry_urls_are_refused(tmp_path):
    for url, message in [
        ("sqlite://", "not an in-memory database"),
        ("sqlite:///:memory:", "not an in-memory database"),
        ("mysql://u@h/db", "unsupported database 'mysql'"),
        ("not a url", "is not a database URL"),
    ]:
        with pytest.raises(InvalidInput, match=message):
            create_registry_engine(url)


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    with open_registry(f"sqlite:///{tmp_path}/sub/dir/r.db", tmp_path / "a") as reg:
        with reg.engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_what_the_database_cannot_hold_and_offsets_past_64_bits_are_refused(registry, make_bundle):
    registry.create_vehicle("rover", "Rover")
    refused = [
        ("vehicle_id", lambda: registry.get_vehicle("ro\0ver")),
        ("vehicle_id", lambda: registry.list_priors(vehicle_id="ro\0ver")),
        ("version", lambda: registry.get_library("0123abcd\0")),
        ("request_id", lambda: registry.get_prior("ab\0cd")),
        ("key_id", lambda: registry.revoke_api_key("ab\0cd")),
        ("name", lambda: registry.create_vehicle("nul", "a\0b")),
        ("name", lambda: registry.create_api_key("a\0b", ["admin"])),
        ("offset", lambda: registry.list_priors(offset=10**20)),
        ("offset", lambda: registry.list_libraries(offset=MAX_OFFSET + 1)),
    ]
    for field, call in refused:
        with pytest.raises(InvalidInput, match=f"^{field}: "):
            call()
    assert registry.list_vehicles(offset=MAX_OFFSET) == []
    deep = b"[" * 100_000 + b"]" * 100_000
    cases = [
        ("manifest.preset", {"preset": "p" * 201}, None, "must be at most 200 characters, got 201"),
        ("manifest.config_digest", {"config_digest": "digest\0"}, None, "must not contain NUL"),
        ("manifest.metrics", {"metrics": {"val_mse": math.nan}}, None, "is not strict JSON"),
        ("descriptors.json", {}, deep, "nests its JSON too deeply"),
    ]
    for seed, (field, changes, descriptors, problem) in enumerate(cases):
        bundle = make_bundle(seed)
        if descriptors is not None:
            (bundle / "descriptors.json").write_bytes(descriptors)
            list_in_manifest(bundle, "descriptors.json", descriptors)
        manifest = {**json.loads((bundle / "manifest.json").read_text()), **changes}
        (bundle / "manifest.json").write_text(json.dumps(manifest))  # NaN too, as Python's json does
        with pytest.raises(InvalidInput, match=f"^{field}: {problem}"):
            registry.publish_library(bundle)
    bundle = make_bundle(len(cases))
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["config.json"]["bytes"] = 10**20  # past 64 bits, where the size is stored
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"config.json: \d+ bytes but manifest.json says 10{20}$"):
        registry.publish_library(bundle)
    assert registry.list_libraries() == [] and [v.id for v in registry.list_vehicles()] == ["rover"]
