"""docker/: no Docker engine runs here, so what can be checked without one is: the compose files parse,
every command a service runs parses with the real ``vertiakd`` CLI, every ``VERTIAKD_*`` variable they set
is read by the settings or the CLI, the services they name exist, and the images follow the rules (pinned
tags, a non-root user, the health check on /readyz, pinned dependencies)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import typer
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from fleet_registry.defaults import ARTIFACT_DIR_ENV, REGISTRY_URL_ENV
from server.settings import Settings
from vertiakd.cli import app
from vertiakd.cli.server_cmd import API_KEY_ENV, API_KEY_FILE_ENV, SERVER_ENV

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
OURS = "docker/Dockerfile"


def _compose(name: str) -> dict[str, Any]:
    doc = yaml.safe_load((DOCKER / name).read_text())
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), f"{name}: no services"
    return doc


def _dockerfile() -> str:
    return (DOCKER / "Dockerfile").read_text()


def _targets() -> set[str]:
    return set(re.findall(r"^FROM \S+ AS (\S+)$", _dockerfile(), flags=re.MULTILINE))


def _copied_into_image() -> dict[str, Path]:
    """Image path -> the repository path a ``COPY`` line puts there (the committed bundle)."""
    copies = re.findall(r"^COPY (?:--chown=\S+ )?(\S+) (/\S+)$", _dockerfile(), flags=re.MULTILINE)
    return {dest: ROOT / src for src, dest in copies}


def _ours(service: dict[str, Any]) -> bool:
    build = service.get("build")
    return isinstance(build, dict) and build.get("dockerfile") == OURS


def _cli_envvars() -> set[str]:
    names: set[str] = set()
    todo: list[Any] = [typer.main.get_command(app)]
    while todo:
        cmd = todo.pop()
        for param in cmd.params:
            envvar = getattr(param, "envvar", None)
            names.update([envvar] if isinstance(envvar, str) else envvar or [])
        todo.extend(getattr(cmd, "commands", {}).values())
    return names


def _parse(args: list[str]) -> Any:
    """Parse ``vertiakd ARGS`` down to its leaf command, as the container's entry point would, without
    running it, and return the leaf's context; a usage error (unknown option, bad value) raises. Typer
    carries its own copy of click, so groups are told by their ``commands``, not by click's classes."""
    cmd = typer.main.get_command(app)
    ctx = cmd.make_context("vertiakd", list(args))
    while hasattr(cmd, "commands"):
        rest = [*ctx._protected_args, *ctx.args]
        name, sub, rest = cmd.resolve_command(ctx, rest)
        assert sub is not None, f"unknown command {name!r} in {args}"
        cmd, ctx = sub, sub.make_context(name or "", rest, parent=ctx)
    return ctx


def _in_repo(args: list[str]) -> list[str]:
    """The command's image paths that the Dockerfile copies from the repository, mapped back to it, so that
    options that want an existing path check the path that will be there."""
    copied = _copied_into_image()
    return [str(copied[a]) if a in copied else a for a in args]


SERVICES = _compose("compose.yaml")["services"]
OUR_SERVICES = {name: s for name, s in SERVICES.items() if _ours(s)}


def test_compose_runs_the_fleet_topology():
    assert {"postgres", "migrate", "zenoh", "server", "publish", "trainer"} <= set(SERVICES)
    vehicles = [n for n in SERVICES if n.startswith("vehicle-")]
    clients = [n for n in SERVICES if n.startswith("client-")]
    assert len(vehicles) >= 2 and len(vehicles) == len(clients)
    serve = SERVICES["server"]["command"]
    assert serve[:1] == ["serve"] and serve[serve.index("--host") + 1] == "0.0.0.0"
    assert int(serve[serve.index("--workers") + 1]) > 1
    assert SERVICES["server"]["environment"][REGISTRY_URL_ENV].startswith("postgresql+psycopg://")
    # Every vehicle and client reaches the others through the router, never by multicast scouting.
    assert "--no-multicast-scouting" in SERVICES["zenoh"]["command"]
    for name in vehicles + clients:
        assert "tcp/zenoh:7447" in SERVICES[name]["command"], name


