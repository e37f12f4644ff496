"""The heterogeneity study's report and plots (:mod:`vertiakd.experiments.heterogeneity` computes the
document they render): report.md with the ratio matrix, the targets and what the nearest-vehicle target
measures over every pair, and heterogeneity.png with the heat maps and the pairs' scatter; the platform
study's report.md and platforms.png likewise."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

from vertiakd.config import CONFIG_FIELDS


def vehicle_label(vehicle: dict[str, Any]) -> str:
    """``"[m, f, s] role"`` of an entry of ``doc["vehicles"]``."""
    return f"{vehicle['config']} {vehicle['role']}"


def report(doc: dict[str, Any]) -> str:
    """report.md: the setting, the 16-step ratio matrix, the own models' errors and the targets."""
    names = [vehicle_label(v) for v in doc["vehicles"]]
    steps = str(doc["horizon"])
    lines = [
        "# Vehicle heterogeneity: is a model of vehicle A worse on B's data than B's own?",
        "",
        f"{doc['simulator']}; worlds {', '.join(doc['worlds'])}; {doc['minutes']:g} simulated minute(s) per "
        f"vehicle and world in episodes of at most {doc['episode_seconds']:g} s, the same commands for "
        f"every vehicle (seed {doc['seed']}). One ridge model per vehicle on degree-{doc['degree']} "
        f"features of x_t, u_t, {doc['lags']} previous step(s) and the terrain under the vehicle, fitted "
        "on half of the episodes and scored on the other half of every vehicle's. Took "
        f"{doc['wall_s']['total']:.0f} s (collection {doc['wall_s']['collect']:.0f} s).",
        "",
        *_ratio_table(steps, names, doc["ratio"][steps]),
        f"Own models' mean error (m), 1 step / {steps} steps: "
        + "; ".join(
            f"{v['config']} {e1[n]:.3f} / {e16[n]:.3f}"
            for n, (v, e1, e16) in enumerate(
                zip(doc["vehicles"], doc["error_m"]["1"], doc["error_m"][steps], strict=True)
            )
        ),
        "",
        f"## Targets ({steps} steps; the 0.1% heavier twin is the noise floor)",
        "",
        "Separation: the mean absolute yaw-rate difference (rad/s) from the novel vehicle under the same "
        f"commands over the first {doc['separation']['steps']} steps of every episode, without a model.",
        "",
        "| novel vehicle | nearest training vehicle (distance) | nearest's ratio | twin's ratio | "
        "separation nearest / twin |",
        "|---|---|---|---|---|",
    ]
    for t in doc["targets"]:
        cells = [
            f"{t[k]['value']:.2f} ({t[k]['target']}) **{'PASS' if t[k]['pass'] else 'FAIL'}**"
            for k in ("nearest_ratio", "twin_ratio")
        ]
        nearest, apart = t["nearest"], t["separation"]
        lines.append(
            f"| {t['config']} | {nearest['config']} ({nearest['normalized_distance']:.2f}) | "
            + " | ".join(cells)
            + f" | {apart['nearest']['yaw_rate']:.4f} / {apart['twin']['yaw_rate']:.4f} |"
        )
    lines += ["", f"All targets: **{'PASS' if doc['all_pass'] else 'FAIL'}**", ""]
    return "\n".join(lines + _pairs_report(doc["pairs"], steps))


def _rho(value: float | None) -> str:
    return "undefined (constant)" if value is None else f"{value:+.2f}"


