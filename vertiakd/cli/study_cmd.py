"""``vertiakd study divergence`` (trajectory divergence under the same commands, :mod:`sim.study`),
``vertiakd study identification`` (descriptor identification on the training fleet,
:mod:`vertiakd.experiments.identification`), ``vertiakd study transfer`` (leave one training vehicle
out of the library, :mod:`vertiakd.experiments.transfer`) and ``vertiakd study history`` (what the
paper's state leaves out of a one-step increment, :mod:`vertiakd.experiments.history`)."""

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
    world: str = typer.Option("3:high", "--world", help="SEED:DIFFICULTY, e.g. 3:high"),
    out: Path = typer.Option(Path("runs/study"), "--out", help="folder for divergence.json and .png"),
    trials: int = typer.Option(6, "--trials", min=1, help="command sequences and start headings"),
    seed: int = typer.Option(0, "--seed", help="seed of the command sequences"),
    preset_name: str = typer.Option("quick", "--preset", help="quick or paper"),
) -> None:
    """Distance (m) and Table I's pose MSE between trajectories at 1, 2, 4 and 6.4 s: a 1 um start offset
    and a 0.1% mass change against mass, tyre friction, springs and surface class; then roll, pitch and
    suspension statistics per arm."""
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

    redrawn = f"; {result.redrawn} trials redrawn after leaving the map" if result.redrawn else ""
    _write_study(console, out, "divergence", summary, lambda path: plot(result, path), redrawn)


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
