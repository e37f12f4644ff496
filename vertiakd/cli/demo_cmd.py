"""``vertiakd demo``: the main job, end to end on embedded defaults.

Today it runs what exists end to end: a small two-vehicle fleet dataset collected over one world on
the quick preset, validated and summarised.
"""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli import app


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="where the demo writes its data"),
    minutes: float = typer.Option(0.5, "--minutes", help="simulated minutes per vehicle"),
    world: str = typer.Option("1:mid", "--world", help="SEED:DIFFICULTY of the demo world"),
) -> None:
    """Collect a small fleet dataset and print its summary."""
    from rich.console import Console

    from sim.collect import collect, sample_fleet
    from sim.terrain import WorldSpec
    from vertiakd.logs import read_log, summarize

    console = Console()
    fleet = [(f"train-{i}", c) for i, c in enumerate(sample_fleet(2, seed=0))]
    console.rule("VertiAKD demo: collect a fleet dataset")
    manifest = collect(fleet, [WorldSpec.parse(world)], out / "data", minutes=minutes, seed=0)
    for entry in manifest.logs:
        summary = summarize(read_log(out / "data" / entry.file))
        console.print(f"[bold]{entry.file}[/bold] ({entry.wall_s:.1f} s wall)")
        console.print_json(data=summary)
    console.print(f"dataset written to {out / 'data'}")
