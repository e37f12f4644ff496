"""The client's cheap terrain conditioning against training's exact one, on recorded drives.

MPPI reads terrain tokens from a :class:`client.dynamics.TerrainField`: the local map the vehicle
publishes, encoded once in ``yaw_bins`` orientations. Training re-crops a patch from the world map at
every predicted pose and re-encodes it (:class:`vertiakd.training_data.MapTerrain`). For W windows of T = 20
steps (the MPPI horizon) drawn from the dataset's logs, both roll the function encoder out from the true
start with the recorded controls (the library's fleet-mean alpha); the field is built from the local map
the vehicle process would publish at the window's start (:class:`sim.node.LocalMapper`).

Figures, medians over the windows: the distance (m) between the two predicted positions after 1 step
and after T, for yaw_bins = 1, 2, 4 and 8, beside the model's own error (exact terrain against the
recorded truth) after 1 and T steps, and their ratio at T: where it is small, the approximation costs
little next to what the model gets wrong anyway.

Library and data: ``$VERTIAKD_BENCH_BUNDLE`` (default ``runs/quick/bundle``) and ``$VERTIAKD_BENCH_DATA``
(default ``runs/quick/data``, the dataset it was trained on).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.server import BUNDLE_ENV, DEFAULT_BUNDLE
from client.dynamics import FunctionEncoderDynamics
from sim.node import LocalMapper
from vertiakd.bundle import Bundle
from vertiakd.dataset import Dataset
from vertiakd.frames import compose
from vertiakd.function_encoder import rollout, with_history
from vertiakd.library import TrainedModels
from vertiakd.patches import GridMap
from vertiakd.training_data import MapTerrain

DATA_ENV = "VERTIAKD_BENCH_DATA"
DEFAULT_DATA = Path("runs/quick/data")
HORIZON = 20
WINDOWS = 128
YAW_BINS = (1, 2, 4, 8)


def _windows(dataset: Dataset, n: int, seed: int) -> list[tuple[int, int]]:
    """(log index, first row) of ``n`` random windows of HORIZON transitions inside one episode."""
    candidates = [(i, int(s)) for i, log in enumerate(dataset.logs) for s in log.window_starts(HORIZON, 5)]
    rng = np.random.default_rng(seed)
    return [candidates[k] for k in rng.choice(len(candidates), size=min(n, len(candidates)), replace=False)]


def _median(a: np.ndarray) -> float:
    return round(float(np.median(a)), 4)


def run(seed: int = 0) -> dict[str, Any]:
    bundle = Path(os.environ.get(BUNDLE_ENV, DEFAULT_BUNDLE))
    data = Path(os.environ.get(DATA_ENV, DEFAULT_DATA))
    models = TrainedModels.from_bundle(Bundle.open(bundle))
    dataset = Dataset.load(data)
    patch = models.preset.patch
    alpha = models.fleet_alpha.float()
    exact_terrain = MapTerrain(models.terrain, dataset.maps, patch.size, patch.resolution)
    mappers = {w: LocalMapper(g, patch.resolution, patch.local_map_size) for w, g in dataset.maps.items()}
    picked = _windows(dataset, WINDOWS, seed)

    def rows(name: str) -> torch.Tensor:
        return torch.stack(
            [torch.from_numpy(getattr(dataset.logs[i], name)[s : s + HORIZON]).float() for i, s in picked]
        )

    inputs = {  # (T, 8 + 2H) of every picked log, once
        i: with_history(
            torch.from_numpy(dataset.logs[i].x).float(),
            torch.from_numpy(dataset.logs[i].episode),
            models.basis.history,
        )
        for i in {i for i, _ in picked}
    }
    x = torch.stack([inputs[i][s : s + HORIZON] for i, s in picked])
    u, x_next, poses = rows("u"), rows("x_next"), rows("pose")
    worlds = [dataset.logs[i].meta.world_id for i, _ in picked]
    truth = compose(poses, x_next)[..., :2]  # (W, T, 2) true positions after each step
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            exact = rollout(models.basis, alpha, x[:, 0], poses[:, 0], u, lambda p: exact_terrain(worlds, p))
            exact_xy = exact.poses[:, 1:, :2]
            out: dict[str, Any] = {"windows": len(picked), "horizon": HORIZON, "bundle": str(bundle)}
            model_error = (exact_xy - truth).norm(dim=-1).numpy()
            out["model_error_m"] = {
                "step_1": _median(model_error[:, 0]),
                f"step_{HORIZON}": _median(model_error[:, -1]),
            }
            for bins in YAW_BINS:
                dynamics = FunctionEncoderDynamics(
                    models.basis, models.terrain, patch, alpha, yaw_bins=bins, trace=False
                )
                field_xy = []
                for w, world in enumerate(worlds):
                    elevation, rgb, origin = mappers[world].window(
                        float(poses[w, 0, 0]), float(poses[w, 0, 1])
                    )
                    dynamics.set_map(
                        GridMap.from_arrays(elevation, rgb, origin, patch.resolution), poses[w, 0]
                    )
                    state = dynamics.pack(poses[w, 0], x[w, 0])[None]
                    path = []
                    for t in range(HORIZON):
                        state = dynamics(state, u[w, t][None], t)
                        path.append(state[0, :2])
                    field_xy.append(torch.stack(path))
                difference = (torch.stack(field_xy) - exact_xy).norm(dim=-1).numpy()
                out[f"yaw_bins={bins}"] = {
                    "difference_m": {
                        "step_1": _median(difference[:, 0]),
                        f"step_{HORIZON}": _median(difference[:, -1]),
                    },
                    "ratio_to_model_error": round(
                        float(np.median(difference[:, -1]) / np.median(model_error[:, -1])), 3
                    ),
                }
    finally:
        torch.set_num_threads(threads)
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
