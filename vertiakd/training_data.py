"""What training and the evaluations build from fleet logs for the models: terrain features, the
windows of the mobility encoder, the per-row inputs and descriptor groups of the function encoder, the
terrain re-read at predicted poses, and the refinement of each descriptor's coefficients.

:func:`vertiakd.pipeline.train`'s stages call these; Tables I and III and the benchmarks build the same
inputs for novel vehicles with them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vertiakd.autoencoder import TerrainEncoder, normalize_patches
from vertiakd.config import CoefficientsConfig, Preset
from vertiakd.fe_training import TrajectorySegments, refine_coefficients
from vertiakd.function_encoder import TerrainConditionedBasis, TerrainMaps, WorldTerrainFn, with_history
from vertiakd.logs import Log
from vertiakd.patches import GridMap, GridStack
from vertiakd.windows import WindowDataset

MAX_SEGMENTS_PER_DESCRIPTOR = 2000  # caps the function encoder's in-memory terrain features per group


# --- Terrain features -----------------------------------------------------------------------------


def log_features(encoder: TerrainEncoder, logs: Sequence[Log]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per log, the (elev, sem) feature maps (N_i, C, H, W) of its recorded patches."""
    out = []
    for log in logs:
        f = encoder.embed_raw(log.elev_patch, log.rgb_patch)
        out.append((f.elev, f.sem))
    return out


class MapTerrain:
    """``terrain_fn(world_ids, poses)``: re-crop patches at (predicted) poses from the world maps and
    encode them with the terrain autoencoders, as the paper does during rollouts (Sec. IV-C)."""

    def __init__(self, encoder: TerrainEncoder, maps: dict[str, GridMap], patch_size: int, resolution: float):
        self.encoder = encoder
        self.maps = maps
        self.patch_size = patch_size
        self.resolution = resolution
        self._index = {name: i for i, name in enumerate(maps)}
        self._stack = GridStack(list(maps.values()))  # refuses an empty set of maps

    @torch.no_grad()
    def __call__(self, world_ids: Sequence[str], poses: torch.Tensor) -> TerrainMaps:
        """world_ids (N,), poses (N, 6) -> (elev, sem) features (N, C, H, W)."""
        if len(world_ids) != poses.shape[0]:
            raise ValueError(f"{len(world_ids)} world ids for {poses.shape[0]} poses")
        unknown = sorted(set(world_ids) - set(self._index))
        if unknown:
            raise KeyError(f"no terrain map for world {unknown[0]!r}")
        world = torch.tensor([self._index[w] for w in world_ids], dtype=torch.long)
        e, rgb = self._stack.crop(world, poses.detach(), self.patch_size, self.resolution)
        # One encoder call for every world's patches: on the CPU a rollout step's few dozen patches cost
        # per call, not per patch.
        scale = self.encoder.elevation_scale
        f = self.encoder(normalize_patches(e, "elevation", scale), normalize_patches(rgb, "rgb", scale))
        return f.elev, f.sem


# --- Segments for the function encoder ------------------------------------------------------------


@dataclass(frozen=True)
class Rows:
    """All logs' transitions concatenated in WindowDataset row order."""

    x: torch.Tensor  # (N, 8 + 2H) the basis' state inputs (function_encoder.with_history)
    u: torch.Tensor  # (N, 2)
    x_next: torch.Tensor  # (N, 6)
    pose: torch.Tensor  # (N, 6)
    elev: torch.Tensor  # (N, C, H, W)
    sem: torch.Tensor  # (N, C, H, W)
    world: tuple[str, ...]  # (N,) world id of each row

    @classmethod
    def build(
        cls, logs: Sequence[Log], feats: Sequence[tuple[torch.Tensor, torch.Tensor]], history: int
    ) -> Rows:
        """Rows of ``logs`` with their terrain features, each x_t with the change of its rates over
        ``history`` earlier steps of its own log episode (function_encoder.with_history)."""

        def cat(name: str) -> torch.Tensor:
            return torch.from_numpy(np.concatenate([getattr(log, name) for log in logs])).float()

        world = tuple(w for log in logs for w in [log.meta.world_id] * len(log))
        x = [
            with_history(torch.from_numpy(log.x).float(), torch.from_numpy(log.episode), history)
            for log in logs
        ]
        return cls(
            x=torch.cat(x),
            u=cat("u"),
            x_next=cat("x_next"),
            pose=torch.from_numpy(np.concatenate([log.pose for log in logs])).float(),
            elev=torch.cat([f[0] for f in feats]),
            sem=torch.cat([f[1] for f in feats]),
            world=world,
        )

    def segments(self, starts: np.ndarray, length: int) -> TrajectorySegments:
        """Segments of ``length`` rows from each start (M,)."""
        idx = torch.from_numpy(starts[:, None] + np.arange(length))
        return TrajectorySegments(
            x=self.x[idx],
            u=self.u[idx],
            x_next=self.x_next[idx],
            poses=self.pose[idx],
            world_ids=tuple(self.world[int(s)] for s in starts),
            elev=self.elev[idx],
            sem=self.sem[idx],
        )


