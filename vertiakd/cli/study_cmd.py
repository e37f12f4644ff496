"""``vertiakd study divergence``: trajectory divergence under the same commands (:mod:`sim.study`)."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli import app

study_app = typer.Typer(help="Simulator studies.", no_args_is_help=True)
app.add_typer(study_app, name="study")


def _metres(value: float) -> str:
    return f"{value:.2e}" if value < 1e-3 else f"{value:.3f}"


@study_app.command("divergence")
def divergence(
    world: str = typer.Option("3:high", "--world", help="SEED:DIFFICULTY, e.g. 3:high"),
    out: Path = typer.Option(Path("runs/study"), "--out", help="folder for divergence.json and .png"),
    trials: int = typer.Option(6, "--trials", min=1, help="command sequences and start headings"),
    seed: int = typer.Option(0, "--seed", help="seed of the command sequences"),
    preset_name: str = typer.Option("quick", "--preset", help="quick or paper"),
) -> None:
    """Distance (m) and Table I's pose MSE between trajectories at 1, 2, 4 and 6.4 s: a 1 um start offset
    and a 0.1% mass change against mass, tyre friction, springs and surface class; then roll, pitch and
    suspension statistics per arm."""
    import json

    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from sim.study import divergence_study, plot
    from sim.terrain import WorldSpec, generate
    from vertiakd.config import preset

    console = Console()
    try:
        spec = WorldSpec.parse(world)
        patch = preset(preset_name).patch
    except ValueError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from exc
    built = generate(spec)
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"driving on {spec.world_id}", total=trials)

        def advance(kept: bool) -> None:
            progress.update(task, advance=1 if kept else 0)

        result = divergence_study(built, patch, trials=trials, seed=seed, on_trial=advance)

    table = Table(
        title=f"Divergence on {spec.world_id}: planar distance (m), mean (max) of {result.trials} trials"
    )
    table.add_column("comparison")
    for h in result.horizons_s:
        table.add_column(f"{h:g} s", justify="right")
    for comparison in result.comparisons:
        d = result.distances(comparison)
        table.add_row(
            comparison.name,
            *(f"{_metres(d[:, k].mean())} ({_metres(d[:, k].max())})" for k in range(len(result.horizons_s))),
        )
    console.print(table)

    summary = result.to_json()
    zero = list(summary["zero_motion_pose_mse"].values())
    pose = Table(
        title="Pose MSE between the arms over the first steps (Table I's metric, m² and rad²), "
        "and its share of the zero-motion error"
    )
    pose.add_column("comparison")
    for h in result.horizons_s:
        pose.add_column(f"{h:g} s", justify="right")
    pose.add_row("zero motion (nominal)", *(f"{z:.4f}" for z in zero))
    for name, by_horizon in summary["pose_mse"].items():
        pose.add_row(
            name, *(f"{m:.4f} ({100 * m / z:.1f}%)" for m, z in zip(by_horizon.values(), zero, strict=True))
        )
    console.print(pose)

    stats = Table(title="Per arm, every step of every trial: mean ± std")
    for column in ("arm", "roll (deg)", "pitch (deg)", "suspension (mm)", "speed (m/s)", "slip (m/s)"):
        stats.add_column(column, justify="left" if column == "arm" else "right")
    for label in result.arms():
        s = result.arm_stats(label)
        stats.add_row(
            label,
            *(
                f"{s[f'{name}_mean']:.2f} ± {s[f'{name}_std']:.2f}"
                for name in ("roll_deg", "pitch_deg", "suspension_mm", "speed_mps", "slip_mps")
            ),
        )
    console.print(stats)

    out.mkdir(parents=True, exist_ok=True)
    (out / "divergence.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(result, out / "divergence.png")
    redrawn = f"; {result.redrawn} trials redrawn after leaving the map" if result.redrawn else ""
    console.print(f"wrote {out / 'divergence.json'} and {out / 'divergence.png'}{redrawn}")
