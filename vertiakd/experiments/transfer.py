"""Would VertiAKD beat its best descriptor for a vehicle the library has no descriptor of? A
leave-one-vehicle-out study on the training fleet, which leaves Table I's novel vehicles untouched.

Each training vehicle in turn plays the new one: its own descriptors (those where it holds most of the
windows, :func:`vertiakd.experiments.identification.descriptor_owners`) are removed from the library,
and the paper's Secs. III-C and III-D run on the rest: SWD of the embeddings of a few of its
trajectories to every remaining descriptor, ``w_k ~ SWD^-2`` normalised over them, the 0.9 rule and
``alpha_prior``. Every remaining descriptor's alpha*_k, VertiAKD's prior and the vehicle's own
descriptors' alphas (what the library would transfer had it kept them) then roll out the evaluation
horizon on windows of the vehicle's logs that the adaptation trajectories do not touch.

The fleet basis was trained on these vehicles' data, so every model here is helped alike; the question is
only whether the weighted combination beats the best single retained descriptor, as Table I asks. Two
kinds of alternative answer why it does or does not: the weighting (no weighting at all: the mean of the
remaining descriptors' alphas; sharper weights ``SWD^-p`` for p in :data:`SHARPER_POWERS`), and whether
any mixture could win (the mean alpha of the n descriptors that roll out best on these very windows,
n in :data:`HINDSIGHT_MIXES`: chosen in hindsight, an optimistic bound no weighting can reach). Two
more ask what the adaptation data alone would give: Eqn. 2 on the adaptation trajectories' transitions
(the one-step least squares that online refinement tends to), and Algorithm 1 (RLS, the preset's
``rls``) run over those transitions from VertiAKD's prior, as the vehicle client refines it. A last one
asks what a latent whose distances followed the vehicles' configurations would give: the same weights,
0.9 rule and prior with each descriptor's SWD replaced by its configuration distance
(:func:`config_distances`), which no served prior can know for a descriptor of mixed vehicles.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from vertiakd.config import RLSConfig, VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.descriptors import retain_top, swd_weights
from vertiakd.experiments.common import MODES, OneStep, trajectory_logs
from vertiakd.experiments.identification import descriptor_owners
from vertiakd.fe_training import TrajectorySegments, prediction_errors
from vertiakd.function_encoder import TerrainConditionedBasis, alpha_prior, ridge_coefficients
from vertiakd.logs import Log
from vertiakd.prior import PriorEngine
from vertiakd.rls import RLS
from vertiakd.training_data import MapTerrain, Rows, log_features

SHORT_HORIZON = 16  # steps: the function encoder's training rollout, where the simulator is still predictable
SHARPER_POWERS = (4.0, 8.0)  # SWD^-p weights tried beside the paper's p = 2
HINDSIGHT_MIXES = (2, 3, 4)  # mixtures of the n descriptors best on the held-out windows


@dataclass(frozen=True)
class LeaveOutPrior:
    """A prior computed from a library without some descriptors."""

    kept: np.ndarray  # (K',) descriptor ids left in the library
    swd: np.ndarray  # (K',) SWD to each kept descriptor
    weights: np.ndarray  # (K',) SWD^-2 weights (SWD^-p when reweighted) normalised over the kept descriptors
    retained: np.ndarray  # (R,) descriptor ids retained by the 0.9 rule, best first
    alpha: torch.Tensor  # (K_b,) float64 alpha_prior over the retained descriptors


def prior_without(
    engine: PriorEngine, logs: Sequence[Log], config: VehicleConfig | None, removed: Collection[int]
) -> LeaveOutPrior:
    """The served prior's steps (conditional embeddings with ``config``, unconditional without) on the
    library less the descriptors ``removed``."""
    descriptors = engine.models.descriptors
    gone = set(removed)
    kept = np.array([k for k in range(descriptors.k) if k not in gone], dtype=np.int64)
    if not len(kept):
        raise ValueError(f"removing descriptors {sorted(removed)} leaves none of the {descriptors.k}")
    match = descriptors.match(engine.embed(logs, config), config is not None)
    return _weighted(engine, kept, match.swd[kept], 2.0)


def reweighted(engine: PriorEngine, prior: LeaveOutPrior, power: float) -> LeaveOutPrior:
    """``prior``'s distances weighted ``SWD^-power`` instead of the paper's ``SWD^-2``."""
    return _weighted(engine, prior.kept, prior.swd, power)


def _weighted(engine: PriorEngine, kept: np.ndarray, distance: np.ndarray, power: float) -> LeaveOutPrior:
    """Weights ``distance^-power`` over the ``kept`` descriptors (K',) at distances (K',) (the SWD but
    for :func:`config_distances`), the 0.9 rule and alpha_prior."""
    weights = swd_weights(distance, power)
    local = retain_top(weights, engine.models.descriptors.retain_weight)
    alpha = alpha_prior(torch.from_numpy(weights[local]), engine.models.alphas[kept[local]].double())
    return LeaveOutPrior(kept, distance, weights, kept[local], alpha)


def config_distances(
    composition: Sequence[dict[str, Any]], configs: dict[str, VehicleConfig], vehicle: VehicleConfig
) -> np.ndarray:
    """Each descriptor's configuration distance to ``vehicle`` (K,): the Euclidean distance between
    normalised configurations, averaged over the descriptor's windows (``composition``,
    :meth:`vertiakd.descriptors.Descriptors.composition`, vehicles by name in ``configs``)."""
    out = []
    for entry in composition:
        counts = entry["vehicles"]
        if missing := sorted(set(counts) - set(configs)):
            raise ValueError(
                f"descriptor {entry['descriptor']} holds vehicles {missing} of unknown configuration"
            )
        total = sum(counts.values())
        out.append(sum(n * vehicle.distance(configs[v]) for v, n in counts.items()) / total)
    return np.asarray(out)


def _vehicle_starts(logs: Sequence[Log], vehicle: str, length: int) -> np.ndarray:
    """Global row starts (in the concatenation of ``logs``) of the non-overlapping windows of ``length``
    inside the episodes of ``vehicle``'s logs."""
    offsets = np.cumsum([0, *(len(log) for log in logs)])
    starts = [
        log.window_starts(length, length) + offsets[i]
        for i, log in enumerate(logs)
        if str(log.meta.vehicle_id) == vehicle
    ]
    return np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)


