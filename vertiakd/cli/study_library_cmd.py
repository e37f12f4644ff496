"""``vertiakd study identification`` (descriptor identification on the training fleet,
:mod:`vertiakd.experiments.identification`), ``vertiakd study transfer`` (leave one training vehicle
out of the library, :mod:`vertiakd.experiments.transfer`) and ``vertiakd study probe`` (does the
embedding carry the vehicle, :mod:`vertiakd.experiments.probe`): the studies of a trained library's
embeddings, descriptors and weights."""

from __future__ import annotations

from pathlib import Path

import typer

from vertiakd.cli.study_cmd import _exit_2_on_bad_input, _is_training_data, _write_study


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


def probe(
    bundle_dir: Path = typer.Option(Path("bundles/quick"), "--bundle", help="the library to study"),
    data: Path = typer.Option(..., "--data", help="a dataset of one log per vehicle and world"),
    vehicle: list[str] = typer.Option([], "--vehicle", help="a vehicle id to keep; repeat (default: all)"),
    out: Path = typer.Option(Path("runs/probe"), "--out", help="folder for probe.json, .png, report.md"),
    seed: int = typer.Option(0, "--seed", help="seed of the probes"),
) -> None:
    """Does the library's embedding carry the vehicle? A linear probe names the vehicle of each window,
    trained on the other worlds, from the embedding z^u and from the window's own statistics."""
    from rich.console import Console

    from vertiakd.bundle import Bundle
    from vertiakd.dataset import Dataset
    from vertiakd.experiments.probe import plot, probe_study, report
    from vertiakd.prior import PriorEngine

    console = Console()
    with _exit_2_on_bad_input(console):
        bundle = Bundle.open(bundle_dir)
        doc = probe_study(PriorEngine.from_bundle(bundle), Dataset.load(data).logs, vehicle, seed)
    doc |= {"data": str(data), "training_data": _is_training_data(console, bundle, data)}
    mean = doc["mean_accuracy"]
    console.print(
        f"vehicle identified in an unseen world: embedding {mean['embedding']:.3f}, window statistics "
        f"{mean['window']:.3f}, chance {doc['mean_chance']:.3f} (mean over {len(doc['worlds'])} worlds)"
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(report(doc))
    _write_study(console, out, "probe", doc, lambda path: plot(doc, path), f" and {out / 'report.md'}")
