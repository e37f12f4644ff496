"""The PNG plots of a Table I run: error against horizon, predicted and true paths, and the novel
vehicles' embeddings among the training ones."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from vertiakd.experiments.common import MODES
from vertiakd.experiments.prediction.score import VehicleRun
from vertiakd.experiments.prediction.settings import model_key
from vertiakd.prior import PriorEngine


def _curve_keys(run: VehicleRun) -> list[str]:
    modes = list(run.record["acceptance"])  # both, or "u" alone without a configuration
    retained = run.record["priors"][f"trajectories/{modes[0]}"]["retained"]
    return [
        *(model_key("vertiakd", mode, "trajectories") for mode in modes),
        *(model_key(f"descriptor{k}") for k in retained),
        "scratch",
        "zero_motion",
    ]


def plot_error_vs_horizon(runs: Sequence[VehicleRun], path: Path) -> None:
    """Pose MSE per horizon step (log scale), one panel per vehicle."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4), squeeze=False)
    for ax, run in zip(axes[0], runs, strict=True):
        steps = np.arange(1, len(run.step_curves["scratch"]) + 1)
        for key in _curve_keys(run):
            style = {"scratch": "k-", "zero_motion": ":"}.get(key, "--" if key.startswith("desc") else "-")
            ax.plot(steps, run.step_curves[key], style, label=run.record["models"][key]["label"], lw=1.4)
        ax.set_yscale("log")
        ax.set_xlabel("horizon step")
        ax.set_ylabel("pose MSE (m², rad²)")
        ax.set_title(run.record["label"])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_paths(runs: Sequence[VehicleRun], path: Path) -> None:
    """Predicted vs true planar paths of a few held-out windows, in each window's start frame."""
    cols = max(len(r.paths["truth"]) for r in runs)
    fig, axes = plt.subplots(len(runs), cols, figsize=(3.6 * cols, 3.4 * len(runs)), squeeze=False)
    for row, run in zip(axes, runs, strict=True):
        for j, ax in enumerate(row):
            if j >= len(run.paths["truth"]):
                ax.axis("off")
                continue
            for key, xy in run.paths.items():
                label = "truth" if key == "truth" else run.record["models"][key]["label"]
                ax.plot(xy[j, :, 0], xy[j, :, 1], "k-" if key == "truth" else "-", label=label, lw=1.3)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{run.record['label']} window {j}", fontsize=8)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        row[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_latent(engine: PriorEngine, runs: Sequence[VehicleRun], path: Path) -> None:
    """PCA (first two components) of the training embeddings coloured by descriptor, with each novel
    vehicle's embeddings (adaptation minute: crosses, adaptation trajectories: stars); conditional and
    unconditional spaces (a row per space some vehicle has: a platform without a configuration has
    only the unconditional one)."""
    arrays = engine.models.descriptors.arrays
    labels = arrays["labels"]
    rows = [mode for mode in MODES if any(f"trajectories_{mode}" in run.latent for run in runs)]
    fig, axes = plt.subplots(len(rows), len(runs), figsize=(4.5 * len(runs), 4 * len(rows)), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for col, run in enumerate(runs):
        drawn = [mode for mode in rows if f"trajectories_{mode}" in run.latent]
        for row, mode in enumerate(rows):
            ax = axes[row][col]
            if mode not in drawn:
                ax.set_axis_off()
                continue
            coords = arrays[f"coords_{mode}"]
            for k in range(engine.models.descriptors.k):
                member = coords[labels == k]
                ax.scatter(member[:, 0], member[:, 1], s=4, alpha=0.35, color=cmap(k % 10), label=f"D{k}")
            minute, traj = run.latent[f"minute_{mode}"], run.latent[f"trajectories_{mode}"]
            ax.scatter(minute[:, 0], minute[:, 1], marker="x", color="k", s=18, label="new: minute")
            ax.scatter(traj[:, 0], traj[:, 1], marker="*", color="red", s=90, label="new: trajectories")
            ax.set_title(f"{run.record['label']} ({MODES[mode]})", fontsize=9)
            ax.set_xlabel("PC 1")
            ax.set_ylabel("PC 2")
        axes[rows.index(drawn[0])][col].legend(fontsize=6, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