@pytest.mark.parametrize("name", sorted(OUR_SERVICES))
def test_each_service_command_parses_with_the_cli(name):
    service = OUR_SERVICES[name]
    assert service["build"]["target"] in _targets(), f"{name}: no such Dockerfile target"
    ctx = _parse(_in_repo(service["command"]))
    assert ctx.command.callback is not None


def test_a_command_the_cli_lacks_fails_the_parse():
    with pytest.raises(Exception, match="No such option"):
        _parse(["serve", "--no-such-option"])
    with pytest.raises(Exception, match="No such command"):
        _parse(["no-such-command"])
    with pytest.raises(Exception, match="does not exist"):
        _parse(["publish", "/bundles/none", "--server", "http://server:8000"])


def test_every_vertiakd_variable_is_read_somewhere():
    read = {f"VERTIAKD_{field.upper()}" for field in Settings.model_fields}
    read |= _cli_envvars() | {API_KEY_ENV, API_KEY_FILE_ENV, SERVER_ENV, REGISTRY_URL_ENV, ARTIFACT_DIR_ENV}
    assert "VERTIAKD_OMP_SPINCOUNT" in read and "VERTIAKD_REGISTRY_URL" in read
    set_by_compose = {
        var
        for doc in ("compose.yaml", "compose.gpu.yaml")
        for service in _compose(doc)["services"].values()
        for var in (service.get("environment") or {})
        if var.startswith("VERTIAKD_")
    }
    set_by_image = set(re.findall(r"\b(VERTIAKD_[A-Z_]+)=", _dockerfile()))
    assert set_by_compose and set_by_image
    assert (set_by_compose | set_by_image) - read == set()


def test_dependencies_and_volumes_name_what_exists():
    doc = _compose("compose.yaml")
    for name, service in SERVICES.items():
        for dep in service.get("depends_on") or {}:
            assert dep in SERVICES, f"{name} depends on unknown {dep}"
        for volume in service.get("volumes") or []:
            source = volume.split(":", 1)[0]
            assert source in doc["volumes"], f"{name} mounts undeclared volume {source}"
    assert set(_compose("compose.gpu.yaml")["services"]) <= set(SERVICES)


def test_third_party_images_are_pinned_and_ours_run_as_a_user():
    for name, service in SERVICES.items():
        if "image" in service:
            tag = service["image"].rpartition(":")[2]
            assert re.fullmatch(r"\d+(\.\d+)+(-\w+)?", tag), f"{name}: image {service['image']} is not pinned"
    dockerfile = _dockerfile()
    assert re.search(r"^FROM python:3\.11-slim AS base$", dockerfile, flags=re.MULTILINE)
    users = re.findall(r"^USER (\S+)$", dockerfile, flags=re.MULTILINE)
    assert users and all(u not in {"root", "0"} for u in users)
    assert re.search(r"HEALTHCHECK .*\n?.*/readyz", dockerfile)
    for src in _copied_into_image().values():
        assert src.exists(), f"the Dockerfile copies {src}, which is not in the repository"


def test_the_lock_pins_every_requirement_of_the_images():
    text = (DOCKER / "requirements.txt").read_text()
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    pins = {}
    for line in lines:
        req = Requirement(line)
        (spec,) = req.specifier
        assert spec.operator == "==", f"{line}: not pinned"
        pins[canonicalize_name(req.name)] = spec.version
    assert "torch" not in pins  # from its own wheel index, CPU or CUDA
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    direct = list(project["dependencies"])
    for extra in ("sim", "server", "client"):
        direct += project["optional-dependencies"][extra]
    for line in direct:
        req = Requirement(line)
        name = canonicalize_name(req.name)
        if name in {"torch", "vertiakd"}:
            continue
        assert name in pins, f"{req.name}: required by the project and not in docker/requirements.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{line}: the lock pins {pins[name]}"
