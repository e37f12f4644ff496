"""``vertiakd study divergence`` (trajectory divergence under the same commands, :mod:`sim.study`),
``vertiakd study identification`` (descriptor identification on the training fleet,
:mod:`vertiakd.experiments.identification`), ``vertiakd study transfer`` (leave one training vehicle
out of the library, :mod:`vertiakd.experiments.transfer`), ``vertiakd study history`` (what the
paper's state leaves out of a one-step increment, :mod:`vertiakd.experiments.history`) and ``vertiakd
study heterogeneity`` (does a model see the vehicle configuration,
:mod:`vertiakd.experiments.heterogeneity`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from vertiakd.cli import app

if TYPE_CHECKING:
    from rich.console import Console

    from vertiakd.bundle import Bundle

study_app = typer.Typer(help="Simulator studies.", no_args_is_help=True)
app.add_typer(study_app, name="study")


@contextmanager
def _exit_2_on_bad_input(console: Console) -> Iterator[None]:
    """An unreadable bundle or dataset, or data a study cannot use: the message in red, exit status 2."""
    try:
        yield
    except (OSError, ValueError) as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from exc


def _is_training_data(console: Console, bundle: Bundle, data: Path) -> bool:
    """Whether ``data`` is the dataset ``bundle`` was trained on (by sha256); a warning when it is not."""
    from vertiakd.dataset import content_sha256

    same = content_sha256(data) == bundle.manifest.provenance.get("dataset_sha256")
    if not same:
        console.print(
            "[yellow]this dataset is not the one the bundle was trained on (sha256 differs)[/yellow]"
        )
    return same


def _write_study(
    console: Console,
    out: Path,
    name: str,
    doc: Any,
    draw: Callable[[Path], None] | None = None,
    note: str = "",
) -> None:
    """``OUT/NAME.json`` (and ``OUT/NAME.png`` drawn by ``draw``), then a line saying what was written."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    written = [out / f"{name}.json"]
    written[0].write_text(json.dumps(doc, indent=2) + "\n")
    if draw is not None:
        written.append(out / f"{name}.png")
        draw(written[1])
    console.print(f"wrote {' and '.join(map(str, written))}{note}")


def _metres(value: float) -> str:
    return f"{value:.2e}" if value < 1e-3 else f"{value:.3f}"


@study_app.command("divergence")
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


@study_app.command("identification")
def identification(
    bundle_dir: Path = typer.Option(Path("bundles/quick"), "--bundle", help="the library to study"),
    data: Path = typer.Option(..., "--data", help="the dataset the bundle was trained on"),
    out: Path = typer.Option(Path("runs/identification"), "--out", help="folder for identification.json"),
    trajectories: int = typer.Option(3, "--trajectories", min=1, help="trajectories of L per small subset"),
    seed: int = typer.Option(0, "--seed", help="seed of the trajectory draw"),
) -> None:
    """Each training vehicle as if it were new: where its own descriptors rank, the SWD weight they get,
    how many descriptors are retained and the weights' effective number (1 / sum w^2)."""
    from rich.console import Console
    from rich.table import Table

    from vertiakd.bundle import Bundle
    from vertiakd.dataset import Dataset
    from vertiakd.experiments.identification import self_identification, summarize
    from vertiakd.prior import PriorEngine

    console = Console()
    with _exit_2_on_bad_input(console):
        bundle = Bundle.open(bundle_dir)
        dataset = Dataset.load(data)
        rows = self_identification(PriorEngine.from_bundle(bundle), dataset.logs, trajectories, seed)
    same_data = _is_training_data(console, bundle, data)
    table = Table(title=f"Descriptor identification on the training fleet, bundle {bundle.version[:12]}")
    for column in ("vehicle", "data", "mode", "top 3", "their SWD", "own", "rank", "weight", "kept", "eff."):
        table.add_column(column, justify="left" if column in ("vehicle", "data", "top 3", "own") else "right")
    for r in rows:
        table.add_row(
            r["vehicle"],
            r["subset"].replace(" trajectories", " traj"),
            r["mode"],
            ",".join(map(str, r["ranked"][:3])),
            " ".join(f"{s:.2f}" for s in r["swd"][:3]),
            ",".join(map(str, r["own"])),
            str(r["own_rank"]),
            f"{r['own_weight']:.2f}",
            f"{r['retained']}/{len(r['ranked'])}",
            f"{r['effective_descriptors']:.1f}",
        )
    console.print(table)
    summary = summarize(rows)
    for key, v in summary.items():
        console.print(
            f"{key}: own descriptor first for {v['own_first']} of {v['vehicles']} vehicles "
            f"({v['without_own']} own none); own weight "
            f"{v['own_weight_min']:.2f}-{v['own_weight_max']:.2f}, retained "
            f"{v['retained_min']}-{v['retained_max']}, effective number "
            f"{v['effective_min']:.1f}-{v['effective_max']:.1f}"
        )
    doc = {
        "bundle": bundle.version,
        "data": str(data),
        "training_data": same_data,
        "trajectories": trajectories,
        "seed": seed,
        "summary": summary,
        "rows": rows,
    }
    _write_study(console, out, "identification", doc)


