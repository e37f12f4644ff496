"""``vertiakd sim``: run one simulated vehicle as a Zenoh process (see :mod:`sim.process`)."""

from __future__ import annotations

import typer

from vertiakd.cli import app


@app.command()
def sim(
    vehicle: str = typer.Option(..., "--vehicle", help="mass_scale,tire_friction,spring_scale"),
    world: str = typer.Option(..., "--world", help="SEED:DIFFICULTY, e.g. 3:high"),
    vehicle_id: str = typer.Option(..., "--id", help="vehicle id used in every key expression"),
    listen: str | None = typer.Option(
        None,
        "--listen",
        help="Zenoh locator to listen on (default tcp/127.0.0.1:7447 unless --connect is given)",
    ),
    connect: str | None = typer.Option(None, "--connect", help="Zenoh locator to connect to, e.g. a router"),
    rate: float = typer.Option(1.0, "--rate", help="speed-up over real time (1.0: 10 steps per second)"),
    preset_name: str = typer.Option("quick", "--preset", help="quick or paper (local map size)"),
    duration: float | None = typer.Option(None, "--duration", help="simulated seconds, then exit"),
    map_every: int = typer.Option(1, "--map-every", help="publish the local map every N steps"),
    start: str = typer.Option("0,0,0", "--start", help="start pose x,y,yaw (m, m, rad), also for resets"),
) -> None:
    """Publish state and local map at 10 Hz, apply commands, brake when they stop, serve resets.

    Progress goes to stderr; on exit one JSON line on stdout summarises the run."""
    import json

    import zenoh
    from rich.console import Console

    from sim.process import run_vehicle_process
    from sim.terrain import WorldSpec
    from vertiakd.config import VehicleConfig, preset
    from vertiakd.wire import DEFAULT_ENDPOINT

    console = Console(stderr=True)
    try:
        config = VehicleConfig.parse(vehicle).require_simulable()
        spec = WorldSpec.parse(world)
        pose = tuple(float(v) for v in start.split(","))
        if len(pose) != 3:
            raise ValueError(f"--start needs x,y,yaw, got {start!r}")
        report = run_vehicle_process(
            config,
            spec,
            vehicle_id,
            preset(preset_name).patch,
            listen=listen or (DEFAULT_ENDPOINT if connect is None else None),
            connect=connect,
            rate=rate,
            duration=duration,
            map_every=map_every,
            start=(pose[0], pose[1], pose[2]),
            console=console,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except zenoh.ZError as exc:
        console.print(f"zenoh: {exc}", style="red", markup=False)
        raise typer.Exit(1) from exc
    summary = {
        "vehicle_id": report.vehicle_id,
        "steps": report.steps,
        "wall_s": round(report.wall_s, 2),
        "commands": report.commands,
        "invalid_commands": report.invalid_commands,
        "watchdog_stops": report.watchdog_stops,
        "resets": report.resets,
        "overruns": report.overruns,
        "command_latency": report.latency_ms(),
    }
    print(json.dumps(summary))  # the only stdout line: machine-readable