def chunk_starts(window_starts: np.ndarray, window: int, length: int) -> np.ndarray:
    """Non-overlapping segment starts of ``length`` inside each window of ``window`` rows."""
    offsets = np.arange(0, window - length + 1, length)
    return (window_starts[:, None] + offsets).reshape(-1)


def descriptor_groups(
    rows: Rows, starts: np.ndarray, labels: np.ndarray, window: int, length: int, seed: int
) -> dict[str, TrajectorySegments]:
    """Each descriptor's training segments: its windows cut into segments of ``length`` (capped)."""
    rng = np.random.default_rng(seed)
    groups = {}
    for k in np.unique(labels):
        seg = chunk_starts(starts[labels == k], window, length)
        if len(seg) > MAX_SEGMENTS_PER_DESCRIPTOR:
            seg = np.sort(rng.choice(seg, MAX_SEGMENTS_PER_DESCRIPTOR, replace=False))
        groups[str(int(k))] = rows.segments(seg, length)
    return groups


def refine_on_windows(
    basis: TerrainConditionedBasis,
    alpha0: torch.Tensor,
    rows: Rows,
    starts: np.ndarray,
    length: int,
    terrain_fn: WorldTerrainFn,
    cfg: CoefficientsConfig,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """alpha0 (K_b,) refined (:func:`vertiakd.fe_training.refine_coefficients`) on rollouts of
    ``cfg.refine_horizon`` steps: up to ``cfg.refine_trajectories`` of the windows of ``length`` rows at
    ``starts`` (N,), drawn by ``rng``, each cut into non-overlapping segments of that many steps.

    Returns the refined alpha (K_b,) and the windows and segments used with the rollout pose MSE before
    and after (m^2, rad^2).
    """
    if len(starts) == 0:
        raise ValueError("refining coefficients needs at least one window")
    if not 1 <= cfg.refine_horizon <= length:
        raise ValueError(
            f"coefficients.refine_horizon must be in [1, {length}] (the window), got {cfg.refine_horizon}"
        )
    if len(starts) > cfg.refine_trajectories:
        starts = np.sort(rng.choice(starts, cfg.refine_trajectories, replace=False))
    segments = chunk_starts(starts, length, cfg.refine_horizon)
    alpha, losses = refine_coefficients(
        basis,
        alpha0,
        rows.segments(segments, cfg.refine_horizon),
        terrain_fn,
        cfg.refine_steps,
        cfg.refine_lr,
        cfg.refine_terrain_every,
    )
    return alpha, {
        "windows": len(starts),
        "segments": len(segments),
        "pose_mse_eqn2": losses[0],
        "pose_mse_refined": min(losses),
    }


def descriptor_coefficients(
    basis: TerrainConditionedBasis,
    alphas: torch.Tensor,
    rows: Rows,
    starts: np.ndarray,
    labels: np.ndarray,
    window: int,
    terrain_fn: WorldTerrainFn,
    cfg: CoefficientsConfig,
    seed: int,
    on_done: Callable[[int], None] | None = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """The coefficient library: every descriptor's Eqn. 2 alpha*_k (K, K_b) refined on its own windows of
    ``window`` rows (starts (N,) with descriptor labels (N,)) by :func:`refine_on_windows`.

    Returns the refined alphas (K, K_b) and, per descriptor, what :func:`refine_on_windows` reports.
    """
    if alphas.ndim != 2 or starts.shape != labels.shape:
        raise ValueError(
            f"need alphas (K, K_b) and starts, labels (N,); got {tuple(alphas.shape)}, "
            f"{starts.shape} and {labels.shape}"
        )
    rng = np.random.default_rng(seed)
    refined, meta = [], {}
    for k in range(alphas.shape[0]):
        if not (labels == k).any():
            raise ValueError(f"descriptor {k} holds no window to refine its coefficients on")
        alpha, meta[str(k)] = refine_on_windows(
            basis, alphas[k], rows, starts[labels == k], window, terrain_fn, cfg, rng
        )
        refined.append(alpha)
        if on_done is not None:
            on_done(k + 1)
    return torch.stack(refined), meta


def training_windows(
    logs: Sequence[Log], feats: Sequence[tuple[torch.Tensor, torch.Tensor]], cfg: Preset
) -> WindowDataset:
    """The fleet's windows of L transitions with their terrain embeddings e_t (stride from the preset)."""
    vectors = [torch.cat([e.flatten(1), s.flatten(1)], dim=1) for e, s in feats]
    return WindowDataset.from_logs(logs, vectors, cfg.encoder.window, cfg.descriptors.window_stride)
