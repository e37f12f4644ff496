"""The plot of executed paths against a reference path, which the demo draws for its run and Table III
for every vehicle and world."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from client.costs import ReferencePath

ExecutedPath = tuple[np.ndarray, bool, str, str | None]  # (xy (N, 2) world m, goal reached, colour, label)


def plot_executed_paths(
    reference: ReferencePath, paths: Sequence[ExecutedPath], title: str, out: Path
) -> Path:
    """The reference path (dashed) and executed paths; circle: start, star: goal reached, cross: another
    end. Written to ``out`` (PNG), which is returned."""
    fig, ax = plt.subplots(figsize=(7, 5))
    ref = reference.waypoints.numpy()
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.5, label="reference")
    for xy, ok, colour, label in paths:
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.2, alpha=0.8, label=label)
        ax.plot(*xy[0], "o", color=colour, ms=4)
        ax.plot(*xy[-1], "*" if ok else "x", color=colour, ms=9 if ok else 7)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
