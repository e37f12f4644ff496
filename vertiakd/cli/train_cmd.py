"""``vertiakd train``: the whole pipeline, data collection included when the data folder is empty."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from vertiakd.cli import DEVICE, app, device_arg
from vertiakd.devices import PRECISION_ENV, PRECISION_HELP, check_precision

if TYPE_CHECKING:
    from rich.console import Console

    from vertiakd.config import Preset


@app.command()
def train(
    data: Path = typer.Option(Path("runs/quick/data"), "--data", help="fleet dataset (collected if missing)"),
    out: Path = typer.Option(
        Path("runs/quick"), "--out", help="training folder; the bundle goes to OUT/bundle"
    ),
    preset_name: str = typer.Option("quick", "--preset", help="quick (2 CPU cores) or paper (GPU)"),
    seed: int = typer.Option(0, "--seed", help="seed of collection and every training stage"),
    workers: int = typer.Option(2, "--workers", help="parallel collection processes"),
    reuse: Path | None = typer.Option(
        None,
        "--reuse",
        help="a bundle trained on the same data, seed and settings whose autoencoders, mobility encoder "
        "and descriptors are kept: only the function encoder and the coefficients are trained",
    ),
    overrides: list[str] = typer.Option(
        [],
        "--set",
        help="override a preset value, SECTION.FIELD=VALUE (JSON value), repeatable",
    ),
    device: str = DEVICE,
    precision: str = typer.Option("fp32", "--precision", envvar=PRECISION_ENV, help=PRECISION_HELP),
) -> None:
    """Train autoencoders, mobility encoder, descriptors, function encoder and coefficient library."""

    import torch
    from rich.console import Console
    from rich.table import Table

    from vertiakd.bundle import Bundle, BundleError
    from vertiakd.config import preset, with_overrides
    from vertiakd.distributed import barrier, process_group
    from vertiakd.pipeline import train as run_train

    console = Console()
    try:
        cfg = with_overrides(preset(preset_name), [f"seed={seed}", *overrides])
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--set") from exc
    on = device_arg(device)
    try:
        check_precision(precision)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--precision") from exc
    with process_group(on) as (rank, size):
        if size > 1:
            on = torch.device(on.type)  # cuda: the device process_group gave this process (LOCAL_RANK)
        seconds: dict[str, float] = {}
        # Under torchrun process 0 collects, prints and writes; the others wait for the data and train.
        collected = ensure_fleet_data(cfg, data, workers, console) if rank == 0 else None
        barrier()
        if collected is not None:
            seconds["collect"] = collected
        if rank == 0:
            console.rule(
                f"train ({cfg.name} preset, seed {cfg.seed}, on {on}, {precision}, {size} process(es))"
            )
        try:
            earlier = None if reuse is None else Bundle.open(reuse)
            report = run_train(
                data,
                out,
                cfg,
                console=console if rank == 0 else None,
                extra_provenance={"command": "vertiakd train", "overrides": overrides},
                reuse=earlier,
                device=on,
                precision=precision,
            )
        except (ValueError, BundleError) as exc:
            raise typer.BadParameter(str(exc)) from exc
    if rank != 0:
        return
    seconds |= report.stage_seconds
    table = Table(title="stage wall times (s)")
    table.add_column("stage")
    table.add_column("s", justify="right")
    table.add_column("note")
    for stage, s in seconds.items():
        table.add_row(stage, f"{s:.1f}", "reused checkpoint" if stage in report.reused else "")
    table.add_row("total", f"{sum(seconds.values()):.1f}", "")
    console.print(table)
    console.print(f"bundle {report.manifest.version[:12]} written to {report.bundle}")


def ensure_fleet_data(cfg: Preset, data: Path, workers: int, console: Console) -> float | None:
    """Collect the preset's training fleet into ``data`` unless a dataset is there; refuse one recorded by
    another simulator (exit 2). Returns the collection's wall time (s), None when nothing was collected."""
    import time

    from sim.vehicle import SIMULATOR
    from vertiakd.dataset import MANIFEST, read_manifest

    if (data / MANIFEST).is_file():
        recorded = read_manifest(data).simulator
        if recorded != SIMULATOR:
            console.print(
                f"[red]{data} was recorded by simulator {recorded or 'unknown (older)'}, this build "
                f"simulates {SIMULATOR}: collect it again (remove the folder) rather than mix physics[/red]"
            )
            raise typer.Exit(2)
        return None
    from sim.collect import collect, sample_fleet
    from sim.terrain import WorldSpec

    console.rule(f"collect the {cfg.name} fleet dataset")
    start = time.perf_counter()
    fleet = [(f"train-{i}", c) for i, c in enumerate(sample_fleet(cfg.collect.fleet_size, cfg.seed))]
    worlds = [WorldSpec.parse(w) for w in cfg.collect.worlds]
    # The preset's collect section as given, --set overrides included (not the named preset's defaults).
    collect(
        fleet,
        worlds,
        data,
        preset_name=cfg.name,
        minutes=cfg.collect.minutes,
        episode_seconds=cfg.collect.episode_seconds,
        seed=cfg.seed,
        workers=workers,
    )
    return round(time.perf_counter() - start, 2)
