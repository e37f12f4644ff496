"""``vertiakd demo``: the main job, end to end on embedded defaults (see vertiakd/experiments/demo.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from client.outcome import ExitCode
from vertiakd.cli import app, interruptible, use_cores


@app.command(epilog=ExitCode.help())
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="run folder: registry, logs, plot, summary"),
    bundle: Path | None = typer.Option(None, "--bundle", help="fleet bundle (default: bundles/quick)"),
    vehicle: str = typer.Option(
        "1.3,0.68,0.9", "--vehicle", help="the new vehicle: mass_scale,tire_friction,spring_scale"
    ),
    world: str = typer.Option("7:mid", "--world", help="SEED:DIFFICULTY the new vehicle drives in"),
    path: str = typer.Option(
        "s-curve", "--path", help="reference path: straight, s-curve, loop, or a .csv / .json waypoint file"
    ),
    path_length: float = typer.Option(12.0, "--path-length", help="m, length of a named path"),
    time_limit: float = typer.Option(40.0, "--time-limit", help="s of vehicle time to reach the goal"),
    explore_s: float = typer.Option(60.0, "--explore-s", help="s of exploration for the prior"),
    samples: int = typer.Option(
        128,
        "--samples",
        help="MPPI samples K at most: fewer when plans miss the 80 ms deadline (a busy or slow machine)",
    ),
    horizon: int = typer.Option(20, "--horizon", help="MPPI horizon T (steps of 0.1 s)"),
) -> None:
    """Fleet server + a simulated new vehicle over Zenoh + the vehicle client: prior, then MPPI with RLS.

    The defaults (a minute of exploration, then 12 m at 10 Hz) take about a minute and a half on 2 CPU
    cores. Every process it starts is stopped when it ends, also on Ctrl-C (or SIGTERM) and on errors.
    It exits 0 only when the vehicle reached the goal (the exit codes are below)."""
    from rich.console import Console

    from client.sdk import ApiError
    from vertiakd.experiments.demo import COMMITTED_BUNDLE, DemoSettings, run_demo

    console = Console()
    try:
        settings = DemoSettings(
            out=out,
            bundle=bundle or COMMITTED_BUNDLE,
            vehicle=vehicle,
            world=world,
            path=path,
            path_length_m=path_length,
            time_limit_s=time_limit,
            explore_s=explore_s,
            samples=samples,
            horizon=horizon,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    use_cores(1)  # the vehicle process and the server share the cores with the client

    def logs() -> str:
        written = [str(p) for p in (out / "server.log", out / "vehicle.log") if p.is_file()]
        return f" (logs: {', '.join(written)})" if written else ""

    try:
        with interruptible():
            result = run_demo(settings, console)
    except KeyboardInterrupt as exc:
        console.print("[yellow]interrupted: every process the demo started is stopped[/yellow]")
        raise typer.Exit(ExitCode.INTERRUPTED) from exc
    except Exception as exc:
        if (code := ExitCode.for_error(exc)) is None:
            raise
        refused = "the fleet server refused: " if isinstance(exc, ApiError) else ""
        console.print(f"error: {refused}{exc}{logs()}", markup=False)
        raise typer.Exit(code) from exc
    raise typer.Exit(ExitCode.for_end(result["client"]["end"]))
