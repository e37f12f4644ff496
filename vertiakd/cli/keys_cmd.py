"""``vertiakd keys``: create, list and revoke API keys of the fleet server and bind vehicle keys to the
vehicles they act for (``server.deps`` says what each scope may do); ``vertiakd registry migrate``:
the schema to its newest revision; ``vertiakd registry gc``: remove what failed or killed publishes left
in the artifact store. All work directly in the registry.

The registry is ``--registry-url`` or ``$VERTIAKD_REGISTRY_URL`` (default ``sqlite:///runs/registry/
registry.db``), its blobs ``--artifacts`` or ``$VERTIAKD_ARTIFACT_DIR`` (default ``runs/registry/
artifacts``): the same places the server opens.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from vertiakd.cli import app

if TYPE_CHECKING:
    from fleet_registry import Registry

keys_app = typer.Typer(
    help="Manage the fleet server's API keys (direct registry access).", no_args_is_help=True
)
app.add_typer(keys_app, name="keys")
registry_app = typer.Typer(help="Maintain the fleet registry (direct registry access).", no_args_is_help=True)
app.add_typer(registry_app, name="registry")

_URL_HELP = "registry database URL (default: $VERTIAKD_REGISTRY_URL or sqlite:///runs/registry/registry.db)"
_ARTIFACTS_HELP = "artifact folder (default: $VERTIAKD_ARTIFACT_DIR or runs/registry/artifacts)"
_TIME = "%Y-%m-%d %H:%M:%S"  # registry times are UTC


def _open(registry_url: str | None, artifacts: str | None) -> Registry:
    from fleet_registry import InvalidInput, open_registry

    try:
        return open_registry(registry_url, artifacts)
    except InvalidInput as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


@keys_app.command("create")
def keys_create(
    name: str = typer.Option(..., "--name", help="who holds the key, e.g. a team or a vehicle"),
    scopes: list[str] = typer.Option(
        ...,
        "--scope",
        help="admin (publish, switch libraries, all below), operator (read every vehicle and prior) or "
        "vehicle (priors for its vehicles)",
    ),
    vehicles: list[str] = typer.Option(
        [], "--vehicle", help="a registered vehicle this vehicle key acts for (repeatable)"
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        dir_okay=False,
        help="write the key to this file (mode 0600) instead of printing it, e.g. a deployment's secrets "
        "volume; an existing file is refused unless --if-absent",
    ),
    if_absent: bool = typer.Option(
        False,
        "--if-absent",
        help="with --out: keep the key already in the file when the registry accepts it with these "
        "scopes (a deployment's bootstrap may run again)",
    ),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Create a key and print it once, on the last line (or write it to --out): only its hash is stored."""
    from fleet_registry import InvalidInput, NotFound

    if if_absent and out is None:
        raise typer.BadParameter("--if-absent needs --out", param_hint="--if-absent")
    with _open(registry_url, artifacts) as registry:
        if out is not None and out.exists():
            held = registry.authenticate(out.read_text().strip()) if out.is_file() else None
            if not if_absent:
                typer.echo(f"error: {out} exists; remove it or give --if-absent", err=True)
                raise typer.Exit(2)
            if held is not None and set(held.scopes) == set(scopes):
                typer.echo(f"kept key {held.id} for {held.name!r} in {out}: the registry accepts it")
                return
        try:
            key_id, token = registry.create_api_key(name, scopes, vehicles)
        except (InvalidInput, NotFound) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    bound = f", bound to {', '.join(sorted(set(vehicles)))}" if vehicles else ""
    typer.echo(f"created key {key_id} for {name!r} with scopes {', '.join(sorted(set(scopes)))}{bound}")
    if out is not None:
        _write_secret(out, token)
        typer.echo(f"written to {out} (mode 0600)")
        return
    typer.echo("store it now; it cannot be shown again:")
    typer.echo(token)


