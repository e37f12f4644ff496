"""The training pipeline: fleet dataset -> bundle, one resumable stage at a time.

Stages (each checkpointed under ``<out>/stages`` with a key that hashes the preset, the dataset manifest
and the previous stage's key, so a rerun skips every stage whose inputs did not change):

1. ``autoencoders``: elevation and RGB autoencoders on every recorded patch (Sec. IV-A).
2. ``encoder``: the mobility encoder on windows of L transitions with terrain-aware triplets (III-B).
3. ``descriptors``: PCA + KMeans of the training windows' embeddings, SWD calibration (III-C).
4. ``function_encoder``: the terrain-conditioned basis trained per descriptor group (III-D, IV-C), then
   each descriptor's alpha*_k by Eqn. 2.
5. ``coefficients``: the coefficient library: each alpha*_k refined on 16-step rollouts (the function
   encoder's training horizon) of its descriptor's windows, the basis frozen
   (:func:`descriptor_coefficients`).

:func:`train` writes the bundle (``<out>/bundle``) that the server and the client load through
:class:`TrainedModels`.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from safetensors.torch import load_file, save_file

from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder, normalize_patches, train_autoencoder
from vertiakd.bundle import Bundle, BundleManifest
from vertiakd.config import CoefficientsConfig, Preset
from vertiakd.dataset import Dataset, content_sha256
from vertiakd.descriptors import Descriptors
from vertiakd.function_encoder import (
    TerrainConditionedBasis,
    TerrainMaps,
    TrajectorySegments,
    WorldTerrainFn,
    fit_coefficients,
    refine_coefficients,
    train_function_encoder,
    with_history,
)
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.mobility import MobilityEncoder
from vertiakd.patches import GridMap, GridStack
from vertiakd.triplets import train_mobility_encoder
from vertiakd.windows import WindowDataset, encode_windows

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
    """alpha0 (K_b,) refined (:func:`vertiakd.function_encoder.refine_coefficients`) on rollouts of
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


# --- Stage checkpoints -----------------------------------------------------------------------------


class Checkpoints:
    """``<root>/<stage>.safetensors`` + ``<stage>.json``, valid only for the matching key."""

    def __init__(self, root: Path):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def load(self, stage: str, key: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        meta_path, tensor_path = self.root / f"{stage}.json", self.root / f"{stage}.safetensors"
        if not (meta_path.is_file() and tensor_path.is_file()):
            return None
        meta = json.loads(meta_path.read_text())
        if meta.get("key") != key:
            return None
        return load_file(tensor_path), meta

    def save(self, stage: str, key: str, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        # Tensors first, metadata (holding the key) last: a stage interrupted between the two reruns.
        tmp = self.root / f".{stage}.safetensors.tmp"
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp)
        os.replace(tmp, self.root / f"{stage}.safetensors")
        tmp_meta = self.root / f".{stage}.json.tmp"
        tmp_meta.write_text(json.dumps({**meta, "key": key}, indent=1))
        os.replace(tmp_meta, self.root / f"{stage}.json")


def _key(*parts: str) -> str:
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def _prefixed(prefix: str, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v for k, v in tensors.items()}


def _unprefixed(prefix: str, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    p = f"{prefix}."
    return {k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)}


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


# --- The pipeline ------------------------------------------------------------------------------


@dataclass
class TrainReport:
    bundle: Path
    manifest: BundleManifest
    stage_seconds: dict[str, float]  # wall time of every stage (0 when reused from a checkpoint)
    reused: list[str]  # stages loaded from checkpoints


def progress_display(console: Console | None) -> Progress:
    """The rich progress display of long jobs (training, evaluations); silent when ``console`` is None."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
    )


@contextmanager
def _timed(seconds: dict[str, float], stage: str) -> Iterator[None]:
    start = time.perf_counter()
    yield
    seconds[stage] = round(time.perf_counter() - start, 2)


def training_windows(
    logs: Sequence[Log], feats: Sequence[tuple[torch.Tensor, torch.Tensor]], cfg: Preset
) -> WindowDataset:
    """The fleet's windows of L transitions with their terrain embeddings e_t (stride from the preset)."""
    vectors = [torch.cat([e.flatten(1), s.flatten(1)], dim=1) for e, s in feats]
    return WindowDataset.from_logs(logs, vectors, cfg.encoder.window, cfg.descriptors.window_stride)


def _autoencoder_tensors(elev_ae: ConvAutoencoder, rgb_ae: ConvAutoencoder) -> dict[str, torch.Tensor]:
    """The autoencoders stage's checkpoint tensors."""
    return _prefixed("elev", elev_ae.state_dict()) | _prefixed("rgb", rgb_ae.state_dict())


def _descriptor_checkpoint(descriptors: Descriptors) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The descriptors stage's checkpoint: its arrays as tensors and its metadata."""
    arrays, meta = descriptors.to_arrays()
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}, {"meta": meta}