@study_app.command("transfer")
def transfer(
    bundle_dir: Path = typer.Option(Path("bundles/quick"), "--bundle", help="the library to study"),
    data: Path = typer.Option(..., "--data", help="the dataset the bundle was trained on"),
    out: Path = typer.Option(Path("runs/transfer"), "--out", help="folder for transfer.json and .png"),
    trajectories: int = typer.Option(3, "--trajectories", min=1, help="adaptation trajectories of L"),
    windows: int = typer.Option(100, "--windows", min=1, help="held-out windows per vehicle (at most)"),
    seed: int = typer.Option(0, "--seed", help="seed of the trajectory and window draw"),
) -> None:
    """Each training vehicle as if the library had none of its descriptors: VertiAKD's pose MSE against
    the best retained descriptor, the top-weighted one and the vehicle's own descriptors."""
    from rich.console import Console
    from rich.table import Table

    from vertiakd.bundle import Bundle
    from vertiakd.dataset import Dataset
    from vertiakd.experiments.transfer import SHORT_HORIZON, gain, leave_one_out, plot, summarize
    from vertiakd.prior import PriorEngine

    console = Console()
    with _exit_2_on_bad_input(console):
        bundle = Bundle.open(bundle_dir)
        dataset = Dataset.load(data)
        engine = PriorEngine.from_bundle(bundle)
        with console.status("rolling out every descriptor on each vehicle's held-out windows"):
            rows = leave_one_out(engine, dataset, trajectories, windows, seed)
    same_data = _is_training_data(console, bundle, data)
    horizon = engine.models.preset.eval.horizon
    table = Table(title=f"Leave one vehicle out, bundle {bundle.version[:12]}: pose MSE over {horizon} steps")
    for column in ("vehicle", "mode", "removed", "kept", "VertiAKD", "best kept", "gain %", "top", "own"):
        table.add_column(column, justify="left" if column in ("vehicle", "removed") else "right")
    for r in rows:
        best = r["best_retained"]
        table.add_row(
            r["vehicle"],
            r["mode"],
            ",".join(map(str, r["own"])),
            f"{len(r['retained'])}/{len(r['kept'])}",
            f"{r['vertiakd']['horizon']:.4f}",
            f"{best['horizon']:.4f} (D{best['descriptor']})",
            f"{gain(r['vertiakd']['horizon'], best['horizon']):+.1f}",
            f"{r['top_weighted']['horizon']:.4f} (D{r['top_weighted']['descriptor']})",
            f"{r['own_best']['horizon']:.4f}",
        )
    console.print(table)
    summary = summarize(rows)
    for mode, v in summary.items():
        console.print(
            f"{mode}: VertiAKD beats the best retained descriptor on {v['beats_best_retained']} of "
            f"{v['vehicles']} vehicles ({v['beats_best_retained_short']} over the first {SHORT_HORIZON} "
            f"steps), the top-weighted one on {v['beats_top_weighted']}; the vehicle's own descriptors beat "
            f"every other on {v['own_beats_others']} ({v['own_beats_others_short']} over {SHORT_HORIZON})"
        )
    alternatives = Table(
        title=f"Alternatives to the SWD^-2 weighting: mean pose MSE over {horizon} steps, and on how many "
        "vehicles each beats the best retained descriptor (first 16 steps) / VertiAKD"
    )
    alternatives.add_column("alternative")
    for mode in summary:
        alternatives.add_column(mode, justify="right")
    names = list(next(iter(summary.values()))["alternatives"]) if summary else []
    alternatives.add_row(
        "VertiAKD (SWD^-2)", *(f"{v['vertiakd_mean_horizon']:.4f}" for v in summary.values())
    )
    for name in names:
        cells = []
        for v in summary.values():
            a = v["alternatives"].get(name)
            cells.append(
                "-"
                if a is None
                else f"{a['mean_horizon']:.4f}  {a['beats_best_retained']}"
                f" ({a['beats_best_retained_short']}) / {a['beats_vertiakd']} of {v['vehicles']}"
            )
        alternatives.add_row(name, *cells)
    console.print(alternatives)
    doc = {
        "bundle": bundle.version,
        "data": str(data),
        "training_data": same_data,
        "trajectories": trajectories,
        "windows": windows,
        "seed": seed,
        "horizon": horizon,
        "short_horizon": SHORT_HORIZON,
        "summary": summary,
        "rows": rows,
    }
    _write_study(console, out, "transfer", doc, lambda path: plot(rows, path))


