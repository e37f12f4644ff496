"""``vertiakd keys``: create, list and revoke API keys of the fleet server, directly in the registry.

The registry is ``--registry-url`` or ``$VERTIAKD_REGISTRY_URL`` (default ``sqlite:///runs/registry/
registry.db``), its blobs ``--artifacts`` or ``$VERTIAKD_ARTIFACT_DIR`` (default ``runs/registry/
artifacts``): the same places the server opens.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import typer

from vertiakd.cli import app

if TYPE_CHECKING:
    from fleet_registry import Registry

keys_app = typer.Typer(
    help="Manage the fleet server's API keys (direct registry access).", no_args_is_help=True
)
app.add_typer(keys_app, name="keys")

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
        ..., "--scope", help="admin (publish, switch libraries) or vehicle (priors)"
    ),
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """Create a key and print it once, on the last line: only its hash is stored."""
    from fleet_registry import InvalidInput

    with _open(registry_url, artifacts) as registry:
        try:
            key_id, token = registry.create_api_key(name, scopes)
        except InvalidInput as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    typer.echo(f"created key {key_id} for {name!r} with scopes {', '.join(sorted(set(scopes)))}")
    typer.echo("store it now; it cannot be shown again:")
    typer.echo(token)


@keys_app.command("list")
def keys_list(
    registry_url: str | None = typer.Option(None, "--registry-url", help=_URL_HELP),
    artifacts: str | None = typer.Option(None, "--artifacts", help=_ARTIFACTS_HELP),
) -> None:
    """List keys (ids, names, scopes, creation and revocation times; never the secrets)."""
    from rich.console import Console
    from rich.table import Table

    with _open(registry_url, artifacts) as registry:
        keys = registry.list_api_keys()
    table = Table("id", "name", "scopes", "created (UTC)", "revoked (UTC)")
    for key in keys:
        revoked = key.revoked_at.strftime(_TIME) if key.revoked_at else "-"
        table.add_row(key.id, key.name, ",".join(key.scopes), key.created_at.strftime(_TIME), revoked)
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