def _pairs_report(summary: dict[str, Any], steps: str) -> list[str]:
    """The report's section on :func:`pairs`."""
    if summary["spearman"] is None:
        return []
    target = summary["target"]
    rows = summary["rows"]
    resolved = summary["resolved_from"]
    lines = [
        f"## What the target measures: every pair of vehicles ({len(rows)} ordered pairs, no twins)",
        "",
        f"Spearman's rho of the {steps}-step ratio with the normalised configuration distance: "
        f"{_rho(summary['spearman']['distance'])}; with the yaw-rate separation: "
        f"{_rho(summary['spearman']['yaw_rate'])}. "
        + (
            f"Every pair whose trajectories part by at least {resolved:.3f} rad/s reaches {target}."
            if resolved is not None
            else f"Even the most separated pair stays below {target}."
        ),
        "",
        f"| yaw-rate separation (rad/s) | pairs | median ratio | share >= {target} |",
        "|---|---|---|---|",
        *(
            f"| {lo:g} - {hi:g} | {b['pairs']} | {b['median_ratio']:.2f} | {b['reaching_target']:.2f} |"
            for b in summary["bins"]
            for lo, hi in [b["yaw_rate"]]
        ),
        "",
        f"| entry that differs most | pairs | median distance | median separation (rad/s) | median ratio | "
        f"share >= {target} |",
        "|---|---|---|---|---|---|",
    ]
    for entry in CONFIG_FIELDS:
        group = [row for row in rows if row["entry"] == entry]
        if group:
            ratio = np.array([row["ratio"] for row in group])
            lines.append(
                f"| {entry} | {len(group)} | {np.median([row['distance'] for row in group]):.2f} | "
                f"{np.nanmedian([row['yaw_rate'] for row in group]):.3f} | {np.median(ratio):.2f} | "
                f"{np.mean(ratio >= target):.2f} |"
            )
    return [*lines, ""]


def plot(doc: dict[str, Any], path: Path) -> None:
    """Heat maps of the 1-step and 16-step ratio matrices, on a log scale centred on 1, annotated; below
    them every pair's 16-step ratio against its yaw-rate separation (:func:`pairs`)."""
    names = [vehicle_label(v) for v in doc["vehicles"]]
    n = len(names)
    fig, grid = plt.subplot_mosaic(
        [list(doc["ratio"]), ["pairs"] * len(doc["ratio"])],
        figsize=(1.4 * n + 6.0, 0.6 * n + 7.0),
        height_ratios=(0.6 * n + 3.0, 4.0),
        layout="constrained",
    )
    _plot_pairs(grid["pairs"], doc["pairs"])
    _ratio_maps(fig, [grid[k] for k in doc["ratio"]], doc["ratio"], names)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def platform_report(doc: dict[str, Any]) -> str:
    """report.md of :func:`vertiakd.experiments.heterogeneity.platform_study`: the setting, the 1-step and
    16-step ratio matrices, the own models' errors, the smallest other model's ratio per platform and
    the yaw-rate separations of the platforms that drove the same commands."""
    names = doc["platforms"]
    steps = str(doc["horizon"])
    verdict = "every platform's own model is the best on its data" if doc["all_own_best"] else "not all"
    lines = [
        "# Platform heterogeneity: is a model of platform A worse on B's data than B's own?",
        "",
        f"{doc['simulator']}; platforms {', '.join(names)}, each at the configuration "
        f"{doc['configuration']}; worlds {', '.join(doc['worlds'])}; {doc['minutes']:g} simulated minute(s) "
        f"per platform and world in episodes of at most {doc['episode_seconds']:g} s, each platform under "
        f"its exploration (seed {doc['seed']}). One ridge model per platform on features of x_t, u_t, "
        f"{doc['lags']} previous step(s) and the terrain under the vehicle, fitted on half of the episodes "
        f"and scored on the other half of every platform's. Took {doc['wall_s']['total']:.0f} s "
        f"(collection {doc['wall_s']['collect']:.0f} s).",
        "",
    ]
    for k, matrix in doc["ratio"].items():
        lines += _ratio_table(k, names, matrix)
    own = zip(names, doc["error_m"]["1"], doc["error_m"][steps], strict=True)
    lines += [
        f"Own models' mean error (m), 1 step / {steps} steps: "
        + "; ".join(f"{name} {e1[i]:.4f} / {e16[i]:.3f}" for i, (name, e1, e16) in enumerate(own)),
        "",
        f"Smallest other platform's model's {steps}-step ratio on each platform's data (above 1: its own "
        "model is the best): " + ", ".join(f"{k} {v:.2f}" for k, v in doc["own_best"].items()) + ".",
        f"**{verdict}**.",
        "",
        "Yaw-rate separation (rad/s) of the platforms under the same commands, without a model (— where "
        "no episode's commands agree, as between a skid-steered platform and the cars):",
        "",
        *_matrix("", names, doc["separation"]["yaw_rate"], lambda v: "—" if v is None else f"{v:.3f}"),
        "",
    ]
    return "\n".join(lines)


