"""``vertiakd keys`` against a registry found through the environment, as the server finds it, and
``vertiakd registry gc`` on each backend."""

import pytest
from typer.testing import CliRunner

from fleet_registry import defaults, open_registry
from vertiakd.cli import app


@pytest.fixture
def env_registry(tmp_path, monkeypatch):
    url = f"sqlite:///{tmp_path}/reg/registry.db"
    monkeypatch.setenv(defaults.REGISTRY_URL_ENV, url)
    monkeypatch.setenv(defaults.ARTIFACT_DIR_ENV, str(tmp_path / "blobs"))
    return url, tmp_path / "blobs"


def test_keys_create_prints_the_token_once_on_the_last_line_then_list_and_revoke(env_registry):
    runner = CliRunner()
    created = runner.invoke(
        app, ["keys", "create", "--name", "ops", "--scope", "vehicle", "--scope", "admin"]
    )
    assert created.exit_code == 0, created.output
    lines = created.output.strip().splitlines()
    token = lines[-1]
    assert token.startswith("vak_") and sum(token in line for line in lines) == 1
    with open_registry(*env_registry) as registry:
        key = registry.authenticate(token)
    assert key is not None and key.scopes == ("admin", "vehicle") and key.id in lines[0]

    listed = runner.invoke(app, ["keys", "list"])
    assert listed.exit_code == 0 and key.id in listed.output and "admin,vehicle" in listed.output
    assert token.split("_", 2)[2] not in listed.output

    revoked = runner.invoke(app, ["keys", "revoke", key.id])
    assert revoked.exit_code == 0 and f"revoked key {key.id}" in revoked.output
    with open_registry(*env_registry) as registry:
        assert registry.authenticate(token) is None


def test_keys_errors_are_reported_plainly(env_registry, tmp_path):
    runner = CliRunner()
    bad_scope = runner.invoke(app, ["keys", "create", "--name", "x", "--scope", "root"])
    choices = "choose from ['admin', 'operator', 'vehicle']"
    assert bad_scope.exit_code == 2 and f"scopes: ['root']: {choices}" in bad_scope.output
    unknown = runner.invoke(app, ["keys", "revoke", "0123456789ab"])
    assert unknown.exit_code == 1 and "api key '0123456789ab' not found" in unknown.output
    bad_url = runner.invoke(app, ["keys", "list", "--registry-url", "mysql://h/db"])
    assert bad_url.exit_code == 2 and "unsupported database 'mysql'" in bad_url.output
    explicit = f"sqlite:///{tmp_path}/other.db"
    made = runner.invoke(
        app, ["keys", "create", "--name", "y", "--scope", "vehicle", "--registry-url", explicit]
    )
    assert made.exit_code == 0
    with open_registry(explicit, tmp_path / "blobs") as registry:
        assert [k.name for k in registry.list_api_keys()] == ["y"]


def test_defaults_follow_the_environment(monkeypatch):
    monkeypatch.delenv(defaults.REGISTRY_URL_ENV, raising=False)
    monkeypatch.delenv(defaults.ARTIFACT_DIR_ENV, raising=False)
    assert defaults.registry_url() == "sqlite:///runs/registry/registry.db"
    assert str(defaults.artifact_dir()) == "runs/registry/artifacts"
    monkeypatch.setenv(defaults.REGISTRY_URL_ENV, "postgresql+psycopg://u@h/db")
    assert defaults.registry_url() == "postgresql+psycopg://u@h/db"
    assert defaults.registry_url("sqlite:///x.db") == "sqlite:///x.db"


def test_registry_gc_lists_then_removes_what_no_library_refers_to(db_url, tmp_path, make_bundle):
    artifacts = tmp_path / "artifacts"
    with open_registry(db_url, artifacts) as registry:
        library = registry.publish_library(make_bundle(0)).library
        orphan = registry.store.put(b"left by a killed publish")
    temp = artifacts / orphan[:2] / ".tmp-killed"  # a writer's temp file, no longer locked by anyone
    temp.write_bytes(b"partial")
    where = ["--registry-url", db_url, "--artifacts", str(artifacts)]
    runner = CliRunner()

    listed = runner.invoke(app, ["registry", "gc", "--dry-run", *where])
    assert listed.exit_code == 0, listed.output
    lines = listed.output.strip().splitlines()
    assert lines == [
        f"would remove {temp} (7 bytes): the temp file of a killed writer",
        f"would remove blob {orphan} (24 bytes): no library refers to it",
        "would remove 1 blob(s) and 1 temp file(s): 31 bytes would be freed",
    ]
    assert temp.exists()

    removed = runner.invoke(app, ["registry", "gc", *where])
    assert removed.exit_code == 0, removed.output
    assert removed.output.strip().splitlines()[-1] == "removed 1 blob(s) and 1 temp file(s): 31 bytes freed"
    assert runner.invoke(app, ["registry", "gc", *where]).output.strip() == (
        "removed 0 blob(s) and 0 temp file(s): 0 bytes freed"
    )
    with open_registry(db_url, artifacts) as registry:
        assert not temp.exists() and not registry.store.has(orphan)
        assert registry.bundle_files(library.version).manifest == library.manifest


def test_keys_create_out_writes_an_owner_only_file_and_keeps_it_when_asked(env_registry, tmp_path):
    runner = CliRunner()
    secret = tmp_path / "secrets" / "admin.key"
    args = ["keys", "create", "--name", "ops", "--scope", "admin", "--out", str(secret)]
    made = runner.invoke(app, args)
    assert made.exit_code == 0, made.output
    token = secret.read_text().strip()
    assert secret.stat().st_mode & 0o777 == 0o600 and token not in made.output
    with open_registry(*env_registry) as registry:
        assert registry.authenticate(token).scopes == ("admin",)
    # An existing file is never overwritten silently...
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "exists" in again.output and secret.read_text().strip() == token
    # ...and a bootstrap that runs again keeps the key the registry still accepts.
    kept = runner.invoke(app, [*args, "--if-absent"])
    assert kept.exit_code == 0 and "kept key" in kept.output and secret.read_text().strip() == token
    with open_registry(*env_registry) as registry:
        assert len(registry.list_api_keys()) == 1
        registry.revoke_api_key(registry.authenticate(token).id)
    # A revoked key (or one of other scopes) in the file is replaced by a new one.
    renewed = runner.invoke(app, [*args, "--if-absent"])
    assert renewed.exit_code == 0 and "created key" in renewed.output
    assert secret.read_text().strip() != token
    lonely = runner.invoke(app, ["keys", "create", "--name", "x", "--scope", "admin", "--if-absent"])
    assert lonely.exit_code == 2 and "--if-absent needs --out" in lonely.output


def test_registry_migrate_reports_the_schema_revision(env_registry):
    result = CliRunner().invoke(app, ["registry", "migrate"])
    assert result.exit_code == 0, result.output
    revision = result.output.strip().rsplit(" ", 1)[-1]
    assert revision not in ("None", "") and env_registry[0].split("///")[1] in result.output
    assert CliRunner().invoke(app, ["registry", "migrate"]).output == result.output
