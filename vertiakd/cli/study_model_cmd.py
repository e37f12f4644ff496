"""``vertiakd study history`` (what the paper's state leaves out of a one-step increment,
:mod:`vertiakd.experiments.history`) and ``vertiakd study one-step`` (does the function-encoder basis
family cap the accuracy, :mod:`vertiakd.experiments.one_step`): the studies of the dynamics model's
limits."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli.study_cmd import _exit_2_on_bad_input, _write_study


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