@study_app.command("history")
def history(
    data: Path = typer.Option(..., "--data", help="a dataset (vertiakd collect's OUT)"),
    out: Path = typer.Option(Path("runs/history"), "--out", help="folder for history.json and history.png"),
    lags: int = typer.Option(2, "--lags", min=1, help="previous steps added to the features, at most"),
    horizon: int = typer.Option(64, "--horizon", min=1, help="steps of each rollout (Table I: 64)"),
    short: int = typer.Option(16, "--short", min=1, help="the first steps scored on their own"),
    seed: int = typer.Option(0, "--seed", help="seed of the split of each log's episodes"),
) -> None:
    """Held-out one-step R^2 of each increment (dx, dy, dz, droll, dpitch, dyaw) from the paper's state
    and control, then with the previous steps' speed, yaw rate and control, and the pose MSE of those
    linear models rolled out: what x_t leaves out."""
    from rich.console import Console
    from rich.table import Table

    from vertiakd.dataset import Dataset
    from vertiakd.experiments.history import COMPONENTS, history_study, plot, summarize

    console = Console()
    with _exit_2_on_bad_input(console):
        rows = history_study(Dataset.load(data).logs, lags, seed, horizon, short)
    summary = summarize(rows, seed)
    table = Table(title=f"Held-out one-step R^2, median [min, max] over {len(rows)} logs")
    table.add_column("previous steps", justify="right")
    for c in COMPONENTS:
        table.add_column(c, justify="right")
    for steps, by_component in summary["r2"].items():
        table.add_row(
            steps, *(f"{v['median']:.3f} [{v['min']:.3f}, {v['max']:.3f}]" for v in by_component.values())
        )
    console.print(table)
    rollout = summary["rollout"]
    if "horizon" in rollout:
        table = Table(title=f"Linear rollouts: pose MSE over {rollout['windows']} held-out windows, pooled")
        for column in (
            "model",
            f"{horizon} steps",
            "paired vs 0 [95%]",
            f"first {short}",
            "paired vs 0 [95%]",
        ):
            table.add_column(column, justify="left" if column == "model" else "right")

        def paired(part: str, model: str) -> str:
            d = rollout[f"{part}_paired_vs_0"].get(model)
            return f"{d['mean']:+.4f} [{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}]" if d else ""

        for model in rollout["horizon"]:
            label = model if not model.isdigit() else f"{model} previous steps"
            table.add_row(
                label,
                f"{rollout['horizon'][model]:.4f}",
                paired("horizon", model),
                f"{rollout['short'][model]:.4f}",
                paired("short", model),
            )
        console.print(table)
    doc = {"data": str(data), "lags": lags, "horizon": horizon, "short": short, "seed": seed}
    _write_study(
        console,
        out,
        "history",
        {**doc, "summary": summary, "rows": rows},
        lambda path: plot(rows, summary, path),
    )


