"""The server's one settings class: environment (VERTIAKD_*), .env, the registry's shared defaults."""

import pytest
from pydantic import ValidationError

from fleet_registry import defaults
from server.settings import Settings


def test_defaults_match_the_registry_and_env_overrides(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    for name in ("VERTIAKD_REGISTRY_URL", "VERTIAKD_ARTIFACT_DIR", "VERTIAKD_MAX_UPLOAD_BYTES"):
        monkeypatch.delenv(name, raising=False)
    base = Settings()
    assert base.registry_url == defaults.DEFAULT_REGISTRY_URL
    assert str(base.artifact_dir) == defaults.DEFAULT_ARTIFACT_DIR
    assert base.allow_unauthenticated_reads is False and base.out_of_range_config == "warn"
    monkeypatch.setenv("VERTIAKD_REGISTRY_URL", "sqlite:///elsewhere.db")
    monkeypatch.setenv("VERTIAKD_MAX_UPLOAD_BYTES", "1234")
    (tmp_path / ".env").write_text("VERTIAKD_PORT=9100\nVERTIAKD_OUT_OF_RANGE_CONFIG=reject\nOTHER=1\n")
    settings = Settings()
    assert settings.registry_url == "sqlite:///elsewhere.db" and settings.max_upload_bytes == 1234
    assert settings.port == 9100 and settings.out_of_range_config == "reject"


@pytest.mark.parametrize(
    "values",
    [
        {"min_transitions": 500, "max_transitions": 100},
        {"max_upload_bytes": 0},
        {"out_of_range_config": "ignore"},
    ],
)
def test_inconsistent_settings_are_refused(values):
    with pytest.raises(ValidationError):
        Settings(**values)
