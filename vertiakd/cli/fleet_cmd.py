"""``vertiakd fleet``: the compose topology on one machine without Docker (vertiakd/experiments/fleet.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from client.outcome import ExitCode
from vertiakd.cli import app, interruptible


@app.command()
def fleet(
    out: Path = typer.Option(
        Path("runs/fleet"), "--out", help="run folder: logs, each vehicle's run, fleet.json"
    ),
    vehicle: list[str] = typer.Option(
        [],
        "--vehicle",
        help="a vehicle mass_scale,tire_friction,spring_scale, repeatable (default: --vehicles)",
    ),
    vehicles: int = typer.Option(
        3,
        "--vehicles",
        min=1,
        help="without --vehicle: this many, Latin hypercube drawn over the training ranges",
    ),
    seed: int = typer.Option(1, "--seed", help="seed of the drawn vehicles"),
    world: list[str] = typer.Option(
        ["7:mid"], "--world", help="SEED:DIFFICULTY, repeatable: vehicles cycle them"
    ),
    bundle: Path | None = typer.Option(None, "--bundle", help="fleet library (default: bundles/quick)"),
    registry_url: str | None = typer.Option(
        None,
        "--registry-url",
        help="registry database, e.g. postgresql+psycopg://postgres@127.0.0.1:5432/test (default: a fresh "
        "SQLite file in the run folder)",
    ),
    workers: int = typer.Option(2, "--workers", min=1, help="fleet server processes"),
    path: str = typer.Option(
        "s-curve", "--path", help="reference path: straight, s-curve, loop, or a waypoint file"
    ),
    path_length: float = typer.Option(10.0, "--path-length", help="m, length of a named path"),
    explore_s: float = typer.Option(60.0, "--explore-s", help="s of exploration for each vehicle's prior"),
    time_limit: float = typer.Option(60.0, "--time-limit", help="s of vehicle time to reach the goal"),
    samples: int = typer.Option(64, "--samples", help="MPPI samples K at most per client"),
    horizon: int = typer.Option(20, "--horizon", help="MPPI horizon T (steps of 0.1 s)"),
) -> None:
    """A Zenoh router, the fleet server with several workers on one registry, and N simulated vehicles
    each driven by its own client, as separate processes on loopback: what docker/compose.yaml runs.

    Exits 0 when every client got its prior from the server and the registry holds it; fleet.json has
    each vehicle's end, prior and control rate."""
    from rich.console import Console

    from sim.collect import sample_fleet
    from vertiakd.config import VehicleConfig
    from vertiakd.experiments.demo import COMMITTED_BUNDLE
    from vertiakd.experiments.fleet import FleetSettings, run_fleet

    console = Console()
    try:
        configs = [VehicleConfig.parse(v) for v in vehicle] if vehicle else sample_fleet(vehicles, seed)
        settings = FleetSettings(
            out=out,
            vehicles=tuple(c.require_simulable() for c in configs),
            worlds=tuple(world),
            bundle=bundle or COMMITTED_BUNDLE,
            registry_url=registry_url,
            workers=workers,
            path=path,
            path_length_m=path_length,
            explore_s=explore_s,
            time_limit_s=time_limit,
            samples=samples,
            horizon=horizon,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc

    try:
        with interruptible():
            summary = run_fleet(settings, console)
    except KeyboardInterrupt as exc:
        console.print("[yellow]interrupted: every process the fleet started is stopped[/yellow]")
        raise typer.Exit(ExitCode.INTERRUPTED) from exc
    ok = summary["all_priors_from_server"] and summary["registry_holds_every_prior"]
    console.print(f"fleet summary: {out / 'fleet.json'}; {summary['goals']}/{len(configs)} reached the goal")
    raise typer.Exit(0 if ok else 1)