@study_app.command("heterogeneity")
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


@study_app.command("one-step")
def one_step(
    bundle_dir: Path = typer.Option(..., "--bundle", help="the library Table I was run with"),
    data: Path = typer.Option(
        ..., "--data", help="a Table I novel-vehicle data folder (vertiakd eval prediction's OUT/novel/<id>)"
    ),
    table1: Path | None = typer.Option(
        None, "--table1", help="that Table I run's results.json: its split settings, and its rows beside ours"
    ),
    config: str | None = typer.Option(
        None, "--config", help="mass_scale,tire_friction,spring_scale (default: what the data record)"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the MLP: initialisation, batches, validation split"),
    steps: int | None = typer.Option(None, "--steps", min=1, help="most one-step Adam steps (default 8000)"),
    finetune_steps: int = typer.Option(
        0, "--finetune-steps", min=0, help="Adam steps on 16-step rollouts after the one-step phase"
    ),
    out: Path = typer.Option(..., "--out", help="folder for one_step.json and report.md"),
) -> None:
    """Does the function-encoder basis family cap the accuracy? An MLP predicting the one-step increment
    from the state (with history), the control and the terrain, trained on the vehicle's From Scratch
    trajectories and scored on Table I's held-out windows with Table I's pose MSE."""
    from dataclasses import replace

    from rich.console import Console
    from rich.progress import Progress

    from vertiakd.config import VehicleConfig
    from vertiakd.experiments.one_step import OneStepSettings, one_step_study, render_report

    console = Console()
    with _exit_2_on_bad_input(console):
        settings = replace(OneStepSettings(), seed=seed, finetune_steps=finetune_steps)
        if steps is not None:
            settings = replace(settings, steps=steps)
        vehicle = VehicleConfig.parse(config) if config is not None else None
        with Progress(console=console, transient=True) as progress:
            task = progress.add_task("one-step MLP", total=None)

            def advance(step: int, total: int, loss: float) -> None:
                progress.update(
                    task, completed=step, total=total, description=f"one-step MLP loss {loss:.4f}"
                )

            try:
                doc = one_step_study(bundle_dir, data, vehicle, None, settings, table1, advance)
            except KeyError as exc:
                raise ValueError(
                    f"{table1 or data} lacks {exc} (not a Table I run of this version?)"
                ) from exc
    mlp = doc["models"]["mlp"]
    early = doc["early_horizons"][:1]
    console.print(
        f"MLP pose MSE over {doc['horizon']} steps {mlp['errors']['pose']['mse']:.4f}"
        + "".join(f", first {h} {mlp['pose_mse_first'][str(h)]:.4f}" for h in early)
        + f" on {doc['split']['heldout_windows']} held-out windows"
    )
    if "table1" in doc:
        same = doc["table1"]["same_windows"]["same"]
        console.print(
            "the held-out windows are Table I's"
            if same
            else "[red]the held-out windows are NOT Table I's[/red]"
        )
        for row in doc["table1"]["rows"].values():
            console.print(f"  {row['label']}: {row['pose_mse']:.4f}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(render_report(doc))
    _write_study(console, out, "one_step", doc, note=f" and {out / 'report.md'}")
