"""Does descriptor identification (paper Sec. III-C) single out a vehicle's own descriptors?

Each training vehicle is treated as if it were new: its logs (all of them, or a few trajectories of L
as Table I's adaptation data) go through :meth:`vertiakd.prior.PriorEngine.prior`, with and without its
configuration. A descriptor is the vehicle's own when the vehicle holds most of its windows. The study
reports where the first own descriptor ranks, the SWD weight that all own descriptors receive, how many
descriptors the 0.9 rule retains, and the effective number of descriptors in the weights. The data are
the descriptors' own training windows, so this is the most favourable case: weights that stay flat here
stay flat for a vehicle the fleet never saw.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from vertiakd.experiments.common import MODES, trajectory_logs
from vertiakd.logs import Log
from vertiakd.prior import PriorEngine


def effective_number(weights: np.ndarray) -> float:
    """1 / sum_k w_k^2 of normalised weights (K,): 1 when one descriptor holds all the weight, K when
    the K weights are equal."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or not len(w) or (w < 0).any() or not np.isclose(w.sum(), 1.0):
        raise ValueError(f"weights must be a non-empty (K,) array of non-negatives summing to 1, got {w}")
    return float(1.0 / np.square(w).sum())


def descriptor_owners(composition: Sequence[dict[str, Any]]) -> dict[int, str]:
    """Descriptor id -> the vehicle that holds most of its windows (``Descriptors.composition()``)."""
    return {int(c["descriptor"]): max(c["vehicles"], key=c["vehicles"].get) for c in composition}


def sample_trajectories(logs: Sequence[Log], n: int, length: int, rng: np.random.Generator) -> list[Log]:
    """``n`` distinct trajectories of ``length`` transitions, each inside one episode, drawn by ``rng``."""
    offsets = np.cumsum([0, *(len(log) for log in logs)])
    starts = np.concatenate(
        [log.window_starts(length, length) + o for log, o in zip(logs, offsets[:-1], strict=True)]
    )
    if len(starts) < n:
        raise ValueError(f"the logs hold {len(starts)} trajectories of {length} transitions, fewer than {n}")
    return trajectory_logs(logs, np.sort(rng.choice(starts, n, replace=False)), length)


def self_identification(
    engine: PriorEngine, logs: Sequence[Log], trajectories: int = 3, seed: int = 0
) -> list[dict[str, Any]]:
    """One row per training vehicle in ``logs``, subset ("all logs" or ``trajectories`` trajectories of
    L) and mode: the ranked descriptors with their SWD, the vehicle's own descriptors (none when it holds
    the most windows of no descriptor), the rank of the first (1 = top), their total weight, the
    retained count and :func:`effective_number`."""
    composition = engine.models.descriptors.composition()
    owners = descriptor_owners(composition)
    fleet = {v for c in composition for v in c["vehicles"]}  # every vehicle with windows in a descriptor
    by_vehicle: dict[str, list[Log]] = {}
    for log in logs:
        by_vehicle.setdefault(str(log.meta.vehicle_id), []).append(log)
    if not fleet & set(by_vehicle):
        raise ValueError(
            f"none of the logs' vehicles {sorted(by_vehicle)} is in the bundle's training fleet "
            f"{sorted(fleet)}"
        )
    rng = np.random.default_rng(seed)
    rows = []
    for vehicle in sorted(fleet & set(by_vehicle)):
        own_logs = by_vehicle[vehicle]
        config = own_logs[0].meta.vehicle_config
        subsets = {
            "all logs": list(own_logs),
            f"{trajectories} trajectories": sample_trajectories(own_logs, trajectories, engine.window, rng),
        }
        for subset, chosen in subsets.items():
            for mode in MODES:
                res = engine.prior(chosen, config if mode == "c" else None)
                ranked = [d.descriptor for d in res.descriptors]
                own = [k for k in ranked if owners[k] == vehicle]
                weights = np.array([d.weight for d in res.descriptors])
                rows.append(
                    {
                        "vehicle": vehicle,
                        "subset": subset,
                        "mode": mode,
                        "windows": res.windows,
                        "ranked": ranked,
                        "swd": [d.swd for d in res.descriptors],
                        "own": own,
                        "own_rank": ranked.index(own[0]) + 1 if own else None,
                        "own_weight": float(sum(d.weight for d in res.descriptors if d.descriptor in own)),
                        "retained": sum(d.retained for d in res.descriptors),
                        "effective_descriptors": effective_number(weights),
                    }
                )
    return rows


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per subset and mode: how often an own descriptor ranks first, how many vehicles own none, and the
    range of the own weight, the retained count and the effective number."""
    out: dict[str, dict[str, float]] = {}
    for key in sorted({(r["subset"], r["mode"]) for r in rows}):
        group = [r for r in rows if (r["subset"], r["mode"]) == key]
        out[f"{key[0]}/{key[1]}"] = {
            "vehicles": len(group),
            "own_first": sum(r["own_rank"] == 1 for r in group),
            "without_own": sum(not r["own"] for r in group),
            "own_weight_min": min(r["own_weight"] for r in group),
            "own_weight_max": max(r["own_weight"] for r in group),
            "retained_min": min(r["retained"] for r in group),
            "retained_max": max(r["retained"] for r in group),
            "effective_min": min(r["effective_descriptors"] for r in group),
            "effective_max": max(r["effective_descriptors"] for r in group),
        }
    return out