def _ratio_table(steps: str, names: list[str], ratio: list[list[float]]) -> list[str]:
    """A section of report.md: the ``steps``-step ratio matrix, model (row) on data (column)."""
    heading = f"## {steps}-step planar position error: model (row) on the data of (column), over the column's"
    return [heading + " own model", "", *_matrix("model \\ data", names, ratio, lambda r: f"{r:.2f}"), ""]


def _matrix(corner: str, names: list[str], rows: list[list[Any]], cell: Callable[[Any], str]) -> list[str]:
    """A Markdown table of the square matrix ``rows`` over ``names``, each entry written by ``cell``."""
    return [
        f"| {corner} | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
        *(f"| {name} | " + " | ".join(map(cell, row)) + " |" for name, row in zip(names, rows, strict=True)),
    ]


def platform_plot(doc: dict[str, Any], path: Path) -> None:
    """The platform study's 1-step and 16-step ratio matrices as :func:`plot` draws the vehicles'."""
    n = len(doc["platforms"])
    fig, axes = plt.subplots(
        1, len(doc["ratio"]), figsize=(1.2 * n * len(doc["ratio"]) + 2.0, 0.7 * n + 2.5), layout="constrained"
    )
    _ratio_maps(fig, list(np.atleast_1d(axes)), doc["ratio"], doc["platforms"])
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _ratio_maps(fig: Any, axes: list[Any], ratio: dict[str, list[list[float]]], names: list[str]) -> None:
    """One annotated heat map per horizon of ``ratio`` (model row, data column) on ``axes``, on a shared
    log scale symmetric about 1, with one colour bar."""
    matrices = {k: np.array(r) for k, r in ratio.items()}
    every = np.concatenate([m.ravel() for m in matrices.values()])
    bound = max(float(every.max()), 1 / float(every.min()), 1.1)  # symmetric about 1 on the log scale
    norm = LogNorm(vmin=1 / bound, vmax=bound)
    n = len(names)
    for ax, (steps, m) in zip(axes, matrices.items(), strict=True):
        image = ax.imshow(m, cmap="RdBu_r", norm=norm)
        for i in range(n):
            for j in range(n):
                dark = abs(np.log(m[i, j])) > 0.6 * np.log(bound)  # white on the saturated colours
                ax.text(
                    j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7, color="w" if dark else "k"
                )
        ax.set_xticks(range(n), names, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(n), names, fontsize=7)
        ax.set_xlabel("data of")
        ax.set_ylabel("model of")
        ax.set_title(f"after {steps} step{'s' if steps != '1' else ''}", fontsize=10)
    ticks = np.geomspace(1 / bound, bound, 5).tolist()
    bar = fig.colorbar(image, ax=axes, shrink=0.8, label="planar position error / the data's own model's")
    bar.minorticks_off()
    bar.set_ticks(ticks, labels=[f"{t:.2f}" for t in ticks])


def _plot_pairs(ax: Any, summary: dict[str, Any]) -> None:
    """Every pair's ratio against its separation, one colour per configuration entry that differs most."""
    for entry in CONFIG_FIELDS:
        group = [row for row in summary["rows"] if row["entry"] == entry]
        if group:
            ax.scatter([row["yaw_rate"] for row in group], [row["ratio"] for row in group], s=14, label=entry)
    ax.axhline(summary["target"], color="k", lw=0.8, ls="--", label=f"target {summary['target']}")
    ax.set_xscale("log")
    ax.set_xlabel("yaw-rate separation under the same commands (rad/s, no model)")
    ax.set_ylabel("16-step error / the data's own model's")
    ax.set_title("every pair of vehicles (no twins), coloured by the entry that differs most", fontsize=10)
    ax.legend(fontsize=8)
