"""``report.md`` of a Table I run, from its results document (:func:`render_report`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from vertiakd.experiments.common import MODES, absent_configuration_lines
from vertiakd.experiments.prediction.acceptance import horizon_diagnosis, shorter_horizons
from vertiakd.experiments.prediction.settings import model_key


def _fmt(summary: dict[str, Any], part: str) -> str:
    return f"{summary[part]['mse']:.4f} ± {summary[part]['std']:.4f}"


def _interval(d: dict[str, float]) -> str:
    return f"{d['mean']:+.4f} [{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}]"


def _rho(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.2f}"


def render_report(results: dict[str, Any]) -> str:
    """``report.md``: the Table I blocks per vehicle and mode, references, acceptance and wall times."""
    s = results["settings"]
    lines = [
        "# Kinodynamic prediction accuracy on novel vehicles (paper Table I)",
        "",
        f"Bundle `{results['bundle']['version'][:12]}` ({results['bundle']['preset']} preset), "
        f"simulator `{results['bundle']['simulator']}`. Worlds: "
        + ", ".join(w["world_id"] + ("" if w["in_training"] else " (unseen)") for w in results["worlds"])
        + f". {s['horizon']}-step autoregressive prediction from the true start of every held-out window "
        "with its recorded controls, terrain re-read at predicted poses.",
        "",
        f"**Pose MSE** (headline): {results['metric']['headline']}. **x_{{t+1}} MSE**: "
        f"{results['metric']['step']}.",
        "",
        f"VertiAKD's prior comes from {s['adapt_trajectories']} trajectories of the new vehicle (and, below, "
        f"from {s['adapt_minutes']:g} min); From Scratch trains a function encoder on "
        f"{s['scratch_trajectories']} of its trajectories ({s['scratch_steps']} steps"
        + (f", {s['scratch_seeds']} training seeds" if s["scratch_seeds"] > 1 else "")
        + "). Adaptation, From Scratch and held-out data never share an episode.",
        "",
    ]
    for v in results["vehicles"]:
        models, priors = v["models"], v["priors"]
        split = v["split"]
        lines += [
            f"## {v['label']}",
            "",
            f"{split['heldout_windows']} held-out windows; adaptation trajectories "
            + ", ".join(f"{n} ({k})" for k, n in split["adaptation_trajectories"].items())
            + f"; From Scratch {split['scratch_trajectories']} trajectories. Wall time (s): "
            + ", ".join(f"{k} {t:.1f}" for k, t in v["wall_s"].items())
            + ".",
            "",
        ]
        if v["out_of_training_range"]:
            lines += ["Outside the training ranges: " + "; ".join(v["out_of_training_range"]), ""]
        lines += absent_configuration_lines(
            v, "no prior sees one, so only the unconditional (no config) path is scored."
        )
        lines += [
            "| Configuration | Model | SWD | Weight | Pose MSE ± std | x_{t+1} MSE ± std |",
            "|---|---|---|---|---|---|",
        ]
        for mode in v["acceptance"]:
            mode_label = MODES[mode]
            prior = priors[f"trajectories/{mode}"]
            main = models[model_key("vertiakd", mode, "trajectories")]
            lines.append(
                f"| {v['label']} {mode_label} | **{main['label']}** | – | – | "
                f"**{_fmt(main['errors'], 'pose')}** | {_fmt(main['errors'], 'step')} |"
            )
            for d in prior["descriptors"]:
                if d["retained"]:
                    m = models[model_key(f"descriptor{d['descriptor']}")]
                    lines.append(
                        f"| | {m['label']} | {d['swd']:.4f} | {d['weight']:.3f} | "
                        f"{_fmt(m['errors'], 'pose')} | {_fmt(m['errors'], 'step')} |"
                    )
        scratch = models["scratch"]
        seed_mse = next(iter(v["acceptance"].values()))["scratch_seed_mse"]
        if len(seed_mse) == 1:
            lines.append(
                f"| | **From Scratch** | – | – | **{_fmt(scratch['errors'], 'pose')}** | "
                f"{_fmt(scratch['errors'], 'step')} |"
            )
        else:
            runs = sorted(seed_mse.values())
            lines.append(
                f"| | **From Scratch, mean of {len(runs)} training seeds** | – | – | "
                f"**{np.mean(runs):.4f}** (seeds {runs[0]:.4f} to {runs[-1]:.4f}) | – |"
            )
        worlds = sorted(models["scratch"]["pose_mse_by_world"])
        # The first quarter of the horizon, where the simulator still tells vehicles apart; among the
        # fleet-basis rows, the alpha refined on the held-out windows is the most any weighting could reach.
        early = shorter_horizons(s["horizon"])[:1]
        lines += [
            "",
            "Every model; one-step R² is teacher-forced on the held-out transitions (dx, dy, dyaw); travel "
            "is the predicted forward travel over the horizon (sum of dx) over the true one; "
            + "".join(f"first {h} is the pose MSE over the first {h} steps; " for h in early)
            + "pose MSE by world; the median is over the held-out windows' pose MSE:",
            "",
            "| Model | Pose MSE ± std | median | "
            + "".join(f"first {h} | " for h in early)
            + "x_{t+1} MSE ± std | one-step R² | travel | "
            + " | ".join(worlds)
            + " |",
            "|---|---|---|" + "---|" * len(early) + "---|---|---|" + "---|" * len(worlds),
        ]
        for m in models.values():
            r2 = m["one_step_r2"]
            steps = np.asarray(m["errors"]["pose"]["step_mse"])
            lines.append(
                f"| {m['label']} | {_fmt(m['errors'], 'pose')} | {m['errors']['pose']['median']:.4f} | "
                + "".join(f"{steps[:h].mean():.4f} | " for h in early)
                + f"{_fmt(m['errors'], 'step')} | "
                f"{r2[0]:.2f}, {r2[1]:.2f}, {r2[5]:.2f} | {m['errors']['forward_travel_ratio']:.2f} | "
                + " | ".join(f"{m['pose_mse_by_world'][w]:.3f}" for w in worlds)
                + " |"
            )
        lines += ["", "Acceptance (prior from the adaptation trajectories):", ""]
        for mode, a in v["acceptance"].items():
            h = a["best_retained_held_out_choice"]
            lines.append(
                f"- {MODES[mode]}: VertiAKD {a['vertiakd_mse']:.4f} vs best retained descriptor "
                f"{a['best_retained_descriptor']} {a['best_retained_mse']:.4f} "
                f"(gain {100 * a['gain_over_best_retained']:+.1f}%, "
                f"{'beats' if a['vertiakd_beats_best_retained'] else 'does NOT beat'} it); From Scratch "
                f"{a['scratch_mse']:.4f} {'beats' if a['scratch_beats_vertiakd'] else 'does NOT beat'} "
                f"VertiAKD. Paired over the held-out windows (mean, 95% interval): VertiAKD - best "
                f"{_interval(a['vertiakd_minus_best_retained'])}, From Scratch - VertiAKD "
                f"{_interval(a['scratch_minus_vertiakd'])}. Best retained descriptor chosen on one half of "
                "the windows, scored on the other: VertiAKD gains "
                f"{100 * h['gain_over_chosen_on_other_half']:+.1f}% "
                f"over it ({100 * h['gain_over_hindsight_best']:+.1f}% over the hindsight best of that half; "
                f"same choice in {100 * h['choice_agreement']:.0f}% of {h['splits']} splits)"
            )
            if "retained_effective_number" in a:
                lines.append(
                    f"  - identification: Spearman(SWD, MSE) {_rho(a['swd_mse_spearman_retained'])} over "
                    f"the {a['retained_count']} retained descriptors, "
                    f"{_rho(a['swd_mse_spearman_all'])} over all; "
                    f"retained MSE worst/best {a['retained_mse_spread']:.2f}, effective number of retained "
                    f"descriptors {a['retained_effective_number']:.1f}"
                )
        lines.append(f"- Why, over the full {s['horizon']} steps:")
        for mode in v["acceptance"]:
            d = horizon_diagnosis(v, mode)
            travel, early_mse = d["travel"], d["early_mse"]
            lines.append(
                f"  - {MODES[mode]}: forward travel predicted over true: VertiAKD "
                f"{travel['vertiakd']:.2f}, best retained descriptor {travel['best_retained']:.2f}, From "
                f"Scratch {travel['scratch']:.2f}; over the first {d['early_horizon']} steps VertiAKD "
                f"{early_mse['vertiakd']:.4f}, that descriptor {early_mse['best_retained']:.4f}, From "
                f"Scratch {early_mse['scratch']:.4f}; the alpha refined on the held-out windows themselves "
                f"gains {100 * d['oracle_early_gain_over_vertiakd']:+.1f}% over VertiAKD there"
            )
        for h, modes in v["acceptance_by_horizon"].items():
            lines.append(f"- Over the first {h} steps only:")
            for mode, a in modes.items():
                lines.append(
                    f"  - {MODES[mode]}: VertiAKD {a['vertiakd_mse']:.4f}, best retained descriptor "
                    f"{a['best_retained_descriptor']} {a['best_retained_mse']:.4f} "
                    f"(gain {100 * a['gain_over_best_retained']:+.1f}%, paired "
                    f"{_interval(a['vertiakd_minus_best_retained'])}; chosen on the other half "
                    f"{100 * a['best_retained_held_out_choice']['gain_over_chosen_on_other_half']:+.1f}%), "
                    f"From Scratch {a['scratch_mse']:.4f} (From Scratch - VertiAKD "
                    f"{_interval(a['scratch_minus_vertiakd'])})"
                )
        if split["shortfalls"]:
            lines += ["", "Data shortfalls: " + "; ".join(split["shortfalls"])]
        lines.append("")
    lib = results["library"]
    sep = lib["encoder_best_separation"]
    lines += [
        "## What the prior works with",
        "",
        f"Mobility encoder held-out separation (silhouette of conditional embeddings by vehicle-world "
        f"group, best evaluation): {'n/a' if sep is None else f'{sep:.3f}'}. {len(lib['descriptors'])} "
        f"descriptors; largest distance between two descriptors' alpha*: "
        f"{lib['alpha_max_relative_distance']:.3f} of the mean |alpha*|.",
        "",
        "| Descriptor | Windows | Worlds | Vehicles |",
        "|---|---|---|---|",
    ]
    for d in lib["descriptors"]:
        lines.append(
            f"| {d['descriptor']} | {d['size']} | "
            + ", ".join(f"{k} {n}" for k, n in d["worlds"].items())
            + " | "
            + ", ".join(f"{k} {n}" for k, n in d["vehicles"].items())
            + " |"
        )
    lines.append("")
    acc = results["acceptance"]
    lines += [
        "## Summary",
        "",
        f"- VertiAKD beats the best retained descriptor on every vehicle and mode: "
        f"{'yes' if acc['vertiakd_beats_best_retained'] else 'no'}",
        f"- From Scratch beats VertiAKD on every vehicle and mode: "
        f"{'yes' if acc['scratch_beats_vertiakd'] else 'no'}",
        *(
            f"- Over the first {h} steps: VertiAKD beats the best retained descriptor on every vehicle and "
            f"mode: {'yes' if a['vertiakd_beats_best_retained'] else 'no'}; From Scratch beats VertiAKD: "
            f"{'yes' if a['scratch_beats_vertiakd'] else 'no'}"
            for h, a in acc["by_horizon"].items()
        ),
        f"- Total wall time {results['wall_s']['total']:.1f} s: collection and preparation "
        f"{results['phases_s']['collect_and_prepare']:.1f} s, From Scratch training and scoring "
        f"{results['phases_s']['scratch_training_and_scoring']:.1f} s ({s['workers']} processes).",
        "",
        "Plots: `error_vs_horizon.png`, `paths.png`, `latent.png`; every number in `results.json`.",
        "",
    ]
    return "\n".join(lines)
