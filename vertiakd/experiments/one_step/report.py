"""``report.md`` of the one-step study: the MLP beside the zero-motion reference or a Table I run's rows."""

from __future__ import annotations

from typing import Any

COMPONENTS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")  # increment_targets' columns (m, rad)


def _r2(r2: list[float] | None) -> str:
    return "–" if not r2 else ", ".join(f"{r2[i]:.2f}" for i in (0, 1, 5))


def _paired(d: dict[str, float] | None) -> str:
    return "–" if d is None else f"{d['mean']:+.4f} [{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}]"


def render_report(doc: dict[str, Any]) -> str:
    """``report.md``: the MLP beside the zero-motion reference and, with a Table I run, that run's rows."""
    h, early, train = doc["horizon"], doc["early_horizons"], doc["training"]
    first = early[0] if early else h
    split = doc["split"]
    lines = [
        f"# One-step MLP on {doc['data']['vehicle_id']} {doc['data']['config']}: does the basis family "
        "cap the accuracy?",
        "",
        f"Bundle `{doc['bundle']['version'][:12]}`. An MLP ({doc['model']['parameters']} parameters; "
        f"{doc['model']['inputs']}; two SiLU layers of {doc['model']['hidden'][0]}) predicts the increment "
        f"x_{{t+1}} - s0 from x_t, u_t and the terrain at the pose. Trained on "
        f"{split['fit_trajectories']} of the {split['scratch_trajectories']} From Scratch trajectories "
        f"({split['validation_trajectories']} held back for early stopping): best validation loss "
        f"{train['best_val_loss']:.4f} at step "
        f"{train['best_step']} of {train['stopped_at']} (untrained {train['initial_val_loss']:.4f}), "
        f"{train['seconds']:.0f} s"
        + (
            f"; then {train['finetune']['stopped_at']} steps on {train['finetune']['horizon']}-step "
            f"rollouts (validation {train['finetune']['initial_val_loss']:.4f} -> "
            f"{train['finetune']['best_val_loss']:.4f}, best at step {train['finetune']['best_step']})"
            if train["finetune"]
            else ""
        )
        + f". Scored as Table I scores: {h}-step rollouts from the true start of {split['heldout_windows']} "
        "held-out windows with their recorded controls, terrain re-read at the predicted poses; pose MSE "
        "[x, y, z] m², [roll, pitch, yaw] rad².",
        "",
    ]
    header = (
        f"| Model | Pose MSE ± std ({h} steps) | median | first {first} | travel | "
        "one-step R² (dx, dy, dyaw) |"
    )
    rule = "|---|---|---|---|---|---|"
    t1 = doc.get("table1")
    if t1:
        check = t1["same_windows"]
        header += " MLP - model, paired [95%] |"
        rule += "---|"
        lines += [
            f"Table I run `{t1['source']}`: "
            + (
                f"the same {check['windows']['here']} held-out windows (same split seed "
                f"{check['settings_compared']['seed']['here']} and sizes, the same evaluation episodes, its "
                "zero-motion errors reproduced window by window)."
                if check["same"]
                else "**NOT the same held-out windows** ("
                + ", ".join(
                    k
                    for k in (
                        "settings_equal",
                        "window_count_equal",
                        "evaluation_episodes_equal",
                        "zero_motion_reproduced",
                    )
                    if not check[k]
                )
                + " failed): the rows below are not comparable window by window."
            ),
            "",
        ]
    lines += [header, rule]
    mlp = doc["models"]["mlp"]

    def own(m: dict[str, Any], bold: bool = False) -> str:
        p = m["errors"]["pose"]
        mse = f"**{p['mse']:.4f}** ± {p['std']:.4f}" if bold else f"{p['mse']:.4f} ± {p['std']:.4f}"
        return (
            f"| {'**' + m['label'] + '**' if bold else m['label']} | {mse} | {p['median']:.4f} | "
            f"{m['pose_mse_first'][str(first)] if early else p['mse']:.4f} | "
            f"{m['errors']['forward_travel_ratio']:.2f} | {_r2(m['one_step_r2'])} |"
        )

    lines.append(own(mlp, bold=True) + (" – |" if t1 else ""))
    if t1:
        for row in t1["rows"].values():
            lines.append(
                f"| {row['label']} | {row['pose_mse']:.4f} ± {row['pose_std']:.4f} | "
                f"{row['pose_median']:.4f} | "
                f"{row['pose_mse_first'][str(first)] if early else row['pose_mse']:.4f} | "
                f"{row['forward_travel_ratio']:.2f} | {_r2(row['one_step_r2'])} | "
                f"{_paired(row.get('mlp_minus_this'))} |"
            )
        if t1["scratch_mean_over_seeds"] is not None:
            lines += [
                "",
                f"From Scratch, mean of {t1['scratch_seeds']} training seeds: "
                f"{t1['scratch_mean_over_seeds']:.4f}.",
            ]
    else:
        lines.append(own(doc["models"]["zero_motion"]))
    r2 = mlp["one_step_r2"]
    lines += [
        "",
        "MLP one-step R² on the held-out transitions, per component: "
        + ", ".join(f"{c} {v:.3f}" for c, v in zip(COMPONENTS, r2, strict=True))
        + "; on its validation trajectories: "
        + ", ".join(f"{c} {v:.3f}" for c, v in zip(COMPONENTS, train["validation_one_step_r2"], strict=True))
        + ".",
        "",
        f"Wall time {doc['wall_s']['total']:.0f} s. Every number in `one_step.json`.",
        "",
    ]
    return "\n".join(lines)
