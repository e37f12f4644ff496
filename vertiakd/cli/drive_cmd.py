"""``vertiakd drive``: the vehicle client (see :mod:`client.vehicle_client`)."""

from __future__ import annotations

from pathlib import Path

import typer

from client.outcome import ExitCode
from vertiakd.cli import DEVICE, MPPI_WORKERS, app, device_arg, use_cores
from vertiakd.cli.server_cmd import (
    _SERVER_HELP,
    API_KEY_ENV,
    DEFAULT_SERVER,
    SERVER_ENV,
    _api_key,
    _print_prior,
)


@app.command(epilog=ExitCode.help())
def drive(
    vehicle_id: str = typer.Option(..., "--vehicle-id", help="the vehicle's id on Zenoh (and on the server)"),
    path: str = typer.Option(
        ..., "--path", help="reference path: straight, s-curve, loop, or a .csv / .json waypoint file"
    ),
    server: str = typer.Option(DEFAULT_SERVER, "--server", envvar=SERVER_ENV, help=_SERVER_HELP),
    no_adapt: bool = typer.Option(False, "--no-adapt", help="keep the prior fixed (no RLS)"),
    zenoh_endpoint: str | None = typer.Option(
        None, "--zenoh", help="Zenoh locator of the vehicle or a router (default tcp/127.0.0.1:7447)"
    ),
    log: Path | None = typer.Option(
        None, "--log", exists=True, dir_okay=False, help="adaptation log to use instead of exploring"
    ),
    out: Path | None = typer.Option(None, "--out", help="output folder (default runs/drive/<vehicle id>)"),
    config: str | None = typer.Option(None, "--config", help="mass_scale,tire_friction,spring_scale"),
    bundle: Path | None = typer.Option(
        None, "--bundle", exists=True, file_okay=False, help="library to fall back on when offline"
    ),
    cache: Path = typer.Option(Path("runs/client/cache"), "--cache", help="downloaded bundles and priors"),
    path_length: float = typer.Option(10.0, "--path-length", help="m, length of a named path"),
    explore_s: float = typer.Option(60.0, "--explore-s", help="s of exploration for the prior"),
    samples: int = typer.Option(
        256, "--samples", help="MPPI samples K at most (fewer when plans miss the 80 ms deadline)"
    ),
    horizon: int = typer.Option(20, "--horizon", help="MPPI horizon T (steps of 0.1 s)"),
    workers: int = MPPI_WORKERS,
    time_limit: float = typer.Option(60.0, "--time-limit", help="s of vehicle time to reach the goal"),
    cautious: bool = typer.Option(False, "--cautious", help="penalise the model's predictive variance"),
    steering: str = typer.Option(
        "ackermann",
        "--steering",
        help="how the vehicle steers: ackermann, or skid (it explores at a skid-steered vehicle's speeds, "
        "and turning on the spot is not being stuck)",
    ),
    threads: int = typer.Option(1, "--threads", help="torch threads (the vehicle may share the cores)"),
    preset_name: str = typer.Option("quick", "--preset", help="patch size of the exploration log"),
    device: str = DEVICE,
) -> None:
    """Explore for a minute, get a prior from the fleet server, then follow a path with MPPI and RLS.

    Progress and the prior go to stderr; the run's JSON summary is the one line on stdout (and
    summary.json). The API key comes from $VERTIAKD_API_KEY or the file $VERTIAKD_API_KEY_FILE names.
    It exits 0 only when the vehicle reached the goal (the exit codes are below)."""
    import json

    from rich.console import Console

    from client.costs import ReferencePath
    from client.mppi import MPPIConfig
    from client.prior import PriorCache, PriorChoice
    from client.sdk import ApiError
    from client.vehicle_client import NavigationConfig
    from client.vehicle_client import drive as run_drive
    from vertiakd.config import VehicleConfig
    from vertiakd.exploration import exploration_for, pivots
    from vertiakd.wire import DEFAULT_ENDPOINT, check_vehicle_id

    console = Console(stderr=True)
    on = device_arg(device)
    try:
        exploration = exploration_for(steering)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--steering") from exc
    key = _api_key()
    try:
        check_vehicle_id(vehicle_id)
        reference = ReferencePath.load(path, path_length)
        vehicle = VehicleConfig.parse(config) if config is not None else None
        navigation = NavigationConfig(
            mppi=MPPIConfig(samples=samples, horizon=horizon, workers=workers),
            time_limit_s=time_limit,
            cautious=cautious,
            pivots=pivots(steering),
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    use_cores(threads)

    def show_prior(choice: PriorChoice) -> None:
        if choice.response is not None:
            _print_prior(choice.response, console)

    try:
        summary = run_drive(
            server,
            vehicle_id,
            reference,
            out or Path("runs/drive") / vehicle_id,
            PriorCache(cache),
            api_key=key,
            endpoint=zenoh_endpoint or DEFAULT_ENDPOINT,
            adapt=not no_adapt,
            log=log,
            config=vehicle,
            bundle_dir=bundle,
            preset_name=preset_name,
            explore_s=explore_s,
            navigation=navigation,
            console=console,
            on_prior=show_prior,
            device=on,
            exploration=exploration,
        )
    except Exception as exc:
        if (code := ExitCode.for_error(exc)) is None:
            raise
        refused = isinstance(exc, ApiError)
        text = f"the fleet server refused: {exc} (key from ${API_KEY_ENV})" if refused else str(exc)
        console.print(f"error: {text}", markup=False)
        raise typer.Exit(code) from exc
    path_figures = summary["path"]
    console.print(
        f"{'reached the goal' if summary['success'] else 'did not reach the goal'} ({summary['end']}) in "
        f"{summary['time_s']:.1f} s; path error mean {path_figures['mean_error_m']:.2f} m, Hausdorff "
        f"{path_figures['hausdorff_m']:.2f} m; prior from {summary['prior']['source']}; RLS updates "
        f"{summary['rls']['updates']}"
    )
    print(json.dumps(summary))  # the only stdout line: machine-readable
    raise typer.Exit(ExitCode.for_end(summary["end"]))
