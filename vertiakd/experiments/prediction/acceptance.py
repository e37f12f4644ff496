"""Table I's acceptance statistics: per vehicle (:func:`vehicle_acceptance`: VertiAKD against the best
retained descriptor, From Scratch against VertiAKD, each with its paired interval), over every vehicle
(:func:`overall_acceptance`), at shorter horizons (:func:`shorter_horizons`), how well the SWD identifies
the vehicle (:func:`identification`), how much of "the best descriptor" is hindsight
(:func:`held_out_choice`) and why the full horizon went as it did (:func:`horizon_diagnosis`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from vertiakd.experiments.common import MODES
from vertiakd.experiments.prediction.settings import model_key
from vertiakd.experiments.statistics import paired_difference
from vertiakd.prior import DescriptorScore, PriorResult


def held_out_choice(
    candidates: np.ndarray, ours: np.ndarray, seed: int, splits: int = 500
) -> dict[str, float]:
    """How much of "the best descriptor" is chosen in hindsight: over random halves of the held-out windows,
    the descriptor with the lowest mean on one half is scored on the other, against ``ours`` there.

    Args:
        candidates: (D, W) per-window pose MSE of each candidate descriptor.
        ours: (W,) per-window pose MSE of VertiAKD on the same windows.

    Returns the mean relative gain of ``ours`` over the descriptor chosen on the other half and over the
    best one on the scored half itself (hindsight, as the acceptance compares), and how often the two
    choices agree. When the descriptors differ by less than window-to-window noise, the hindsight best
    wins by selection alone and the choice made on other windows agrees little more than by chance.
    """
    if candidates.ndim != 2 or ours.shape != (candidates.shape[1],) or candidates.shape[1] < 4:
        raise ValueError(
            f"need (D, W) candidates and (W,) ours with W >= 4, got {candidates.shape} and {ours.shape}"
        )
    rng = np.random.default_rng(seed)
    w = candidates.shape[1]
    chosen_gain, hindsight_gain, agree = [], [], []
    for _ in range(splits):
        order = rng.permutation(w)
        a, b = order[: w // 2], order[w // 2 :]
        chosen = int(np.argmin(candidates[:, a].mean(axis=1)))
        on_b = candidates[:, b].mean(axis=1)
        mine = float(ours[b].mean())
        chosen_gain.append(1.0 - mine / float(on_b[chosen]))
        hindsight_gain.append(1.0 - mine / float(on_b.min()))
        agree.append(chosen == int(np.argmin(on_b)))
    return {
        "gain_over_chosen_on_other_half": float(np.mean(chosen_gain)),
        "gain_over_hindsight_best": float(np.mean(hindsight_gain)),
        "choice_agreement": float(np.mean(agree)),
        "splits": splits,
    }


def shorter_horizons(horizon: int) -> tuple[int, ...]:
    """The horizons below ``horizon`` at which the acceptance is also judged: a quarter and a half of it.

    Far ahead, part of any model's error comes from how trajectories under the same commands part
    (``vertiakd study divergence``), which the vehicle's configuration does not decide; the shorter
    horizons show what it does decide.
    """
    return tuple(h for h in sorted({horizon // 4, horizon // 2}) if 0 < h < horizon)


def identification(prior: PriorResult, descriptor_mse: dict[int, float]) -> dict[str, Any]:
    """How well the SWD identifies the vehicle: the Spearman correlation between a descriptor's SWD and its
    pose MSE (the paper: smaller SWD, lower error), over the retained and over all descriptors; the
    spread of the retained ones' MSE (worst over best); and the effective number of retained descriptors,
    1 / sum w^2 of their renormalised weights."""
    from scipy.stats import spearmanr

    def rho(scores: list[DescriptorScore]) -> float | None:
        if len(scores) < 3:
            return None  # a rank correlation of two points says nothing
        value = spearmanr([d.swd for d in scores], [descriptor_mse[d.descriptor] for d in scores]).statistic
        return None if not np.isfinite(value) else float(value)

    retained = [d for d in prior.descriptors if d.retained]
    errors = [descriptor_mse[d.descriptor] for d in retained]
    weights = np.array([d.weight for d in retained])
    weights = weights / weights.sum()
    return {
        "swd_mse_spearman_retained": rho(retained),
        "swd_mse_spearman_all": rho(prior.descriptors),
        "retained_count": len(retained),
        "retained_mse_spread": max(errors) / min(errors),
        "retained_effective_number": float(1.0 / (weights**2).sum()),
    }


def vehicle_acceptance(
    priors: dict[str, PriorResult],
    per_window: dict[str, np.ndarray],
    seed: int,
) -> dict[str, Any]:
    """Issue 3's acceptance for the main prior (adaptation trajectories), in both modes: VertiAKD beats the
    best retained descriptor, and From Scratch beats VertiAKD (pose MSE: the mean of ``per_window``, (W,)
    per model key), each with the paired 95% interval of the difference over the held-out windows. From
    Scratch is the mean over its training seeds (per window, then overall): the expected error of one From
    Scratch training run."""

    def mse(key: str) -> float:
        return float(per_window[key].mean())

    out: dict[str, Any] = {}
    seeds = [k for k in per_window if k == "scratch" or k.startswith("scratch/")]
    scratch_windows = np.mean([per_window[k] for k in seeds], axis=0)
    scratch = float(scratch_windows.mean())
    # The modes whose priors were computed: both, or "u" alone for a vehicle without a configuration.
    modes = [mode for mode in MODES if f"trajectories/{mode}" in priors]
    every = [
        mse(model_key(f"descriptor{k}")) for k in range(len(priors[f"trajectories/{modes[0]}"].descriptors))
    ]
    for mode in modes:
        key = model_key("vertiakd", mode, "trajectories")
        ours = mse(key)
        retained = priors[f"trajectories/{mode}"].retained
        best_k = min(retained, key=lambda k: mse(model_key(f"descriptor{k}")))
        best_key = model_key(f"descriptor{best_k}")
        best = mse(best_key)
        out[mode] = {
            "vertiakd_mse": ours,
            "best_retained_descriptor": best_k,
            "best_retained_mse": best,
            "best_any_descriptor_mse": min(every),
            "gain_over_best_retained": 1.0 - ours / best,
            "vertiakd_beats_best_retained": ours < best,
            "vertiakd_minus_best_retained": paired_difference(per_window[key], per_window[best_key], seed),
            "best_retained_held_out_choice": held_out_choice(
                np.stack([per_window[model_key(f"descriptor{k}")] for k in retained]), per_window[key], seed
            ),
            **identification(
                priors[f"trajectories/{mode}"],
                {k: mse(model_key(f"descriptor{k}")) for k in range(len(every))},
            ),
            "scratch_mse": scratch,
            "scratch_seed_mse": {k: mse(k) for k in seeds},
            "scratch_beats_vertiakd": scratch < ours,
            "scratch_minus_vertiakd": paired_difference(scratch_windows, per_window[key], seed),
        }
    return out


def overall_acceptance(per_vehicle: list[dict[str, Any]]) -> dict[str, bool]:
    """Both acceptance criteria over every vehicle and mode."""
    return {
        crit: all(a[crit] for modes in per_vehicle for a in modes.values())
        for crit in ("vertiakd_beats_best_retained", "scratch_beats_vertiakd")
    }


def horizon_diagnosis(vehicle: dict[str, Any], mode: str) -> dict[str, Any]:
    """Why the full-horizon acceptance went as it did, from one ``results["vehicles"]`` entry: the forward
    travel (predicted over true) of VertiAKD, the best retained descriptor and From Scratch, and each one's
    pose MSE over the first quarter of the horizon, with the alpha refined on the held-out windows
    themselves (``oracle_alpha``) as the most any weighting of the fleet basis reaches there. From Scratch
    is the mean over its training seeds, as in the acceptance.

    Far ahead, the simulator's divergence rewards a prediction pulled towards the start
    (:func:`shorter_horizons`): a full-horizon winner that travels less than VertiAKD and loses to it over
    the first quarter won by shrinking, not by knowing the vehicle better.
    """
    models, a = vehicle["models"], vehicle["acceptance"][mode]
    horizon = len(models["scratch"]["errors"]["pose"]["step_mse"])
    early = (shorter_horizons(horizon) or (horizon,))[0]
    keys = {
        "vertiakd": [model_key("vertiakd", mode, "trajectories")],
        "best_retained": [model_key(f"descriptor{a['best_retained_descriptor']}")],
        "scratch": list(a["scratch_seed_mse"]),
        "oracle_alpha": ["oracle_alpha"],
    }

    def travel(group: list[str]) -> float:
        return float(np.mean([models[k]["errors"]["forward_travel_ratio"] for k in group]))

    def first(group: list[str]) -> float:
        return float(np.mean([np.mean(models[k]["errors"]["pose"]["step_mse"][:early]) for k in group]))

    return {
        "early_horizon": early,
        "travel": {name: travel(group) for name, group in keys.items()},
        "early_mse": {name: first(group) for name, group in keys.items()},
        "oracle_early_gain_over_vertiakd": 1.0 - first(keys["oracle_alpha"]) / first(keys["vertiakd"]),
    }
