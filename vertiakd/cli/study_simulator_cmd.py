"""``vertiakd study divergence`` (trajectory divergence under the same commands, :mod:`sim.study`) and
``vertiakd study heterogeneity`` (does a model see the vehicle configuration,
:mod:`vertiakd.experiments.heterogeneity`): the studies that drive the simulator."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli.study_cmd import _exit_2_on_bad_input, _write_study


def _metres(value: float) -> str:
    return f"{value:.2e}" if value < 1e-3 else f"{value:.3f}"


def divergence(
    world: list[str] = typer.Option(
        ["1:flat", "2:mid", "3:high"], "--world", help="SEED:DIFFICULTY, e.g. 3:high; repeat for several"
    ),
    vehicle: str | None = typer.Option(
        None, "--vehicle", help="nominal mass_scale,tire_friction,spring_scale (default: the box centre)"
    ),
    magnitude: list[float] | None = typer.Option(
        None,
        "--magnitude",
        help="perturbation, rad for yaw and relative otherwise; repeat (default 1e-6..1e-3)",
    ),
    out: Path = typer.Option(Path("runs/study"), "--out", help="folder for divergence.json, .png, report.md"),
    trials: int = typer.Option(12, "--trials", min=1, help="command sequences and start headings per world"),
    seed: int = typer.Option(0, "--seed", help="seed of the command sequences"),
) -> None:
    """How far the 6.4 s end point moves when the start yaw, the start speed or one configuration entry
    is perturbed by 1e-6 to 1e-3, whether it moves 10x per decade, how often the tyres' contact set
    changes, and the issue's targets (PASS/FAIL; the exit status stays 0)."""
    import numpy as np
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from sim.study import (
        KINDS,
        LINEAR_FACTOR,
        MAGNITUDES,
        NOMINAL,
        START_SPEED_MPS,
        check_inputs,
        divergence_study,
        linear_counts,
    )
    from sim.terrain import WorldSpec, generate
    from vertiakd.config import DT, VehicleConfig, preset

    console = Console()
    with _exit_2_on_bad_input(console):
        specs = [WorldSpec.parse(w) for w in world]
        ids = [s.world_id for s in specs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"each --world once, got {', '.join(world)}")
        nominal = NOMINAL if vehicle is None else VehicleConfig.parse(vehicle)
        magnitudes = magnitude or MAGNITUDES
        check_inputs(nominal, magnitudes, KINDS, START_SPEED_MPS)
    worlds = [generate(spec) for spec in specs]
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("driving", total=trials * len(worlds))

        def advance(world_id: str, kept: bool) -> None:
            progress.update(task, advance=1 if kept else 0, description=f"driving on {world_id}")

        # The patch only shapes terrain crops, which the study does not take.
        result = divergence_study(
            worlds, preset("quick").patch, nominal, trials, seed, magnitudes=magnitudes, on_trial=advance
        )

    horizon = f"{result.steps * DT:g} s"
    for w in result.worlds:
        table = Table(
            title=f"{w.world_id}: distance at {horizon} (m), median (max) of {result.trials} trials; "
            f"trials growing by the magnitude ratio within x{LINEAR_FACTOR:g}, per decade"
        )
        table.add_column("kind")
        for m in result.magnitudes:
            table.add_column(f"{m:g}", justify="right")
        table.add_column("linear", justify="right")
        counts = linear_counts(w.end, result.magnitudes)
        for k, kind in enumerate(result.kinds):
            table.add_row(
                kind,
                *(f"{_metres(float(np.median(d)))} ({_metres(float(d.max()))})" for d in w.end[k]),
                " ".join(f"{c}/{result.trials}" for c in counts[k]),
            )
        console.print(table)
        redrawn = f"; {w.redrawn} trials redrawn after leaving the map" if w.redrawn else ""
        console.print(
            f"contact-set changes per 1000 physics steps: {w.exploration_contacts.mean():.1f} under the "
            f"exploration, {w.steady_turn_contacts:.1f} in the steady turn{redrawn}"
        )
    targets = Table(title="Targets")
    for column in ("world", "target", "measured", "threshold", "result"):
        targets.add_column(column, justify="left" if column in ("world", "target") else "right")
    for t in result.targets:
        targets.add_row(
            t["world"],
            t["target"],
            f"{t['measured']:.3g}",
            f"{t['op']} {t['threshold']:g}",
            "[green]PASS[/green]" if t["pass"] else "[red]FAIL[/red]",
        )
    console.print(targets)

    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(result.report())
    _write_study(console, out, "divergence", result.to_json(), result.plot, f" and {out / 'report.md'}")