REUSABLE_STAGES = ("autoencoders", "encoder", "descriptors")  # what a bundle holds the whole result of
STAGE_SECTIONS = ("patch", "autoencoder", "encoder", "descriptors")  # preset sections those depend on


def seed_stages(
    ckpt: Checkpoints, keys: Mapping[str, str], bundle: Bundle, cfg: Preset, data_key: str
) -> None:
    """Write the checkpoints of :data:`REUSABLE_STAGES` from an earlier bundle under the current ``keys``.

    Allowed only when the bundle was trained on the same dataset with the same seed and the same settings
    of those stages, so that the stages' inputs are the ones the keys stand for: a later stage (the
    function encoder, the coefficients) can then be retrained alone, against the very descriptors the
    bundle was made with, on any machine (a retrain from scratch on another CPU rounds differently from
    the autoencoders on). Raises a ValueError naming the first thing that differs."""
    models = TrainedModels.from_bundle(bundle)
    prov, old = bundle.manifest.provenance, models.preset
    checks = [
        ("dataset", prov.get("dataset_sha256"), data_key),
        ("seed", prov.get("seed"), cfg.seed),
        *((section, getattr(old, section), getattr(cfg, section)) for section in STAGE_SECTIONS),
    ]
    for name, theirs, ours in checks:
        if theirs != ours:
            detail = f" ({theirs} != {ours})" if name in ("dataset", "seed") else " settings"
            raise ValueError(
                f"bundle {bundle.version[:12]} cannot seed the stages: its {name}{detail} differ"
            )
    metrics = bundle.manifest.metrics
    seeded = {
        "autoencoders": (_autoencoder_tensors(*models.autoencoders), dict(metrics.get("autoencoders", {}))),
        "encoder": (models.encoder.state_dict(), dict(metrics.get("encoder", {}))),
        "descriptors": _descriptor_checkpoint(models.descriptors),
    }
    for stage in REUSABLE_STAGES:
        tensors, meta = seeded[stage]
        ckpt.save(stage, keys[stage], tensors, {**meta, "seeded_from": bundle.version})


