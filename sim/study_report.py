"""The divergence study's Markdown report and PNG plot (:mod:`sim.study` measures the
:class:`~sim.study.DivergenceStudy` they render)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

import numpy as np

from sim.study import (
    DISTANCE_EPS,
    DISTANCE_TARGET_M,
    LINEAR_FACTOR,
    STEADY_SKIP_S,
    STEADY_TURN,
    STEADY_TURN_S,
    DivergenceStudy,
    linear_counts,
)
from sim.vehicle import SIMULATOR
from vertiakd.config import DT


def report(study: DivergenceStudy) -> str:
    """A short Markdown report: distances, linearity, contact changes and the targets."""
    horizon = f"{study.steps * DT:g} s"
    mags = [f"{m:g}" for m in study.magnitudes]
    pairs = [f"{a:g}->{b:g}" for a, b in pairwise(study.magnitudes)]
    lines = [
        "# Divergence study",
        "",
        f"Simulator `{SIMULATOR}`, vehicle {study.vehicle.label()}, {study.trials} trials, "
        f"seed {study.seed}, {study.steps} steps ({horizon}) from {study.start_speed:g} m/s. "
        "Perturbations: yaw in rad, the rest relative.",
    ]
    for w in study.worlds:
        redrawn = f", {w.redrawn} trials redrawn after leaving the map" if w.redrawn else ""
        lines += [
            "",
            f"## {w.world_id}{redrawn}",
            "",
            f"Planar distance at {horizon}, median / max (m):",
            "",
        ]
        lines += [_row(["kind", *mags]), _row(["---"] * (len(mags) + 1))]
        for k, kind in enumerate(study.kinds):
            cells = [f"{np.median(w.end[k, j]):.2e} / {w.end[k, j].max():.2e}" for j in range(len(mags))]
            lines.append(_row([kind, *cells]))
        if pairs:
            counts = linear_counts(w.end, study.magnitudes)
            lines += [
                "",
                f"Trials whose distance grows by the magnitude ratio within x{LINEAR_FACTOR:g}:",
                "",
            ]
            lines += [_row(["kind", *pairs]), _row(["---"] * (len(pairs) + 1))]
            for k, kind in enumerate(study.kinds):
                lines.append(_row([kind, *(f"{c}/{study.trials}" for c in counts[k])]))
        lines += [
            "",
            f"Contact-set changes per 1000 physics steps: {w.exploration_contacts.mean():.1f} under the "
            f"exploration (nominal arm, mean of trials), {w.steady_turn_contacts:.1f} in the steady turn "
            f"(u = {list(STEADY_TURN)} from rest, after the first {STEADY_SKIP_S:g} s "
            f"of {STEADY_TURN_S:g} s).",
        ]
    lines += ["", "## Targets", "", _row(["world", "target", "measured", "threshold", "result"])]
    lines.append(_row(["---"] * 5))
    for t in study.targets:
        lines.append(
            _row(
                [
                    t["world"],
                    t["target"],
                    _value(t["measured"]),
                    f"{t['op']} {_value(t['threshold'])}",
                    "PASS" if t["pass"] else "FAIL",
                ]
            )
        )
    return "\n".join(lines) + "\n"


def plot(study: DivergenceStudy, path: str | Path) -> None:
    """PNG, one column per world: the median end-point distance against the magnitude per kind
    (log-log, with a 10x-per-decade reference), and below it the median distance over time at the
    largest magnitude."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(study.worlds)
    fig, axes = plt.subplots(2, n, figsize=(4.5 * n, 7), squeeze=False)
    mags = np.array(study.magnitudes)
    t = np.arange(study.steps + 1) * DT
    for col, w in enumerate(study.worlds):
        top, bottom = axes[0, col], axes[1, col]
        medians = np.median(w.end, axis=2)  # (K, M)
        for k, kind in enumerate(study.kinds):
            top.loglog(mags, np.where(medians[k] > 0, medians[k], np.nan), "o-", label=kind)
            curve = np.median(w.curves[k, -1], axis=0)
            bottom.semilogy(t, np.where(curve > 0, curve, np.nan), label=kind)
        positive = medians[:, 0][medians[:, 0] > 0]
        if positive.size:  # through the kinds' geometric mean at the smallest magnitude
            top.loglog(
                mags,
                np.exp(np.log(positive).mean()) * mags / mags[0],
                "k--",
                lw=0.8,
                label="10x / decade",
            )
        if w.difficulty in DISTANCE_TARGET_M and math.isclose(mags[-1], DISTANCE_EPS):
            bottom.axhline(DISTANCE_TARGET_M[w.difficulty], color="0.5", lw=0.8, ls=":", label="target")
        top.set_title(w.world_id)
        top.set_xlabel("perturbation (rad for yaw, relative otherwise)")
        top.set_ylabel(f"median distance at {study.steps * DT:g} s (m)")
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel(f"median distance at {mags[-1]:g} (m)")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _value(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:.3g}"