def _refined(alpha: torch.Tensor, one_step: OneStep, cfg: RLSConfig) -> np.ndarray:
    """Algorithm 1 from ``alpha`` (K_b,) over the transitions of ``one_step`` in order -> alpha (K_b,)."""
    rls = RLS.from_config(alpha, cfg)
    for G_row, y in zip(one_step.G.double(), one_step.y.double(), strict=True):
        rls.observe(G_row, y)
    return rls.alpha


def _pose_mse(
    basis: TerrainConditionedBasis,
    alpha: torch.Tensor,
    windows: TrajectorySegments,
    terrain_fn: MapTerrain,
    horizon: int,
) -> tuple[float, float]:
    """Pose MSE (Table I's) of ``alpha`` (K_b,) over the horizon and over its first SHORT_HORIZON steps."""
    sq = prediction_errors(basis, alpha, windows, terrain_fn, horizon).pose_sq
    return float(sq.mean()), float(sq[:, :SHORT_HORIZON].mean())


def leave_one_out(
    engine: PriorEngine,
    dataset: Dataset,
    trajectories: int = 3,
    windows: int = 100,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per training vehicle of ``dataset`` and mode (config given / not): pose MSE over the
    horizon and its first 16 steps of VertiAKD without the vehicle's own descriptors, of every remaining
    descriptor and of the own ones, on up to ``windows`` held-out windows, with the prior's weights."""
    models = engine.models
    cfg = models.preset
    length, horizon = cfg.encoder.window, cfg.eval.horizon
    if horizon > length:
        raise ValueError(f"the evaluation horizon {horizon} is longer than a window of L={length}")
    logs = dataset.logs
    owners = descriptor_owners(models.descriptors.composition())
    fleet = sorted(set(owners.values()) & {str(log.meta.vehicle_id) for log in logs})
    if not fleet:
        raise ValueError("none of the dataset's vehicles owns a descriptor of this library")
    rows = Rows.build(logs, log_features(models.terrain, logs), models.basis.history)
    terrain_fn = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    configs = {str(log.meta.vehicle_id): log.meta.vehicle_config for log in logs if log.meta.vehicle_config}
    composition = models.descriptors.composition()
    rng = np.random.default_rng(seed)
    out = []
    for vehicle in fleet:
        own = sorted(k for k, v in owners.items() if v == vehicle)
        if len(own) == models.descriptors.k:
            continue  # it owns the whole library: nothing is left to transfer from
        starts = rng.permutation(_vehicle_starts(logs, vehicle, length))
        if len(starts) < trajectories + 1:
            raise ValueError(f"{vehicle} has {len(starts)} windows of {length}; need {trajectories + 1}")
        adaptation = trajectory_logs(logs, np.sort(starts[:trajectories]), length)
        one_step = OneStep.of(models.basis, rows.segments(np.sort(starts[:trajectories]), length))
        held_out = rows.segments(np.sort(starts[trajectories : trajectories + windows]), horizon)
        config = next(log.meta.vehicle_config for log in logs if str(log.meta.vehicle_id) == vehicle)
        if config is None:
            raise ValueError(f"{vehicle}'s logs carry no vehicle configuration")

        def score(alpha: torch.Tensor, windows: TrajectorySegments = held_out) -> tuple[float, float]:
            return _pose_mse(models.basis, alpha, windows, terrain_fn, horizon)

        descriptor_mse = {k: score(models.alphas[k]) for k in range(models.descriptors.k)}
        kept = [k for k in range(models.descriptors.k) if k not in own]
        by_hindsight = sorted(kept, key=lambda k: descriptor_mse[k][0])
        by_config = config_distances(composition, configs, config)[kept]
        mode_free = {
            "uniform": score(models.alphas[kept].double().mean(0)),
            "config^-2": score(_weighted(engine, np.asarray(kept), by_config, 2.0).alpha),
            "eqn2_adaptation": score(
                ridge_coefficients(
                    one_step.G.reshape(-1, models.basis.n_basis).double(),
                    one_step.y.reshape(-1).double(),
                    cfg.function_encoder.ridge_lambda,
                )
            ),
            **{
                f"hindsight_best{n}": score(models.alphas[by_hindsight[:n]].double().mean(0))
                for n in HINDSIGHT_MIXES
                if n <= len(kept)
            },
        }
        for mode in MODES:
            given = config if mode == "c" else None
            prior = prior_without(engine, adaptation, given, own)
            vertiakd = score(prior.alpha)
            per_mode = {f"swd^-{p:g}": score(reweighted(engine, prior, p).alpha) for p in SHARPER_POWERS}
            per_mode["rls"] = score(torch.from_numpy(_refined(prior.alpha, one_step, cfg.rls)))
            retained = [int(k) for k in prior.retained]
            best = min(retained, key=lambda k: descriptor_mse[k][0])
            best_short = min(retained, key=lambda k: descriptor_mse[k][1])
            top = retained[0]
            out.append(
                {
                    "vehicle": vehicle,
                    "mode": mode,
                    "own": own,
                    "heldout_windows": len(held_out),
                    "kept": prior.kept.tolist(),
                    "swd": prior.swd.tolist(),
                    "weights": prior.weights.tolist(),
                    "retained": retained,
                    "alpha_prior": prior.alpha.tolist(),
                    "vertiakd": {"horizon": vertiakd[0], "short": vertiakd[1]},
                    "top_weighted": {"descriptor": top, "horizon": descriptor_mse[top][0]},
                    "best_retained": {"descriptor": best, "horizon": descriptor_mse[best][0]},
                    "best_retained_short": {"descriptor": best_short, "short": descriptor_mse[best_short][1]},
                    "own_best": {
                        "horizon": min(descriptor_mse[k][0] for k in own),
                        "short": min(descriptor_mse[k][1] for k in own),
                    },
                    # The best descriptor the vehicle does not own, retained or not: the own descriptors'
                    # rival had the library kept them.
                    "best_other": {
                        "horizon": min(descriptor_mse[int(k)][0] for k in prior.kept),
                        "short": min(descriptor_mse[int(k)][1] for k in prior.kept),
                    },
                    "descriptors": {
                        str(k): {"horizon": h, "short": s} for k, (h, s) in descriptor_mse.items()
                    },
                    "alternatives": {
                        name: {"horizon": h, "short": s} for name, (h, s) in (per_mode | mode_free).items()
                    },
                }
            )
    return out


def gain(model: float, reference: float) -> float:
    """Percent by which ``model``'s error is below ``reference``'s (positive: the model is better)."""
    return 100.0 * (reference - model) / reference


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per mode: on how many vehicles VertiAKD beats the best retained descriptor (over the horizon and
    its first 16 steps) and the top-weighted one, with the range of its gains in percent; the same counts
    and the mean error for each alternative; and on how many the vehicle's own descriptors beat every other
    one (whether the library's alphas carry the vehicle)."""
    out: dict[str, dict[str, Any]] = {}
    for mode in MODES:
        group = [r for r in rows if r["mode"] == mode]
        if not group:
            continue
        vs_best = [gain(r["vertiakd"]["horizon"], r["best_retained"]["horizon"]) for r in group]
        vs_best_short = [gain(r["vertiakd"]["short"], r["best_retained_short"]["short"]) for r in group]
        vs_top = [gain(r["vertiakd"]["horizon"], r["top_weighted"]["horizon"]) for r in group]
        out[mode] = {
            "vehicles": len(group),
            "beats_best_retained": sum(g > 0 for g in vs_best),
            "beats_best_retained_short": sum(g > 0 for g in vs_best_short),
            "beats_top_weighted": sum(g > 0 for g in vs_top),
            "gain_vs_best_pct": [min(vs_best), max(vs_best)],
            "gain_vs_best_short_pct": [min(vs_best_short), max(vs_best_short)],
            "gain_vs_top_pct": [min(vs_top), max(vs_top)],
            # Per alternative: on how many vehicles it beats the best retained descriptor (over the horizon,
            # then the first 16 steps) and VertiAKD.
            "alternatives": {
                name: {
                    "beats_best_retained": sum(
                        r["alternatives"][name]["horizon"] < r["best_retained"]["horizon"] for r in group
                    ),
                    "beats_best_retained_short": sum(
                        r["alternatives"][name]["short"] < r["best_retained_short"]["short"] for r in group
                    ),
                    "beats_vertiakd": sum(
                        r["alternatives"][name]["horizon"] < r["vertiakd"]["horizon"] for r in group
                    ),
                    "mean_horizon": float(np.mean([r["alternatives"][name]["horizon"] for r in group])),
                }
                for name in group[0]["alternatives"]
                if all(name in r["alternatives"] for r in group)
            },
            "vertiakd_mean_horizon": float(np.mean([r["vertiakd"]["horizon"] for r in group])),
            "own_beats_others": sum(r["own_best"]["horizon"] < r["best_other"]["horizon"] for r in group),
            "own_beats_others_short": sum(r["own_best"]["short"] < r["best_other"]["short"] for r in group),
        }
    return out


def plot(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Bars of pose MSE per vehicle, one panel per horizon and mode: VertiAKD without the vehicle's own
    descriptors, the top-weighted and the best retained descriptor, the best own descriptor, the
    unweighted mean alpha, the alphas weighted by configuration distance and VertiAKD refined by RLS on
    its adaptation transitions."""
    modes = [m for m in MODES if any(r["mode"] == m for r in rows)]
    fig, axes = plt.subplots(2, len(modes), figsize=(6.5 * len(modes), 7), squeeze=False)
    bars = (
        ("VertiAKD, own removed", "C0", lambda r, h: r["vertiakd"][h]),
        (
            "top-weighted descriptor",
            "C1",
            lambda r, h: r["descriptors"][str(r["top_weighted"]["descriptor"])][h],
        ),
        (
            "best retained descriptor",
            "C2",
            lambda r, h: r["best_retained" if h == "horizon" else "best_retained_short"][h],
        ),
        ("best own descriptor", "0.5", lambda r, h: r["own_best"][h]),
        ("no weighting (mean alpha)", "C4", lambda r, h: r["alternatives"]["uniform"][h]),
        ("weighted by configuration distance", "C6", lambda r, h: r["alternatives"]["config^-2"][h]),
        ("VertiAKD refined by RLS", "C5", lambda r, h: r["alternatives"]["rls"][h]),
    )
    width = 0.8 / len(bars)
    for col, mode in enumerate(modes):
        group = [r for r in rows if r["mode"] == mode]
        x = np.arange(len(group))
        for row, (horizon, title) in enumerate(
            (("horizon", "whole horizon"), ("short", f"first {SHORT_HORIZON} steps"))
        ):
            ax = axes[row][col]
            for i, (label, color, value) in enumerate(bars):
                offset = (i - (len(bars) - 1) / 2) * width
                ax.bar(x + offset, [value(r, horizon) for r in group], width, label=label, color=color)
            ax.set_xticks(x, [r["vehicle"] for r in group])
            ax.set_ylabel("pose MSE (m², rad²)")
            ax.set_title(f"{MODES[mode]}, {title}")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
