"""``report.md`` of a Table III run: per vehicle Table III in both worlds, adapted against fixed pair by
pair, the one-step study, the cautious modes and the control timing."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from client.costs import NAMED_PATHS
from vertiakd.config import DT
from vertiakd.experiments.common import absent_configuration_lines, configuration_absent
from vertiakd.experiments.navigation.settings import ROLES
from vertiakd.experiments.statistics import mcnemar_exact


def _cell(stat: dict[str, float] | None, unit: str) -> str:
    return "–" if stat is None else f"{stat['mean']:.2f}{unit} ± {stat['std']:.2f}{unit}"


def _success(metrics: dict[str, Any]) -> str:
    low, high = metrics["success_rate_ci95"]
    return f"{metrics['successes']}/{metrics['trials']} [{low:.2f}, {high:.2f}]"


def _opt(value: float | None, fmt: str = ".3f") -> str:
    return "–" if value is None else format(value, fmt)


def _prior_path(vehicles: list[dict[str, Any]]) -> str:
    """Which prior the vehicles get: conditional where their configuration is known (a platform's is
    absent: ``configuration`` None), unconditional where it is not."""
    absent = [v["vehicle_id"] for v in vehicles if configuration_absent(v)]
    if not absent:
        return "configuration given"
    if len(absent) == len(vehicles):
        return "without a configuration (the unconditional prior)"
    return f"configuration given, except for {', '.join(absent)} (the unconditional prior)"


def render_report(results: dict[str, Any]) -> str:
    """``report.md``: per vehicle, Table III for both worlds, then the study and the control timing."""
    s = results["settings"]
    worlds = results["worlds"]
    modes = results["modes"]
    cautious = [m for m, spec in modes.items() if spec["uncertainty_weight"] is not None]
    lines = [
        "# Closed-loop navigation on novel vehicles (paper Table III)",
        "",
        f"Bundle `{results['bundle']['version'][:12]}` ({results['bundle']['preset']} preset), "
        f"simulator `{results['bundle']['simulator']}`. Path "
        f"`{s['path']}`, {results['path']['length_m']:.1f} m"
        + (", centred on the map" if s["path"] in NAMED_PATHS else "")
        + f". {s['trials']} trials per vehicle, world and mode; MPPI {s['samples']} samples, horizon "
        f"{s['horizon']} steps"
        + (f", control cost gamma {s['control_cost']:g}" if s.get("control_cost") else "")
        + ". Each trial starts every mode from the same pose (the path start moved "
        f"sideways by up to {s['start_offset_m']:g} m and turned by up to {s['start_yaw_rad']:g} rad) "
        "with the same MPPI seed. The prior of each world comes from "
        f"{s['explore_s']:g} s of the vehicle's exploration there, " + _prior_path(results["vehicles"]) + ".",
        "",
        "Worlds: "
        + ", ".join(
            f"{role} {w['world_id']}"
            + (
                " (**not** a training world of this bundle)"
                if role == "seen" and not w["in_training"]
                else ""
            )
            for role, w in worlds.items()
        )
        + ". **Adapted prior**: RLS refines alpha online; **fixed prior**: alpha stays at the prior."
        + (
            " **Cautious (w)**: adapted, and MPPI's cost adds w × (var(dx) + var(dy)) per step, the "
            "predicted planar variance diag(G P Gᵀ) (m²) from the RLS covariance P."
            if cautious
            else ""
        ),
        "",
        f"**Success**: {results['success']['definition']}; the success rate is given with its 95% Wilson "
        "score interval in brackets. Traversal time and Hausdorff distance (HD, planar, to the reference "
        "path) are over the successful trials; roll and pitch (mean |angle| of each trial) over all "
        "trials; mean ± std (population) over trials.",
        "",
    ]
    for v in results["vehicles"]:
        lines += [f"## {v['label']} ({v['vehicle_id']})", ""]
        if v["out_of_training_range"]:
            lines += ["Outside the training ranges: " + "; ".join(v["out_of_training_range"]), ""]
        lines += absent_configuration_lines(
            v, "the prior is the unconditional one and the client never sees a configuration."
        )
        lines += [
            "| | " + " | ".join(spec["label"] for spec in modes.values()) + " |",
            "|---" * (len(modes) + 1) + "|",
        ]
        for role in ROLES:
            w = v["worlds"][role]
            m = {mode: w["modes"][mode]["metrics"] for mode in modes}
            lines.append(f"| **{role.capitalize()} environment** ({w['world_id']}) |" + " |" * len(modes))
            rows = [
                ("Success rate ↑", _success),
                ("Traversal time ↓", lambda x: _cell(x["time_s"], "s")),
                ("HD ↓", lambda x: _cell(x["hausdorff_m"], "m")),
                ("Roll ↓", lambda x: _cell(x["roll_deg"], "°")),
                ("Pitch ↓", lambda x: _cell(x["pitch_deg"], "°")),
            ]
            for label, cell in rows:
                lines.append(f"| {label} | " + " | ".join(cell(m[mode]) for mode in modes) + " |")
        lines.append("")
        for role in ROLES:
            w = v["worlds"][role]
            prior = w["prior"]
            ends = "; ".join(
                f"{mode}: " + ", ".join(f"{k} {n}" for k, n in w["modes"][mode]["metrics"]["ends"].items())
                for mode in modes
            )
            lines.append(
                f"- {w['world_id']}: ends {ends}. Prior from {w['exploration']['transitions']} transitions "
                f"({w['exploration']['episodes']} episodes), retained descriptors {prior['retained']}, OOD "
                f"score {prior['ood_score']:.2f}"
                + (" (out of distribution)" if prior["out_of_distribution"] else "")
                + f". Plot `paths_{v['vehicle_id']}_{role}.png`."
            )
        lines.append("")
    if {"adapted", "fixed"} <= set(modes):
        lines += adapted_vs_fixed_section(results)
    if s["study"]:
        lines += [
            "## Beyond the paper: one-step model error with RLS on and off",
            "",
            "On every adapted trial's own stream: the one-step position error |[dx, dy, dz] predicted − "
            "true| (m) of the fixed prior, of the RLS alpha at that moment (before it learnt from that "
            "transition) and of alpha fitted in hindsight by ridge regression (Eqn. 2) on all of the "
            "vehicle's navigation transitions in that world (both modes; the floor for RLS). "
            f"RLS updates alpha every {results['rls']['buffer']} accepted transitions; the first bin is "
            f"each run's first {s['study_bin_s']:g} s. Means over all transitions, then over the first bin "
            "and after it; RLS / fixed is the ratio of their errors on the same transitions.",
            "",
            "| Vehicle | World | Transitions | Fixed prior | RLS alpha | Hindsight | Fixed: first bin → "
            "after | RLS: first bin → after | RLS / fixed: first bin → after | RLS error falls |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for v in results["vehicles"]:
            for role in ROLES:
                st = v["worlds"][role].get("study", {})
                if not st.get("transitions"):
                    lines.append(f"| {v['label']} | {v['worlds'][role]['world_id']} | 0 |" + " – |" * 7)
                    continue
                mean, early, late = st["mean_m"], st["first_bin_m"], st["after_first_bin_m"]
                ratio, falls = st["adapted_over_fixed"], st["adapted_error_falls"]
                lines.append(
                    f"| {v['label']} | {v['worlds'][role]['world_id']} | {st['transitions']} | "
                    f"{_opt(mean['fixed'])} | {_opt(mean['adapted'])} | {_opt(mean['hindsight'])} | "
                    f"{_opt(early['fixed'])} → {_opt(late['fixed'])} | "
                    f"{_opt(early['adapted'])} → {_opt(late['adapted'])} | "
                    f"{_opt(ratio['first_bin'], '.2f')} → {_opt(ratio['after_first_bin'], '.2f')} | "
                    f"{'–' if falls is None else ('yes' if falls else 'no')} |"
                )
        lines += ["", "Binned errors (m) in `study.png` and `results.json` (`study.bins`).", ""]
    if cautious:
        lines += caution_section(results, cautious)
    lines += ["## Control timing", ""]
    for v in results["vehicles"]:
        for role in ROLES:
            for mode in modes:
                c = v["worlds"][role]["modes"][mode]["metrics"]["control"]
                p50 = None if c["step_ms_p50"] is None else c["step_ms_p50"]["mean"]
                where = f"{v['vehicle_id']} {v['worlds'][role]['world_id']} {mode}"
                lines.append(
                    f"- {where}: {c['steps']} control steps, median step {_opt(p50, '.0f')} ms (mean over "
                    f"trials), {c['steps_over_dt']} over {DT * 1e3:.0f} ms (a step late in real time)"
                )
    lines += [
        "",
        f"Total wall time {results['wall_s']['total']:.1f} s; every number in `results.json`, every run's "
        "log under `logs/`.",
        "",
    ]
    return "\n".join(lines)


def adapted_vs_fixed_section(results: dict[str, Any]) -> list[str]:
    """Adapted against fixed per world over every vehicle, trial by trial (same vehicle, start and MPPI
    seed): successes, the discordant pairs and their exact McNemar p, HD over the successful trials and,
    among the pairs where both succeeded, how often adapting lowered HD."""
    lines = [
        "## Adapted against fixed, paired over every vehicle",
        "",
        "Pairs are the trials with the same vehicle, world, start and MPPI seed. *Only adapted* / *only "
        "fixed*: pairs where one mode alone reached the goal; p: two-sided exact McNemar test on them. HD "
        "is the mean over each mode's successful trials; *lower HD* counts, among the pairs where both "
        "succeeded, those where the adapted run's HD was lower.",
        "",
        "| World | Success adapted / fixed | Only adapted | Only fixed | McNemar p | HD adapted / fixed (m) "
        "| Lower HD (adapted) |",
        "|---|---|---|---|---|---|---|",
    ]
    for role in (*ROLES, "both"):
        pairs = []
        for v in results["vehicles"]:
            for r in ROLES if role == "both" else (role,):
                by = {(t["mode"], t["trial"]): t for t in v["worlds"][r]["trials"]}
                pairs += [(by["adapted", n], by["fixed", n]) for mode, n in by if mode == "adapted"]
        only_a = sum(a["success"] and not f["success"] for a, f in pairs)
        only_f = sum(f["success"] and not a["success"] for a, f in pairs)
        both = [(a, f) for a, f in pairs if a["success"] and f["success"]]
        lower = sum(a["hausdorff_m"] < f["hausdorff_m"] for a, f in both)
        hd = " / ".join(_mean_of([t[i] for t in pairs if t[i]["success"]], "hausdorff_m") for i in (0, 1))
        where = "both worlds" if role == "both" else f"{role} ({results['worlds'][role]['world_id']})"
        lines.append(
            f"| {where} | {sum(a['success'] for a, _ in pairs)}/{len(pairs)} / "
            f"{sum(f['success'] for _, f in pairs)}/{len(pairs)} | {only_a} | {only_f} | "
            f"{mcnemar_exact(only_a, only_f):.3f} | {hd} | {lower} of {len(both)} |"
        )
    return [*lines, ""]


def _mean_of(trials: Sequence[dict[str, Any]], key: str) -> str:
    return f"{np.mean([t[key] for t in trials]):.2f}" if trials else "–"


def caution_section(results: dict[str, Any], cautious: Sequence[str]) -> list[str]:
    """Each cautious mode against the adapted one, per world over every vehicle: success, and pair by
    pair (same start and MPPI seed, both successful) how often caution lowered time and HD."""
    lines = [
        "## Beyond the paper: does the RLS covariance make MPPI better?",
        "",
        "Each cautious mode against the adapted prior it extends, over every vehicle. Time and HD are "
        "means over the successful trials, roll and pitch over all; *paired* counts, among the trials "
        "with the same vehicle, start and MPPI seed where both succeeded, those where caution was lower.",
        "",
        "| Mode | World | Success (cautious vs adapted) | Time (s) | HD (m) | Paired: faster "
        "| Paired: lower HD | Roll / pitch (°) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode in cautious:
        for role in ROLES:
            by_key = {
                m: {
                    (v["vehicle_id"], t["trial"]): t
                    for v in results["vehicles"]
                    for t in v["worlds"][role]["trials"]
                    if t["mode"] == m
                }
                for m in (mode, "adapted")
            }
            c_all, a_all = list(by_key[mode].values()), list(by_key["adapted"].values())
            c_ok, a_ok = [t for t in c_all if t["success"]], [t for t in a_all if t["success"]]
            both = [
                (c, by_key["adapted"][k])
                for k, c in by_key[mode].items()
                if c["success"] and by_key["adapted"][k]["success"]
            ]
            faster = sum(c["time_s"] < a["time_s"] for c, a in both)
            closer = sum(c["hausdorff_m"] < a["hausdorff_m"] for c, a in both)
            lines.append(
                f"| {results['modes'][mode]['label']} | {role} | {len(c_ok)}/{len(c_all)} vs "
                f"{len(a_ok)}/{len(a_all)} | {_mean_of(c_ok, 'time_s')} vs {_mean_of(a_ok, 'time_s')} | "
                f"{_mean_of(c_ok, 'hausdorff_m')} vs {_mean_of(a_ok, 'hausdorff_m')} | "
                f"{faster}/{len(both)} | {closer}/{len(both)} | "
                f"{_mean_of(c_all, 'roll_deg')} / {_mean_of(c_all, 'pitch_deg')} vs "
                f"{_mean_of(a_all, 'roll_deg')} / {_mean_of(a_all, 'pitch_deg')} |"
            )
    return [*lines, ""]
