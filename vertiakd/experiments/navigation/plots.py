"""The plots of a Table III run: each vehicle's executed paths per world, and the one-step study's binned
errors."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from client.costs import ReferencePath
from vertiakd.experiments.common import NovelVehicle
from vertiakd.experiments.navigation.settings import ROLES
from vertiakd.experiments.navigation.study import SERIES
from vertiakd.experiments.navigation.world import WorldRun
from vertiakd.experiments.path_plot import ExecutedPath, plot_executed_paths

_COLOURS = {"adapted": "tab:blue", "fixed": "tab:orange"}
_CAUTIOUS_COLOURS = ("tab:green", "tab:purple", "tab:red", "tab:brown")


def plot_paths(run: WorldRun, path: ReferencePath, vehicle_id: str, vehicle: NovelVehicle, out: Path) -> None:
    """The reference path and the executed paths of every mode of one vehicle and world."""
    spare = itertools.cycle(_CAUTIOUS_COLOURS)
    colours = {mode: _COLOURS.get(mode) or next(spare) for mode in run.paths}
    paths: list[ExecutedPath] = [
        (xy, ok, colours[mode], mode if j == 0 else None)
        for mode in run.paths
        for j, (xy, ok) in enumerate(zip(run.paths[mode], run.outcomes[mode], strict=True))
    ]
    record = run.record
    title = f"{vehicle.label()} ({vehicle_id}) in {record['world_id']} ({record['role']})"
    plot_executed_paths(path, paths, title, out)


def plot_study(runs: Sequence[tuple[str, NovelVehicle, dict[str, WorldRun]]], out: Path) -> None:
    """Binned one-step position error over run time: fixed prior, RLS alpha and hindsight ridge alpha;
    one panel per vehicle (rows) and world (columns)."""
    fig, axes = plt.subplots(len(runs), len(ROLES), figsize=(5 * len(ROLES), 3.6 * len(runs)), squeeze=False)
    styles = {"fixed": ("tab:orange", "-"), "adapted": ("tab:blue", "-"), "hindsight": ("k", ":")}
    for row, (vid, config, by_role) in zip(axes, runs, strict=True):
        for ax, role in zip(row, ROLES, strict=True):
            study = by_role[role].record.get("study", {})
            bins = study.get("bins", [])
            centres = [(b["t0_s"] + b["t1_s"]) / 2 for b in bins]
            for name, (colour, style) in styles.items():
                values = [np.nan if b[f"{name}_m"] is None else b[f"{name}_m"] for b in bins]
                ax.plot(centres, values, style, color=colour, marker="o", ms=3, label=SERIES[name])
            ax.set_title(f"{config.label()} ({vid}) in {by_role[role].record['world_id']}", fontsize=9)
            ax.set_xlabel("run time (s)")
            ax.set_ylabel("one-step position error (m)")
            ax.set_ylim(bottom=0)
        row[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
