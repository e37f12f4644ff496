"""``vertiakd serve``, ``vertiakd publish``, ``vertiakd prior``: run the fleet server and talk to it.

``publish`` and ``prior`` go through the HTTP API (the SDK in ``client/sdk.py``) with the key in
``$VERTIAKD_API_KEY`` (an environment variable, so that it never shows in a process list) or in the file
that ``$VERTIAKD_API_KEY_FILE`` names; the server is ``--server`` or ``$VERTIAKD_SERVER_URL`` (default ``http://127.0.0.1:8000``).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import typer

from vertiakd.cli import app
from vertiakd.devices import DEVICE_HELP

if TYPE_CHECKING:
    from rich.console import Console

    from client.sdk import FleetClient
    from vertiakd.api import PriorResponse

T = TypeVar("T")
API_KEY_ENV = "VERTIAKD_API_KEY"
API_KEY_FILE_ENV = "VERTIAKD_API_KEY_FILE"
SERVER_ENV = "VERTIAKD_SERVER_URL"
DEFAULT_SERVER = "http://127.0.0.1:8000"
_SERVER_HELP = f"fleet server URL (default: ${SERVER_ENV} or {DEFAULT_SERVER})"
# How long torch's idle OpenMP workers spin before they sleep (libgomp's GOMP_SPINCOUNT; its own default
# is 300,000). Asleep, they wake for each prior late and on cold cores: on 2 cores (bench.server,
# 2026-12-21, runs alternating) 3,000,000 gave POST /v1/priors p50 37.8 / 37.6 ms against 47.7 / 45.3
# ms at libgomp's, the same requests per second at 8 and 32 clients, for about 0.1 s of one core spent
# spinning after each request; 30,000,000 spun 0.8 s per request for 35 ms.
OMP_SPINCOUNT = 3_000_000


@app.command()
def serve(
    host: str | None = typer.Option(None, "--host", help="interface to listen on (default 127.0.0.1)"),
    port: int | None = typer.Option(None, "--port", help="TCP port (default 8000)"),
    workers: int | None = typer.Option(None, "--workers", help="server processes (default 1)"),
    registry_url: str | None = typer.Option(
        None, "--registry-url", help="registry database URL (default: sqlite:///runs/registry/registry.db)"
    ),
    artifacts: str | None = typer.Option(
        None, "--artifacts", help="artifact folder (default: runs/registry/artifacts)"
    ),
    log_level: str | None = typer.Option(None, "--log-level", help="critical, error, warning, info, debug"),
    device: str | None = typer.Option(None, "--device", help=f"{DEVICE_HELP} (default cpu; VERTIAKD_DEVICE)"),
    omp_spincount: int = typer.Option(
        OMP_SPINCOUNT,
        "--omp-spincount",
        envvar="VERTIAKD_OMP_SPINCOUNT",
        min=0,
        help="GOMP_SPINCOUNT for torch's OpenMP workers, unless the environment sets GOMP_SPINCOUNT",
    ),
) -> None:
    """Run the fleet server under uvicorn (settings: VERTIAKD_* variables, .env; options override)."""
    # First: libgomp reads it once, as torch loads, and the settings' imports load torch.
    os.environ.setdefault("GOMP_SPINCOUNT", str(omp_spincount))
    import uvicorn
    from pydantic import ValidationError
    from uvicorn.config import LOGGING_CONFIG

    from server.metrics import MULTIPROC_ENV
    from server.settings import Settings

    given = {
        "host": host,
        "port": port,
        "workers": workers,
        "registry_url": registry_url,
        "artifact_dir": artifacts,
        "log_level": log_level,
        "device": device,
    }
    # Each worker process builds its settings from the environment: the options travel through it.
    for name, value in given.items():
        if value is not None:
            os.environ[f"VERTIAKD_{name.upper()}"] = str(value)
    try:
        settings = Settings()
    except ValidationError as exc:
        typer.echo(f"error: invalid settings: {exc}", err=True)
        raise typer.Exit(2) from exc
    log_config: dict[str, Any] = {**LOGGING_CONFIG, "loggers": dict(LOGGING_CONFIG["loggers"])}
    log_config["loggers"]["server"] = {"handlers": ["default"], "level": settings.log_level.upper()}
    with ExitStack() as stack:
        if settings.workers > 1 and MULTIPROC_ENV not in os.environ:
            # The workers' metric files, summed by /metrics; removed when the server stops, so counters
            # start from zero with each run as a single process's do.
            os.environ[MULTIPROC_ENV] = stack.enter_context(
                tempfile.TemporaryDirectory(prefix="vertiakd-metrics-")
            )
        uvicorn.run(
            "server.app:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            log_level=settings.log_level,
            log_config=log_config,
        )


def _api_key() -> str:
    """The key in ``$VERTIAKD_API_KEY``, else in the file ``$VERTIAKD_API_KEY_FILE`` names (a container's
    secret, e.g. what ``vertiakd keys create --out`` wrote)."""
    key = os.environ.get(API_KEY_ENV)
    if not key and os.environ.get(API_KEY_FILE_ENV):
        path = Path(os.environ[API_KEY_FILE_ENV])
        try:
            key = path.read_text().strip()
        except OSError as exc:
            typer.echo(f"error: {API_KEY_FILE_ENV}: cannot read {path}: {exc.strerror}", err=True)
            raise typer.Exit(2) from exc
    if not key:
        typer.echo(
            f"error: set {API_KEY_ENV} to a key from `vertiakd keys create`, or {API_KEY_FILE_ENV} to a "
            "file that holds one",
            err=True,
        )
        raise typer.Exit(2)
    return key


@contextmanager
def _reporting_errors(server: str) -> Iterator[None]:
    """Server errors and unreachable servers as one line on stderr and an exit status, not a traceback."""
    import httpx

    from client.sdk import ApiError
    from vertiakd.bundle import BundleError

    try:
        yield
    except ApiError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    except httpx.TransportError as exc:
        typer.echo(f"error: cannot reach the fleet server at {server}: {exc}", err=True)
        raise typer.Exit(2) from exc
    except BundleError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


def _call(server: str, action: Callable[[FleetClient], T]) -> T:
    from client.sdk import FleetClient

    with _reporting_errors(server), FleetClient(server, _api_key()) as fleet:
        return action(fleet)


@app.command()
def publish(
    bundle_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="a bundle directory"),
    server: str = typer.Option(DEFAULT_SERVER, "--server", envvar=SERVER_ENV, help=_SERVER_HELP),
    activate: bool = typer.Option(False, "--activate", help="make it the active library"),
) -> None:
    """Publish a bundle to the fleet server (an admin key in $VERTIAKD_API_KEY or $VERTIAKD_API_KEY_FILE)."""
    published = _call(server, lambda fleet: fleet.publish(bundle_dir, activate=activate))
    library = published.library
    state = "published" if published.created else "already published"
    typer.echo(f"{state}: library {library.version} (preset {library.preset})")
    typer.echo(f"active: {'yes' if library.active else 'no'}")


@app.command()
def prior(
    log: Path = typer.Argument(..., exists=True, dir_okay=False, help="the new vehicle's log (.npz)"),
    server: str = typer.Option(DEFAULT_SERVER, "--server", envvar=SERVER_ENV, help=_SERVER_HELP),
    config: str | None = typer.Option(
        None, "--config", help="mass_scale,tire_friction,spring_scale (default: the vehicle's, if registered)"
    ),
    vehicle_id: str | None = typer.Option(None, "--vehicle-id", help="a registered vehicle"),
    as_json: bool = typer.Option(False, "--json", help="print the response as JSON"),
) -> None:
    """Request alpha_prior for a log from the fleet server (a vehicle key, as for publish)."""
    response = _call(server, lambda fleet: fleet.request_prior(log, config=config, vehicle_id=vehicle_id))
    if as_json:
        typer.echo(response.model_dump_json(indent=2))
        return
    _print_prior(response)


def _print_prior(response: PriorResponse, console: Console | None = None) -> None:
    """The prior for people (``vertiakd prior``, and ``vertiakd drive`` on its stderr console)."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    if response.conditional:
        assert response.configuration is not None  # a conditional prior used one
        embeddings = f"conditional on {response.configuration.label()} (from the {response.config_source})"
    else:
        embeddings = "unconditional (no configuration)"
    ood = "OUT OF DISTRIBUTION" if response.out_of_distribution else "within the fleet"
    console.print(f"[bold]prior[/bold] {response.request_id}  library {response.library_version[:12]}")
    console.print(f"log: {response.transitions} transitions, {response.windows} windows; {embeddings}")
    nearest = min(d.swd for d in response.descriptors)
    console.print(
        f"OOD score {response.ood_score:.2f} = nearest-descriptor SWD {nearest:.3g} / the fleet's threshold "
        f"{response.ood_threshold:.3g} (above 1: out of distribution): {ood}"
    )
    for warning in response.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    table = Table("rank", "descriptor", "SWD", "weight", "retained", title="descriptors")
    for rank, d in enumerate(response.descriptors, 1):
        table.add_row(
            str(rank), str(d.descriptor), f"{d.swd:.4g}", f"{d.weight:.3f}", "yes" if d.retained else ""
        )
    console.print(table)
    console.print("alpha_prior = [" + ", ".join(f"{a:.4f}" for a in response.alpha_prior) + "]")
