"""``vertiakd demo``: the main job, end to end on embedded defaults (see vertiakd/experiments/demo.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli import app


@app.command()
def demo(
    out: Path = typer.Option(
        Path("runs/demo"), "--out", help="where the demo writes registry, logs, results"
    ),
    vehicle: str = typer.Option(
        "1.3,0.68,0.9", "--vehicle", help="the new vehicle: mass_scale,tire_friction,spring_scale"
    ),
    world: str = typer.Option("7:mid", "--world", help="SEED:DIFFICULTY the new vehicle drives"),
    bundle: Path | None = typer.Option(None, "--bundle", help="fleet bundle (default: bundles/quick)"),
    minutes: float = typer.Option(1.0, "--minutes", help="minutes of exploration for the prior"),
) -> None:
    """Fleet server on SQLite + the quick library + a new vehicle's one-minute log -> its prior."""
    import json

    from rich.console import Console

    from vertiakd.config import VehicleConfig
    from vertiakd.experiments.demo import run_demo

    console = Console()
    try:
        config = VehicleConfig.parse(vehicle)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--vehicle") from exc
    results = run_demo(out, config, world, bundle, minutes, console)
    (out / "priors.json").write_text(json.dumps(results, indent=1))
    console.print(
        f"priors written to {out / 'priors.json'}; the new vehicle's log is {out / 'novel_vehicle.npz'}"
    )
