"""Does the mobility embedding carry the vehicle? A linear probe of vehicle identity.

The descriptors can only tell vehicles apart if the embedding does. For every window of a dataset (the
served prior's windows: :meth:`vertiakd.prior.PriorEngine.windows`), a multinomial logistic regression
predicts which vehicle drove it from two feature sets:

* ``embedding``: the library's unconditional mobility embedding z^u (d,), which no configuration
  informs (a platform has none);
* ``window``: the window's own transitions without any model, the mean and the standard deviation
  over its L steps of each of the 16 token entries [x_t, u_t, x_{t+1}].

Each probe is scored leaving one world out (trained on the windows of the others), so that it must
recognise the vehicle on terrain it has not seen it on; chance is the held-out world's largest vehicle
share. If the windows' statistics identify the vehicles and the embedding does not, the encoder discards
what the data holds: the experiment is not what limits the library. The same probes of the world,
trained on the other vehicles' windows, say what the embedding keeps instead.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from vertiakd.logs import Log
from vertiakd.prior import PriorEngine
from vertiakd.windows import WindowDataset, encode_windows

FEATURES = ("embedding", "window")


def window_statistics(data: WindowDataset) -> np.ndarray:
    """(M, 32): the mean and the standard deviation over each window's L steps of its 16 tokens."""
    rows = torch.from_numpy(data.rows(np.arange(len(data))))
    tokens = data.tokens[rows].double()  # (M, L, 16)
    return torch.cat([tokens.mean(dim=1), tokens.std(dim=1)], dim=1).numpy()


def probe_features(engine: PriorEngine, logs: Sequence[Log]) -> tuple[dict[str, np.ndarray], WindowDataset]:
    """Both feature sets of every window of ``logs`` (one log per vehicle and world), and the windows."""
    data = engine.windows(logs, None)
    with torch.inference_mode():
        z = encode_windows(engine.models.encoder, data, conditional=False).numpy()
    return {"embedding": z.astype(np.float64), "window": window_statistics(data)}, data


def leave_one_out(
    features: np.ndarray, target: np.ndarray, group: np.ndarray, seed: int = 0
) -> list[dict[str, Any]]:
    """Per group g: the probe of ``target`` trained on the other groups' windows, its accuracy on g's and
    g's chance (its largest target share). ``features`` (M, F), ``target`` and ``group`` (M,) integer
    labels: the vehicle by world, or the world by vehicle."""
    if features.ndim != 2 or target.shape != (len(features),) or group.shape != (len(features),):
        raise ValueError(
            f"features must be (M, F) with (M,) target and group labels, got {features.shape}, "
            f"{target.shape}, {group.shape}"
        )
    if len(np.unique(group)) < 2 or len(np.unique(target)) < 2:
        raise ValueError("the probe needs at least two vehicles and two worlds")
    rows = []
    for g in np.unique(group):
        train, test = group != g, group == g
        if len(np.unique(target[train])) < 2:
            raise ValueError(f"the windows outside group {int(g)} hold only one label to learn")
        probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000, random_state=seed))
        probe.fit(features[train], target[train])
        accuracy = float((probe.predict(features[test]) == target[test]).mean())
        chance = float(np.bincount(target[test]).max() / test.sum())
        rows.append({"held_out": int(g), "windows": int(test.sum()), "accuracy": accuracy, "chance": chance})
    return rows


