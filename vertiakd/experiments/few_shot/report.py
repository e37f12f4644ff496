"""Table II's ``report.md`` (:func:`render_report`, from the results document alone) and its plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

LABELS = {
    "vertiakd": "VertiAKD",
    "unconditional": "VertiAKD, no configuration (unconditional embeddings)",
    "plain_mean": "Plain mean of the descriptors' alpha",
    "nearest_descriptor": "Nearest descriptor by SWD only",
    "rls_prior_30s": "RLS from the prior",
    "rls_prior_60s": "RLS from the prior",
    "rls_zero_30s": "RLS from zero",
    "rls_zero_60s": "RLS from zero",
    "fleet_basis_eqn2": "Fleet basis, alpha by Eqn. 2",
    "maml": "MAML",
    "anycar": "AnyCar",
    "anycar_terrain": "AnyCar-Terrain",
}


def _label(model: str) -> str:
    if model.startswith("rls_zero_") and model.endswith("traj"):
        return "RLS from zero"
    return LABELS.get(model, model)


def _seconds(values: list[Any]) -> str:
    known = [v for v in values if v is not None]
    return f"{np.median(known):.2f}" if known else "–"


def render_report(results: dict[str, Any]) -> str:
    """The paper's Table II layout per novel vehicle, then each baseline's fleet fits and the run."""
    b, st = results["bundle"], results["settings"]
    p = st["prediction"]
    lines = [
        "# Few-shot generalisation against baselines (paper Table II)",
        "",
        f"Bundle `{b['version'][:12]}` ({b['preset']} preset), simulator `{b['simulator']}`. "
        f"{p['horizon']}-step pose MSE as in Table I on the held-out windows of Table I's split (seed "
        f"{p['seed']}); every baseline is fit on the training fleet's data once per seed ({st['seeds']} "
        f"seeds) and adapted with {' and '.join(map(str, st['trajectories']))} trajectories of the novel "
        "vehicle; VertiAKD's prior uses the first "
        f"{p['adapt_trajectories']} of them, configuration given. MSE ± std over windows, mean over seeds; "
        "spread: the lowest and highest seed's MSE. Adaptation: median wall time (s) of one vehicle's "
        "prior or fine-tuning. Paired: baseline minus VertiAKD over the same windows, mean [95% bootstrap "
        "interval] per seed.",
        "",
    ]
    fleet = results.get("fleet_dataset", {})
    if fleet.get("recollected"):
        lines += [
            f"**The baselines trained on a fleet dataset recollected by the bundle's recipe** (content "
            f"`{fleet['sha256'][:12]}`; the bundle was trained on `{str(results['dataset_sha256'])[:12]}`): "
            "the same simulator, training vehicles, worlds and seeds, whose bytes differ because MuJoCo's "
            "floating-point results differ between CPUs.",
            "",
        ]
    for v in results["vehicles"]:
        lines += [
            f"## {v['config']}",
            "",
            f"{v['windows']} held-out windows; adaptation transitions "
            + ", ".join(f"{n} trajectories: {t}" for n, t in v["adaptation_transitions"].items())
            + ".",
            "",
            "| Model | New vehicle data | MSE ± std | spread over seeds | adaptation (s) "
            "| VertiAKD below it | paired vs VertiAKD |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in v["rows"]:
            paired = "; ".join(
                f"{d['mean']:+.3f} [{d['ci95_low']:+.3f}, {d['ci95_high']:+.3f}]"
                for d in r.get("paired_vs_vertiakd", [])
            )
            ours = r["model"] == "vertiakd"
            name = f"**{_label(r['model'])}**" if ours else _label(r["model"])
            spread = "–" if len(r["mse"]) < 2 else f"{r['spread'][0]:.4f} – {r['spread'][1]:.4f}"
            below = "–" if ours else f"{100 * r['vertiakd_reduction']:+.1f}%"
            mse = f"{r['mean_mse']:.4f} ± {np.mean(r['std']):.4f}"
            lines.append(
                f"| {name} | {r['data']} | {mse} | {spread} | "
                f"{_seconds(r['adapt_s'])} | {below} | {paired or '–'} |"
            )
        lines.append("")
    lines += [
        "## Fleet fits",
        "",
        "| Baseline | seed | steps (best) | validation loss initial → best | fit (s) |",
        "|---|---|---|---|---|",
    ]
    for name, fits in results["fits"].items():
        for seed, f in enumerate(fits):
            lines.append(
                f"| {_label(name)} | {p['seed'] + seed} | {f['steps']} ({f['best_step']}) | "
                f"{f['initial_val_loss']:.4f} → {f['best_val_loss']:.4f} | {f['seconds']:.0f} |"
            )
    fleet = results["fleet"]
    lines += [
        "",
        f"Fleet data: {len(fleet)} training vehicles, "
        f"{sum(f['transitions'] for f in fleet.values())} transitions in segments of {st['segment_length']} "
        f"steps. Phases (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in results["phases_s"].items())
        + f"; total {results['wall_s'].get('total', 0):.0f} s.",
        "",
    ]
    return "\n".join(lines)


def plot_few_shot(results: dict[str, Any], path: Path) -> None:
    """Horizontal bars of each model's mean MSE per novel vehicle (log scale), whiskers over the seeds'
    spread, VertiAKD in green and the baselines in blue."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vehicles = results["vehicles"]
    rows = max(len(v["rows"]) for v in vehicles)
    fig, axes = plt.subplots(
        1, len(vehicles), figsize=(5.5 * len(vehicles) + 3, 0.32 * rows + 1.2), squeeze=False, sharey=True
    )
    baselines = set(results["settings"]["baselines"])
    for ax, v in zip(axes[0], vehicles, strict=True):
        rs = v["rows"][::-1]  # VertiAKD at the top
        means = np.array([r["mean_mse"] for r in rs])
        low = means - np.array([r["spread"][0] for r in rs])
        high = np.array([r["spread"][1] for r in rs]) - means
        colours = [
            "tab:green" if r["model"] == "vertiakd" else "tab:blue" if r["model"] in baselines else "tab:gray"
            for r in rs
        ]
        ax.barh(range(len(rs)), means, xerr=[low, high], capsize=2, color=colours)
        ax.set_yticks(range(len(rs)), [f"{_label(r['model'])} ({r['data']})" for r in rs], fontsize=7)
        ax.set_xscale("log")
        ax.set_xlabel("pose MSE over the horizon (log)")
        ax.set_title(v["config"], fontsize=9)
        ax.axvline(v["rows"][0]["mean_mse"], color="tab:green", lw=0.8, ls="--")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
