"""``vertiakd eval``: the paper's experiments on a trained library. Each experiment is one command of
``eval_app``; ``vertiakd eval prediction`` is Table I."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli import app

eval_app = typer.Typer(help="Evaluate a trained library (the paper's experiments).", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


@eval_app.command("prediction")
def prediction(
    bundle: Path = typer.Option(..., "--bundle", help="bundle directory (vertiakd train's OUT/bundle)"),
    novel: list[str] = typer.Option(
        ..., "--novel", help="novel vehicle mass_scale,tire_friction,spring_scale; repeat for several"
    ),
    world: list[str] = typer.Option(
        [],
        "--world",
        help="SEED:DIFFICULTY to collect the novel vehicles in; repeat for several "
        "(default: the bundle's training worlds plus one unseen world, the next seed at 'mid')",
    ),
    adapt_minutes: float = typer.Option(
        1.0, "--adapt-minutes", help="minutes of driving behind the second prior"
    ),
    adapt_trajectories: int = typer.Option(
        3, "--adapt-trajectories", help="trajectories of L steps behind the main prior (paper: 3)"
    ),
    minutes: float | None = typer.Option(
        None, "--minutes", help="simulated minutes per novel vehicle (default: preset collect.novel_minutes)"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of collection, split and From Scratch training"),
    workers: int = typer.Option(2, "--workers", help="parallel collection processes"),
    threads: int = typer.Option(
        1, "--threads", help="torch threads (one avoids contention on a shared 2-core machine)"
    ),
    out: Path = typer.Option(..., "--out", help="folder for report.md, results.json, PNGs and the data"),
) -> None:
    """Table I: 64-step prediction error of VertiAKD, each retained descriptor and From Scratch on novel
    vehicles, with and without their configuration."""
    import torch
    from rich.console import Console

    from sim.terrain import WorldSpec
    from vertiakd.bundle import Bundle
    from vertiakd.config import VehicleConfig, preset
    from vertiakd.experiments.prediction import PredictionSettings, run_prediction

    torch.set_num_threads(threads)
    console = Console()
    try:
        configs = [VehicleConfig.parse(v) for v in novel]
        specs = [WorldSpec.parse(w) for w in world]
        # Experiment sizes come from this code's preset of the bundle's name; model sizes from the bundle.
        cfg = preset(Bundle.open(bundle).manifest.preset)
        overrides = {"minutes": minutes} if minutes is not None else {}
        settings = PredictionSettings.from_preset(
            cfg,
            adapt_minutes=adapt_minutes,
            adapt_trajectories=adapt_trajectories,
            seed=seed,
            workers=workers,
            **overrides,
        )
        results = run_prediction(bundle, configs, out, settings, specs or None, console)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    for vehicle in results["vehicles"]:
        for mode, a in vehicle["acceptance"].items():
            console.print(
                f"{vehicle['label']} {mode}: VertiAKD {a['vertiakd_mse']:.4f}, best retained descriptor "
                f"{a['best_retained_mse']:.4f} ({100 * a['gain_over_best_retained']:+.1f}%), From Scratch "
                f"{a['scratch_mse']:.4f}"
            )
    console.print(f"report written to {out / 'report.md'} ({results['wall_s']['total']:.0f} s)")
