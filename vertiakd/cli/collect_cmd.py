"""``vertiakd collect``: record sinusoidal exploration for one vehicle or a fleet, over one or more worlds."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli import app


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", help="dataset directory to write"),
    vehicle: list[str] = typer.Option(
        [], "--vehicle", help="mass_scale,tire_friction,spring_scale; repeat for several vehicles"
    ),
    vehicle_id: list[str] = typer.Option(
        [], "--id", help="id of each --vehicle, in order (default veh-0, veh-1, ...)"
    ),
    fleet: int = typer.Option(0, "--fleet", help="sample N training vehicles from the training ranges"),
    world: list[str] = typer.Option(
        [], "--world", help="SEED:DIFFICULTY (low|mid|high); repeat for several (default: the preset's)"
    ),
    minutes: float | None = typer.Option(None, "--minutes", help="simulated minutes per vehicle and world"),
    preset_name: str = typer.Option("quick", "--preset", help="quick or paper (patch size, defaults)"),
    seed: int = typer.Option(0, "--seed", help="base seed; the same seeds give identical logs"),
    workers: int = typer.Option(2, "--workers", help="parallel collection processes"),
    platform: list[str] = typer.Option(
        [],
        "--platform",
        help="the platform of each --vehicle in order, or one for all (sim.vehicle.PLATFORMS); without "
        "--vehicle, one vehicle per platform, named after it, at the nominal configuration",
    ),
) -> None:
    """Collect a dataset: every vehicle drives every world; one log per pair plus the world maps."""
    from rich.console import Console
    from rich.table import Table

    from sim.collect import collect as run_collect
    from sim.collect import sample_fleet
    from sim.study import NOMINAL
    from sim.terrain import WorldSpec
    from vertiakd.config import VehicleConfig, preset

    cfg = preset(preset_name)
    try:
        configs = [VehicleConfig.parse(v) for v in vehicle]
        if vehicle_id and len(vehicle_id) != len(configs):
            raise ValueError(f"--id given {len(vehicle_id)} times for {len(configs)} --vehicle options")
        ids = list(vehicle_id) or [f"veh-{i}" for i in range(len(configs))]
        pairs = list(zip(ids, configs, strict=True))
        platforms: dict[str, str] = {}
        if platform and not pairs and not fleet:  # a fleet of platforms, one vehicle each
            pairs = [(name, NOMINAL) for name in platform]
            platforms = {name: name for name in platform}
        else:
            if fleet or not pairs:
                n = fleet or cfg.collect.fleet_size
                pairs += [(f"train-{i}", c) for i, c in enumerate(sample_fleet(n, seed))]
            if platform:
                if len(platform) not in (1, len(pairs)):
                    raise ValueError(f"--platform given {len(platform)} times for {len(pairs)} vehicles")
                platforms = {vid: platform[i % len(platform)] for i, (vid, _) in enumerate(pairs)}
        specs = [WorldSpec.parse(w) for w in (world or cfg.collect.worlds)]
        manifest = run_collect(
            pairs,
            specs,
            out,
            preset_name=preset_name,
            minutes=minutes,
            seed=seed,
            workers=workers,
            platforms=platforms,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    table = Table(title=f"dataset {out}")
    for col in ("vehicle", "config", "world", "transitions", "episodes", "episode ends", "wall s"):
        table.add_column(col)
    configs_by_id = {v.vehicle_id: v.config for v in manifest.vehicles}
    for entry in manifest.logs:
        table.add_row(
            entry.vehicle_id,
            configs_by_id[entry.vehicle_id].label(),
            entry.world_id,
            str(entry.transitions),
            str(entry.episodes),
            ", ".join(f"{k}: {v}" for k, v in sorted(entry.episode_end.items())),
            f"{entry.wall_s:.1f}",
        )
    console = Console()
    console.print(table)
    for vid, config in configs_by_id.items():
        if problems := config.out_of_range():
            console.print(
                f"[yellow]{vid} {config.label()} is outside the training ranges "
                f"({'; '.join(problems)}): fleet models extrapolate for it[/yellow]"
            )