def train(
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    cfg: Preset,
    *,
    console: Console | None = None,
    extra_provenance: dict[str, Any] | None = None,
    reuse: Bundle | None = None,
) -> TrainReport:
    """Run every stage on the dataset at ``data_dir`` and write ``<out_dir>/bundle``.

    ``reuse``: an earlier bundle whose autoencoders, mobility encoder and descriptors stand in for those
    stages (:func:`seed_stages`); the function encoder and the coefficients are trained."""
    dataset = Dataset.load(data_dir)
    if dataset.manifest.patch_size != cfg.patch.size:
        raise ValueError(
            f"dataset patches are {dataset.manifest.patch_size} px but preset {cfg.name!r} uses "
            f"{cfg.patch.size} px; collect with the same preset"
        )
    out = Path(out_dir)
    ckpt = Checkpoints(out / "stages")
    data_key = content_sha256(data_dir)
    seconds: dict[str, float] = {}
    reused: list[str] = []
    logs = dataset.logs
    seed = cfg.seed
    progress_cm = progress_display(console)
    stage_keys = {
        "autoencoders": _key(
            "autoencoders",
            cfg.patch.model_dump_json(),
            cfg.autoencoder.model_dump_json(),
            str(seed),
            data_key,
        )
    }
    # The encoder reads only the window stride of the descriptor settings (training_windows): another K
    # range or SWD setting refits the descriptors on the same encoder.
    stage_keys["encoder"] = _key(
        "encoder",
        stage_keys["autoencoders"],
        cfg.encoder.model_dump_json(),
        str(cfg.descriptors.window_stride),
    )
    stage_keys["descriptors"] = _key("descriptors", stage_keys["encoder"], cfg.descriptors.model_dump_json())
    if reuse is not None:
        seed_stages(ckpt, stage_keys, reuse, cfg, data_key)
    with progress_cm as progress:
        prog = progress if console is not None else None

        # 1. terrain autoencoders
        key = stage_keys["autoencoders"]
        elev_ae = ConvAutoencoder("elevation", cfg.patch.size, cfg.autoencoder)
        rgb_ae = ConvAutoencoder("rgb", cfg.patch.size, cfg.autoencoder)
        with _timed(seconds, "autoencoders"):
            hit = ckpt.load("autoencoders", key)
            if hit is None:
                elev_patches = np.concatenate([log.elev_patch for log in logs])
                rgb_patches = np.concatenate([log.rgb_patch for log in logs])
                elev_ae, elev_hist = train_autoencoder(
                    elev_patches, "elevation", cfg.autoencoder, cfg.patch, seed=seed, progress=prog
                )
                rgb_ae, rgb_hist = train_autoencoder(
                    rgb_patches, "rgb", cfg.autoencoder, cfg.patch, seed=seed + 1, progress=prog
                )
                ae_meta = {"elevation_mse": elev_hist[-1], "rgb_mse": rgb_hist[-1]}
                ckpt.save("autoencoders", key, _autoencoder_tensors(elev_ae, rgb_ae), ae_meta)
            else:
                tensors, ae_meta = hit
                elev_ae.load_state_dict(_unprefixed("elev", tensors))
                rgb_ae.load_state_dict(_unprefixed("rgb", tensors))
                reused.append("autoencoders")
        elev_ae.eval()
        rgb_ae.eval()
        terrain = TerrainEncoder(elev_ae, rgb_ae, cfg.patch.elevation_scale)
        with _timed(seconds, "terrain_features"):
            feats = log_features(terrain, logs)
        windows = training_windows(logs, feats, cfg)

        # 2. mobility encoder
        key = stage_keys["encoder"]
        encoder = MobilityEncoder(cfg.encoder, windows.terrain_dim)
        train_w, val_w = windows.split(cfg.encoder.val_fraction, seed)
        with _timed(seconds, "encoder"):
            hit = ckpt.load("encoder", key)
            if hit is None:
                result = train_mobility_encoder(train_w, cfg.encoder, seed=seed, val=val_w, progress=prog)
                encoder = result.model
                enc_meta = {
                    "best_iteration": result.best_iteration,
                    "stopped_early": result.stopped_early,
                    "iterations": len(result.history),
                    "separation": [list(e) for e in result.evaluations],
                    "final_loss": result.history[-1]["loss"] if result.history else None,
                }
                ckpt.save("encoder", key, encoder.state_dict(), enc_meta)
            else:
                tensors, enc_meta = hit
                encoder.load_state_dict(tensors)
                reused.append("encoder")
        encoder.eval()

        # 3. descriptors
        key = stage_keys["descriptors"]
        with _timed(seconds, "descriptors"):
            hit = ckpt.load("descriptors", key)
            if hit is None:
                z_c = encode_windows(encoder, train_w, conditional=True).numpy()
                z_u = encode_windows(encoder, train_w, conditional=False).numpy()
                held = (
                    encode_windows(encoder, val_w, conditional=True).numpy(),
                    encode_windows(encoder, val_w, conditional=False).numpy(),
                    val_w.window_episode,
                )
                descriptors = Descriptors.fit(
                    z_c,
                    z_u,
                    train_w.vehicle,
                    train_w.world,
                    cfg.descriptors,
                    seed=seed,
                    vehicle_names=windows.vehicle_names,
                    world_names=windows.world_names,
                    heldout=held,
                    progress=prog,
                )
                ckpt.save("descriptors", key, *_descriptor_checkpoint(descriptors))
            else:
                tensors, saved = hit
                descriptors = Descriptors.from_arrays(
                    {k: v.numpy() for k, v in tensors.items()}, saved["meta"]
                )
                reused.append("descriptors")

        # 4. function encoder and the coefficient library
        key = _key("function_encoder", key, cfg.function_encoder.model_dump_json())
        rows = Rows.build(logs, feats, cfg.function_encoder.history)
        groups = descriptor_groups(
            rows,
            train_w.starts,
            descriptors.arrays["labels"],
            cfg.encoder.window,
            cfg.function_encoder.rollout_steps,
            seed,
        )
        map_terrain = MapTerrain(terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
        basis = TerrainConditionedBasis.from_config(cfg.function_encoder, terrain.feature_shape)
        with _timed(seconds, "function_encoder"):
            hit = ckpt.load("function_encoder", key)
            if hit is None:
                task = (
                    progress.add_task("function encoder", total=cfg.function_encoder.steps) if prog else None
                )

                def on_step(done: int, total: int, loss: float) -> None:
                    if task is not None:
                        progress.update(task, completed=done, description=f"function encoder loss {loss:.4f}")

                # A descriptor with fewer segments than one training draw still gets its alpha*_k below.
                trainable = {
                    k: g for k, g in groups.items() if len(g) >= cfg.function_encoder.traj_per_descriptor
                }
                if not trainable:
                    raise ValueError(
                        f"no descriptor holds {cfg.function_encoder.traj_per_descriptor} segments of "
                        f"{cfg.function_encoder.rollout_steps} steps: collect more data"
                    )
                trained = train_function_encoder(
                    trainable,
                    map_terrain,
                    cfg.function_encoder,
                    seed + cfg.function_encoder.seed_offset,
                    on_step,
                )
                basis = trained.basis
                fe_meta = {
                    "final_loss": trained.losses[-1],
                    "first_loss": trained.losses[0],
                    "trained_descriptors": sorted(trainable),
                }
                alphas = torch.stack(
                    [
                        fit_coefficients(basis, groups[str(k)], cfg.function_encoder.ridge_lambda)
                        for k in range(descriptors.k)
                    ]
                )
                ckpt.save(
                    "function_encoder",
                    key,
                    _prefixed("basis", basis.state_dict()) | {"alphas": alphas},
                    fe_meta,
                )
            else:
                tensors, fe_meta = hit
                basis.load_state_dict(_unprefixed("basis", tensors))
                alphas = tensors["alphas"]
                reused.append("function_encoder")
        basis.eval()

        # 5. the coefficient library
        key = _key("coefficients", key, cfg.coefficients.model_dump_json())
        with _timed(seconds, "coefficients"):
            hit = ckpt.load("coefficients", key)
            if hit is None:
                task = progress.add_task("coefficients", total=descriptors.k) if prog else None
                alphas, coef_meta = descriptor_coefficients(
                    basis,
                    alphas,
                    rows,
                    train_w.starts,
                    descriptors.arrays["labels"],
                    cfg.encoder.window,
                    map_terrain,
                    cfg.coefficients,
                    seed,
                    None if task is None else lambda done: progress.update(task, completed=done),
                )
                ckpt.save("coefficients", key, {"alphas": alphas}, coef_meta)
            else:
                tensors, coef_meta = hit
                alphas = tensors["alphas"]
                reused.append("coefficients")

    sizes = torch.from_numpy(descriptors.sizes).to(alphas)
    models = TrainedModels(
        preset=cfg,
        terrain=terrain,
        autoencoders=(elev_ae, rgb_ae),
        encoder=encoder,
        descriptors=descriptors,
        basis=basis,
        alphas=alphas,
        fleet_alpha=(sizes[:, None] * alphas).sum(0) / sizes.sum(),
    )
    provenance = {
        "commit": git_commit(),
        "seed": seed,
        "config_digest": cfg.digest,
        "dataset_sha256": data_key,
        "simulator": dataset.manifest.simulator,
        "vehicles": {v.vehicle_id: v.config.label() for v in dataset.manifest.vehicles},
        "worlds": [w.world_id for w in dataset.manifest.worlds],
        **({"stages_from": {stage: reuse.version for stage in REUSABLE_STAGES}} if reuse else {}),
        **(extra_provenance or {}),
    }
    metrics = {
        "stage_seconds": seconds,
        "autoencoders": ae_meta,
        "encoder": enc_meta,
        "function_encoder": fe_meta,
        "coefficients": coef_meta,
        "descriptors": {"k": descriptors.k, "sizes": descriptors.sizes.tolist()},
        "windows": {"train": len(train_w), "heldout": len(val_w)},
    }
    manifest = models.write(out / "bundle", provenance, metrics)
    return TrainReport(out / "bundle", manifest, seconds, reused)