def _write_secret(path: Path, token: str) -> None:
    """``token`` in ``path``, readable by its owner only from the first byte, replacing it atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    tmp.replace(path)


@keys_app.command("list")
def keys_list(
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """List keys (ids, names, scopes, bound vehicles, creation and revocation times; never the secrets)."""
    from rich.console import Console
    from rich.table import Table

    with _open(registry_url, artifacts) as registry:
        keys = [(key, registry.bound_vehicles(key.id)) for key in registry.list_api_keys()]
    table = Table()
    for header in ("id", "name", "scopes", "vehicles", "created (UTC)", "revoked (UTC)"):
        # Ids and scopes are what one copies: a narrow terminal folds the other columns instead.
        table.add_column(header, no_wrap=header in ("id", "scopes"), overflow="fold")
    for key, vehicles in keys:
        revoked = key.revoked_at.strftime(_TIME) if key.revoked_at else "-"
        table.add_row(
            key.id,
            key.name,
            ",".join(key.scopes),
            ",".join(vehicles) or "-",
            key.created_at.strftime(_TIME),
            revoked,
        )
    Console().print(table)


@keys_app.command("revoke")
def keys_revoke(
    key_id: str = typer.Argument(..., help="the key id shown by create and list"),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Revoke a key: it authenticates no more."""
    from fleet_registry import NotFound

    with _open(registry_url, artifacts) as registry:
        try:
            key = registry.revoke_api_key(key_id)
        except NotFound as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    assert key.revoked_at is not None
    typer.echo(f"revoked key {key.id} ({key.name}) at {key.revoked_at.strftime(_TIME)} UTC")


@keys_app.command("bind")
def keys_bind(
    key_id: str = typer.Argument(..., help="a vehicle key's id"),
    vehicle_id: str = typer.Argument(..., help="a registered vehicle"),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Let a vehicle key request priors for a vehicle and read its history."""
    from fleet_registry import InvalidInput, NotFound

    with _open(registry_url, artifacts) as registry:
        try:
            registry.bind_vehicle(key_id, vehicle_id)
        except (InvalidInput, NotFound) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    typer.echo(f"key {key_id} acts for vehicle {vehicle_id}")


@keys_app.command("unbind")
def keys_unbind(
    key_id: str = typer.Argument(..., help="a vehicle key's id"),
    vehicle_id: str = typer.Argument(..., help="a vehicle bound to it"),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Stop a vehicle key acting for a vehicle (the priors it requested stay, and stay its to read)."""
    from fleet_registry import InvalidInput

    with _open(registry_url, artifacts) as registry:
        try:
            bound = registry.unbind_vehicle(key_id, vehicle_id)
        except InvalidInput as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    if not bound:
        typer.echo(f"error: key {key_id} is not bound to vehicle {vehicle_id}", err=True)
        raise typer.Exit(1)
    typer.echo(f"key {key_id} no longer acts for vehicle {vehicle_id}")


@registry_app.command("migrate")
def registry_migrate(
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Create or upgrade the registry's schema to the newest revision (a deployment's migration step;
    safe beside starting servers, which migrate too)."""
    from fleet_registry import schema_revision

    with _open(registry_url, artifacts) as registry:
        revision = schema_revision(registry.engine)
        url = registry.engine.url.render_as_string(hide_password=True)
    typer.echo(f"registry {url} at schema revision {revision}")


@registry_app.command("gc")
def registry_gc(
    dry_run: bool = typer.Option(False, "--dry-run", help="only list what would be removed"),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Remove blobs no library refers to and temp files of writers that were killed (safe while the
    server runs: publishes wait meanwhile, and a live writer's temp file is locked)."""
    with _open(registry_url, artifacts) as registry:
        temps = registry.store.remove_abandoned(dry_run=dry_run)
        blobs = registry.collect_garbage(dry_run=dry_run)
    verb, freed = ("would remove", "would be freed") if dry_run else ("removed", "freed")
    for path, size in temps:
        typer.echo(f"{verb} {path} ({size} bytes): the temp file of a killed writer")
    for sha256, size in blobs:
        typer.echo(f"{verb} blob {sha256} ({size} bytes): no library refers to it")
    total = sum(size for _, size in [*temps, *blobs])
    typer.echo(f"{verb} {len(blobs)} blob(s) and {len(temps)} temp file(s): {total} bytes {freed}")