def probe_study(
    engine: PriorEngine, logs: Sequence[Log], vehicles: Sequence[str] | None = None, seed: int = 0
) -> dict[str, Any]:
    """The study's JSON document over ``logs`` (restricted to the vehicle ids ``vehicles`` when given)."""
    start = time.perf_counter()
    if vehicles:
        known = {str(log.meta.vehicle_id) for log in logs}
        if unknown := sorted(set(vehicles) - known):
            have = ", ".join(sorted(known))
            raise ValueError(f"no log of vehicle(s) {', '.join(unknown)}; the data has {have}")
        logs = [log for log in logs if log.meta.vehicle_id in set(vehicles)]
    features, data = probe_features(engine, logs)
    scores = {k: leave_one_out(features[k], data.vehicle, data.world, seed) for k in FEATURES}
    world_scores = {k: leave_one_out(features[k], data.world, data.vehicle, seed) for k in FEATURES}
    for rows in scores.values():
        for row in rows:
            row["held_out"] = data.world_names[row["held_out"]]
    for rows in world_scores.values():
        for row in rows:
            row["held_out"] = data.vehicle_names[row["held_out"]]
    return {
        "library": engine.version,
        "vehicles": list(data.vehicle_names),
        "worlds": list(data.world_names),
        "windows": len(data),
        "window": data.window,
        "stride": engine.stride,
        "embedding_dim": int(features["embedding"].shape[1]),
        "seed": seed,
        "scores": scores,
        "mean_accuracy": {k: float(np.mean([r["accuracy"] for r in rows])) for k, rows in scores.items()},
        "mean_chance": float(np.mean([r["chance"] for r in scores["window"]])),
        # The world of each window, the probe trained on the other vehicles: what the embedding does keep.
        "world_scores": world_scores,
        "world_mean_accuracy": {
            k: float(np.mean([r["accuracy"] for r in v])) for k, v in world_scores.items()
        },
        "world_mean_chance": float(np.mean([r["chance"] for r in world_scores["window"]])),
        "wall_s": round(time.perf_counter() - start, 1),
    }


def report(doc: dict[str, Any]) -> str:
    """report.md: the setting, then each held-out world's (and vehicle's) accuracy for both feature sets."""
    lines = [
        "# Does the mobility embedding carry the vehicle?",
        "",
        f"Library `{doc['library'][:12]}`; vehicles {', '.join(doc['vehicles'])}; {doc['windows']} windows "
        f"of {doc['window']} steps (stride {doc['stride']}). A logistic regression predicts the vehicle of "
        f"each window, trained on the other worlds' windows, from the unconditional embedding z^u "
        f"({doc['embedding_dim']} dimensions) or from the window's own transitions (the mean and the "
        f"standard deviation of its 16 token entries, no model); and likewise the world, trained on the "
        f"other vehicles' windows. Took {doc['wall_s']:.0f} s.",
        "",
    ]
    for title, key, mean, chance, column in (
        ("The vehicle, trained on the other worlds", "scores", "mean_accuracy", "mean_chance", "world"),
        (
            "The world, trained on the other vehicles",
            "world_scores",
            "world_mean_accuracy",
            "world_mean_chance",
            "vehicle",
        ),
    ):
        lines += [
            f"## {title}",
            "",
            f"| held-out {column} | windows | chance | embedding | window statistics |",
            "|---|---|---|---|---|",
        ]
        for e, w in zip(doc[key]["embedding"], doc[key]["window"], strict=True):
            cells = (
                e["held_out"],
                e["windows"],
                f"{e['chance']:.3f}",
                f"{e['accuracy']:.3f}",
                f"{w['accuracy']:.3f}",
            )
            lines.append("| " + " | ".join(map(str, cells)) + " |")
        lines += [
            f"| mean | | {doc[chance]:.3f} | {doc[mean]['embedding']:.3f} | {doc[mean]['window']:.3f} |",
            "",
        ]
    return "\n".join(lines)


def plot(doc: dict[str, Any], path: Path) -> None:
    """Accuracy per held-out world, embedding against window statistics, with each world's chance."""
    worlds = [r["held_out"] for r in doc["scores"]["window"]]
    x = np.arange(len(worlds))
    fig, ax = plt.subplots(figsize=(1.6 * len(worlds) + 3.0, 3.6), layout="constrained")
    for offset, key, label in ((-0.2, "embedding", "embedding z^u"), (0.2, "window", "window statistics")):
        ax.bar(x + offset, [r["accuracy"] for r in doc["scores"][key]], width=0.4, label=label)
    chance = [r["chance"] for r in doc["scores"]["window"]]
    ax.scatter(x, chance, marker="_", s=900, color="k", zorder=3, label="chance")
    ax.set_xticks(x, worlds)
    ax.set_ylim(0, 1)
    ax.set_xlabel("held-out world")
    ax.set_ylabel("vehicle identified")
    ax.set_title(f"which of {len(doc['vehicles'])} vehicles drove the window", fontsize=10)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