def heterogeneity(
    vehicle: list[str] = typer.Option(
        [], "--vehicle", help="mass_scale,tire_friction,spring_scale of a training vehicle; repeat"
    ),
    fleet: str | None = typer.Option(None, "--fleet", help="add a preset's training fleet: quick or paper"),
    novel: list[str] = typer.Option(
        [],
        "--novel",
        help="a vehicle whose targets are checked, added if not a --vehicle; repeat (default: the paper's "
        "0.6,0.75,1.2, 1.6,0.8,1.6 and 0.6,0.7,0.8)",
    ),
    world: list[str] = typer.Option(["1:flat", "2:mid"], "--world", help="SEED:DIFFICULTY; repeat"),
    minutes: float = typer.Option(3.0, "--minutes", help="simulated minutes per vehicle and world"),
    episode_seconds: float = typer.Option(
        20.0, "--episode-seconds", help="longest episode (s); the fitting and scoring halves are episodes"
    ),
    lags: int = typer.Option(1, "--lags", min=0, help="previous steps in the models' features"),
    seed: int = typer.Option(0, "--seed", help="seed of the commands (the same for every vehicle) and split"),
    workers: int = typer.Option(2, "--workers", min=1, help="parallel collection processes"),
    out: Path = typer.Option(
        Path("runs/heterogeneity"), "--out", help="folder for heterogeneity.json and .png, and report.md"
    ),
) -> None:
    """Does a 10 Hz model see the vehicle configuration? One ridge model per vehicle, every vehicle
    driving the same commands, scored on every vehicle's held-out episodes: the planar position error
    after 1 and 16 steps over the data's own model's, with a 0.1% heavier twin of each novel vehicle as
    the noise floor. Exits 0 whether or not the targets pass."""
    from rich.console import Console
    from rich.table import Table

    from sim.collect import sample_fleet
    from sim.terrain import WorldSpec
    from vertiakd.config import VehicleConfig, preset
    from vertiakd.experiments.heterogeneity import PAPER_NOVEL, heterogeneity_study
    from vertiakd.experiments.heterogeneity_report import plot, report, vehicle_label

    console = Console()
    with _exit_2_on_bad_input(console):
        configs = [VehicleConfig.parse(v) for v in vehicle]
        if fleet is not None:
            try:
                cfg = preset(fleet)
            except ValueError as exc:
                raise ValueError(f"--fleet: {exc}") from None
            configs += sample_fleet(cfg.collect.fleet_size, cfg.seed)
        doc = heterogeneity_study(
            configs,
            [WorldSpec.parse(w) for w in world],
            minutes,
            seed,
            novel=[VehicleConfig.parse(v) for v in novel] or PAPER_NOVEL,
            lags=lags,
            episode_seconds=episode_seconds,
            workers=workers,
            show_progress=True,
        )
    names = [vehicle_label(v) for v in doc["vehicles"]]
    steps = str(doc["horizon"])
    table = Table(title=f"{steps}-step position error of the model (row) on the data of (column) / its own")
    table.add_column("model \\ data")
    for name in names:
        table.add_column(name, justify="right")
    for name, row in zip(names, doc["ratio"][steps], strict=True):
        table.add_row(name, *(f"{r:.2f}" for r in row))
    console.print(table)
    for t in doc["targets"]:
        near, twin = t["nearest_ratio"], t["twin_ratio"]
        console.print(
            f"{t['config']}: nearest training vehicle {t['nearest']['config']} (distance "
            f"{t['nearest']['normalized_distance']:.2f}) {near['value']:.2f}, target {near['target']} "
            f"{'[green]PASS[/green]' if near['pass'] else '[red]FAIL[/red]'}; twin {twin['value']:.2f}, "
            f"target {twin['target']} {'[green]PASS[/green]' if twin['pass'] else '[red]FAIL[/red]'}"
        )
    console.print(f"took {doc['wall_s']['total']:.0f} s (collection {doc['wall_s']['collect']:.0f} s)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(report(doc))
    _write_study(
        console, out, "heterogeneity", doc, lambda path: plot(doc, path), f" and {out / 'report.md'}"
    )


def platforms(
    platform: list[str] = typer.Option(
        ["four-wheeler", "open-diff", "locked-diff", "heavy-payload", "tracked", "trailer"],
        "--platform",
        help="a platform of sim.vehicle.PLATFORMS; repeat (at least two)",
    ),
    world: list[str] = typer.Option(["1:flat", "2:mid"], "--world", help="SEED:DIFFICULTY; repeat"),
    minutes: float = typer.Option(3.0, "--minutes", help="simulated minutes per platform and world"),
    episode_seconds: float = typer.Option(20.0, "--episode-seconds", help="longest episode (s)"),
    lags: int = typer.Option(1, "--lags", min=0, help="previous steps in the models' features"),
    seed: int = typer.Option(
        0, "--seed", help="seed of the commands (the same for every platform) and split"
    ),
    workers: int = typer.Option(2, "--workers", min=1, help="parallel collection processes"),
    out: Path = typer.Option(
        Path("runs/platforms"), "--out", help="folder for platforms.json, .png, report.md"
    ),
) -> None:
    """Are the platforms different to a 10 Hz model? heterogeneity's ridge models, one per platform at the
    nominal configuration, every platform driving the same commands: each model's 16-step position error
    on every platform's held-out episodes over that platform's own model's. Exits 0 either way."""
    from rich.console import Console
    from rich.table import Table

    from sim.terrain import WorldSpec
    from vertiakd.experiments.heterogeneity import platform_study
    from vertiakd.experiments.heterogeneity_report import platform_plot, platform_report

    console = Console()
    with _exit_2_on_bad_input(console):
        doc = platform_study(
            platform,
            [WorldSpec.parse(w) for w in world],
            minutes,
            seed,
            lags=lags,
            episode_seconds=episode_seconds,
            workers=workers,
            show_progress=True,
        )
    steps = str(doc["horizon"])
    table = Table(title=f"{steps}-step position error of the model (row) on the data of (column) / its own")
    table.add_column("model \\ data")
    for name in doc["platforms"]:
        table.add_column(name, justify="right")
    for name, row in zip(doc["platforms"], doc["ratio"][steps], strict=True):
        table.add_row(name, *(f"{r:.2f}" for r in row))
    console.print(table)
    best = ", ".join(f"{k} {v:.2f}" for k, v in doc["own_best"].items())
    verdict = "[green]every platform's own model is the best on its data[/green]"
    console.print(
        f"smallest other model's ratio: {best}; " + (verdict if doc["all_own_best"] else "[red]not all[/red]")
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(platform_report(doc))
    _write_study(
        console, out, "platforms", doc, lambda path: platform_plot(doc, path), f" and {out / 'report.md'}"
    )
