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

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder, train_autoencoder
from vertiakd.bundle import Bundle, BundleManifest
from vertiakd.checkpoints import (
    REUSABLE_STAGES,
    Checkpoints,
    _autoencoder_tensors,
    _descriptor_checkpoint,
    _key,
    _prefixed,
    _unprefixed,
    git_commit,
    seed_stages,
)
from vertiakd.config import Preset
from vertiakd.dataset import Dataset, content_sha256
from vertiakd.descriptors import Descriptors
from vertiakd.devices import check_precision
from vertiakd.distributed import barrier, is_main, world
from vertiakd.fe_training import fit_coefficients, train_function_encoder
from vertiakd.function_encoder import TerrainConditionedBasis
from vertiakd.library import TrainedModels
from vertiakd.logs import RowsOf
from vertiakd.mobility import MobilityEncoder
from vertiakd.training_data import (
    MapTerrain,
    Rows,
    descriptor_coefficients,
    descriptor_groups,
    log_features,
    training_windows,
)
from vertiakd.triplets import train_mobility_encoder
from vertiakd.windows import WindowDataset, encode_windows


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


@dataclass
class _Run:
    """One training run: its inputs, and what each stage hands to the next."""

    cfg: Preset
    dataset: Dataset
    progress: Progress
    prog: Progress | None  # the display when there is a console (stages add tasks to it)
    device: torch.device  # where the training steps run; every model is handed on on the CPU
    precision: str  # fp32 or bf16 (vertiakd.devices.autocast)
    seconds: dict[str, float] = field(default_factory=dict)
    meta: dict[str, dict[str, Any]] = field(default_factory=dict)  # each stage's checkpoint metadata
    # autoencoders
    elev_ae: ConvAutoencoder | None = None
    rgb_ae: ConvAutoencoder | None = None
    terrain: TerrainEncoder | None = None
    feats: list[tuple[torch.Tensor, torch.Tensor]] | None = None
    windows: WindowDataset | None = None
    # encoder
    encoder: MobilityEncoder | None = None
    train_w: WindowDataset | None = None
    val_w: WindowDataset | None = None
    # descriptors
    descriptors: Descriptors | None = None
    # function encoder and coefficients
    rows: Rows | None = None
    groups: dict[str, Any] | None = None
    map_terrain: MapTerrain | None = None
    basis: TerrainConditionedBasis | None = None
    alphas: torch.Tensor | None = None


Checkpoint = tuple[dict[str, torch.Tensor], dict[str, Any]]


@dataclass(frozen=True)
class Stage:
    """One resumable step of :func:`train`.

    ``key(cfg, previous, data_key)`` hashes what the stage reads (the previous stage's key chains them);
    ``prepare`` builds what both paths need, ``compute`` trains and returns the checkpoint, ``restore``
    loads one, ``finish`` hands the result on. Only ``compute`` or ``restore`` (with the checkpoint
    lookup) counts in the stage's wall time."""

    name: str
    key: Callable[[Preset, str, str], str]
    compute: Callable[[_Run], Checkpoint]
    restore: Callable[[_Run, dict[str, torch.Tensor], dict[str, Any]], None]
    prepare: Callable[[_Run], None] = lambda run: None
    finish: Callable[[_Run], None] = lambda run: None
    # Under torchrun: every process trains it together (vertiakd.distributed); otherwise process 0 alone.
    distributed: bool = False


def _need(value: Any, what: str) -> Any:
    if value is None:  # a stage ran out of order: a bug, not bad input
        raise RuntimeError(f"training stage input {what} is missing")
    return value


# 1. terrain autoencoders
def _ae_prepare(run: _Run) -> None:
    run.elev_ae = ConvAutoencoder("elevation", run.cfg.patch.size, run.cfg.autoencoder)
    run.rgb_ae = ConvAutoencoder("rgb", run.cfg.patch.size, run.cfg.autoencoder)


def _ae_compute(run: _Run) -> Checkpoint:
    cfg, logs = run.cfg, run.dataset.logs
    # Every log's patches as one array, without a copy: each step gathers only its batch's rows.
    elev_patches = RowsOf([log.elev_patch for log in logs])
    rgb_patches = RowsOf([log.rgb_patch for log in logs])
    run.elev_ae, elev_hist = train_autoencoder(
        elev_patches,
        "elevation",
        cfg.autoencoder,
        cfg.patch,
        seed=cfg.seed,
        progress=run.prog,
        device=run.device,
        precision=run.precision,
    )
    run.rgb_ae, rgb_hist = train_autoencoder(
        rgb_patches,
        "rgb",
        cfg.autoencoder,
        cfg.patch,
        seed=cfg.seed + 1,
        progress=run.prog,
        device=run.device,
        precision=run.precision,
    )
    meta = {"elevation_mse": elev_hist[-1], "rgb_mse": rgb_hist[-1]}
    return _autoencoder_tensors(run.elev_ae, run.rgb_ae), meta


def _ae_restore(run: _Run, tensors: dict[str, torch.Tensor], _meta: dict[str, Any]) -> None:
    _need(run.elev_ae, "elevation autoencoder").load_state_dict(_unprefixed("elev", tensors))
    _need(run.rgb_ae, "RGB autoencoder").load_state_dict(_unprefixed("rgb", tensors))


def _ae_finish(run: _Run) -> None:
    elev_ae, rgb_ae = _need(run.elev_ae, "elevation autoencoder"), _need(run.rgb_ae, "RGB autoencoder")
    elev_ae.eval()
    rgb_ae.eval()
    run.terrain = TerrainEncoder(elev_ae, rgb_ae, run.cfg.patch.elevation_scale)
    with _timed(run.seconds, "terrain_features"):
        run.feats = log_features(run.terrain, run.dataset.logs)
    run.windows = training_windows(run.dataset.logs, run.feats, run.cfg)


# 2. mobility encoder
def _encoder_prepare(run: _Run) -> None:
    windows = _need(run.windows, "training windows")
    run.encoder = MobilityEncoder(run.cfg.encoder, windows.terrain_dim)
    run.train_w, run.val_w = windows.split(run.cfg.encoder.val_fraction, run.cfg.seed)


def _encoder_compute(run: _Run) -> Checkpoint:
    result = train_mobility_encoder(
        _need(run.train_w, "training windows"),
        run.cfg.encoder,
        seed=run.cfg.seed,
        val=run.val_w,
        progress=run.prog,
        device=run.device,
        precision=run.precision,
    )
    run.encoder = result.model
    meta = {
        "best_iteration": result.best_iteration,
        "stopped_early": result.stopped_early,
        "iterations": len(result.history),
        "separation": [list(e) for e in result.evaluations],
        "final_loss": result.history[-1]["loss"] if result.history else None,
    }
    return run.encoder.state_dict(), meta


def _encoder_restore(run: _Run, tensors: dict[str, torch.Tensor], _meta: dict[str, Any]) -> None:
    _need(run.encoder, "mobility encoder").load_state_dict(tensors)


def _encoder_finish(run: _Run) -> None:
    _need(run.encoder, "mobility encoder").eval()


# 3. descriptors
def _descriptors_compute(run: _Run) -> Checkpoint:
    encoder, train_w, val_w = (
        run.encoder,
        _need(run.train_w, "training windows"),
        _need(run.val_w, "held-out windows"),
    )
    windows = _need(run.windows, "training windows")
    encoder = _need(encoder, "mobility encoder")
    z_c = encode_windows(encoder, train_w, conditional=True).numpy()
    z_u = encode_windows(encoder, train_w, conditional=False).numpy()
    held = (
        encode_windows(encoder, val_w, conditional=True).numpy(),
        encode_windows(encoder, val_w, conditional=False).numpy(),
        val_w.window_episode,
    )
    run.descriptors = Descriptors.fit(
        z_c,
        z_u,
        train_w.vehicle,
        train_w.world,
        run.cfg.descriptors,
        seed=run.cfg.seed,
        vehicle_names=windows.vehicle_names,
        world_names=windows.world_names,
        heldout=held,
        progress=run.prog,
    )
    return _descriptor_checkpoint(run.descriptors)


def _descriptors_restore(run: _Run, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    run.descriptors = Descriptors.from_arrays({k: v.numpy() for k, v in tensors.items()}, meta["meta"])


# 4. function encoder and each descriptor's Eqn. 2 alpha*_k
def _fe_prepare(run: _Run) -> None:
    cfg, descriptors = run.cfg, _need(run.descriptors, "descriptors")
    terrain = _need(run.terrain, "terrain encoder")
    run.rows = Rows.build(
        run.dataset.logs, _need(run.feats, "terrain features"), cfg.function_encoder.history
    )
    run.feats = None  # the rows hold their own copy; the per-log features are read by no later stage
    run.groups = descriptor_groups(
        run.rows,
        _need(run.train_w, "training windows").starts,
        descriptors.arrays["labels"],
        cfg.encoder.window,
        cfg.function_encoder.rollout_steps,
        cfg.seed,
    )
    run.map_terrain = MapTerrain(terrain, run.dataset.maps, cfg.patch.size, cfg.patch.resolution)
    run.basis = TerrainConditionedBasis.from_config(cfg.function_encoder, terrain.feature_shape)


def _fe_compute(run: _Run) -> Checkpoint:
    cfg, groups, progress = run.cfg.function_encoder, _need(run.groups, "descriptor groups"), run.progress
    task = progress.add_task("function encoder", total=cfg.steps) if run.prog else None

    def on_step(done: int, total: int, loss: float) -> None:
        if task is not None:
            progress.update(task, completed=done, description=f"function encoder loss {loss:.4f}")

    # A descriptor with fewer segments than one training draw still gets its alpha*_k below.
    trainable = {k: g for k, g in groups.items() if len(g) >= cfg.traj_per_descriptor}
    if not trainable:
        raise ValueError(
            f"no descriptor holds {cfg.traj_per_descriptor} segments of {cfg.rollout_steps} steps: "
            "collect more data"
        )
    trained = train_function_encoder(
        trainable,
        _need(run.map_terrain, "map terrain"),
        cfg,
        run.cfg.seed + cfg.seed_offset,
        on_step,
        device=run.device,
        precision=run.precision,
    )
    run.basis = trained.basis
    meta = {
        "final_loss": trained.losses[-1],
        "first_loss": trained.losses[0],
        "trained_descriptors": sorted(trainable),
    }
    k = _need(run.descriptors, "descriptors").k
    run.alphas = torch.stack(
        [fit_coefficients(run.basis, groups[str(j)], cfg.ridge_lambda) for j in range(k)]
    )
    return _prefixed("basis", run.basis.state_dict()) | {"alphas": run.alphas}, meta


def _fe_restore(run: _Run, tensors: dict[str, torch.Tensor], _meta: dict[str, Any]) -> None:
    _need(run.basis, "basis").load_state_dict(_unprefixed("basis", tensors))
    run.alphas = tensors["alphas"]


def _fe_finish(run: _Run) -> None:
    _need(run.basis, "basis").eval()


# 5. the coefficient library: each alpha*_k refined on rollouts of its descriptor's windows
def _coefficients_compute(run: _Run) -> Checkpoint:
    descriptors, progress = _need(run.descriptors, "descriptors"), run.progress
    task = progress.add_task("coefficients", total=descriptors.k) if run.prog else None
    run.alphas, meta = descriptor_coefficients(
        _need(run.basis, "basis"),
        _need(run.alphas, "Eqn. 2 coefficients"),
        _need(run.rows, "rows"),
        _need(run.train_w, "training windows").starts,
        descriptors.arrays["labels"],
        run.cfg.encoder.window,
        _need(run.map_terrain, "map terrain"),
        run.cfg.coefficients,
        run.cfg.seed,
        None if task is None else lambda done: progress.update(task, completed=done),
    )
    return {"alphas": run.alphas}, meta


def _coefficients_restore(run: _Run, tensors: dict[str, torch.Tensor], _meta: dict[str, Any]) -> None:
    run.alphas = tensors["alphas"]


STAGES = (
    Stage(
        "autoencoders",
        lambda cfg, _previous, data_key: _key(
            "autoencoders",
            cfg.patch.model_dump_json(),
            cfg.autoencoder.model_dump_json(),
            str(cfg.seed),
            data_key,
        ),
        _ae_compute,
        _ae_restore,
        _ae_prepare,
        _ae_finish,
    ),
    # The encoder reads only the window stride of the descriptor settings (training_windows): another K
    # range or SWD setting refits the descriptors on the same encoder.
    Stage(
        "encoder",
        lambda cfg, previous, _: _key(
            "encoder", previous, cfg.encoder.model_dump_json(), str(cfg.descriptors.window_stride)
        ),
        _encoder_compute,
        _encoder_restore,
        _encoder_prepare,
        _encoder_finish,
        distributed=True,
    ),
    Stage(
        "descriptors",
        lambda cfg, previous, _: _key("descriptors", previous, cfg.descriptors.model_dump_json()),
        _descriptors_compute,
        _descriptors_restore,
    ),
    Stage(
        "function_encoder",
        lambda cfg, previous, _: _key("function_encoder", previous, cfg.function_encoder.model_dump_json()),
        _fe_compute,
        _fe_restore,
        _fe_prepare,
        _fe_finish,
        distributed=True,
    ),
    Stage(
        "coefficients",
        lambda cfg, previous, _: _key("coefficients", previous, cfg.coefficients.model_dump_json()),
        _coefficients_compute,
        _coefficients_restore,
    ),
)


def stage_keys(cfg: Preset, data_key: str, precision: str = "fp32") -> dict[str, str]:
    """Every stage's checkpoint key, chained: a change to a stage's inputs reruns it and all after it.
    A precision other than fp32 changes the results, so it salts the data key (fp32 keys stay as they
    were before the option existed)."""
    if precision != "fp32":
        data_key = f"{data_key}/{check_precision(precision)}"
    keys: dict[str, str] = {}
    previous = ""
    for stage in STAGES:
        previous = keys[stage.name] = stage.key(cfg, previous, data_key)
    return keys


def _load_or_compute(
    stage: Stage, run: _Run, ckpt: Checkpoints, key: str, save: bool
) -> tuple[dict[str, Any], bool]:
    """Restore the stage from its checkpoint, or compute it (saving the checkpoint when ``save``); returns
    its metadata and whether the checkpoint was used."""
    hit = ckpt.load(stage.name, key)
    if hit is not None:
        stage.restore(run, *hit)
        return hit[1], True
    tensors, meta = stage.compute(run)
    if save:
        ckpt.save(stage.name, key, tensors, meta)
    return meta, False


def _run_stage(stage: Stage, run: _Run, ckpt: Checkpoints, key: str) -> tuple[dict[str, Any], bool]:
    """One stage on this process: alone, or on every process for a distributed stage, load or compute it
    (process 0 saves); otherwise process 0 loads or computes and saves it, and the others wait and restore
    what it saved (the checkpoint folder must be one they all see)."""
    rank, size = world()
    if size == 1 or stage.distributed:
        return _load_or_compute(stage, run, ckpt, key, save=rank == 0)
    result = _load_or_compute(stage, run, ckpt, key, save=True) if rank == 0 else None
    barrier()
    if result is not None:
        return result
    hit = ckpt.load(stage.name, key)
    if hit is None:
        raise RuntimeError(
            f"process {rank} finds no checkpoint of stage {stage.name!r} that process 0 saved under "
            f"{ckpt.root}: every process must see the same training folder"
        )
    stage.restore(run, *hit)
    return hit[1], True


def train(
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    cfg: Preset,
    *,
    console: Console | None = None,
    extra_provenance: dict[str, Any] | None = None,
    reuse: Bundle | None = None,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
) -> TrainReport:
    """Run every stage of :data:`STAGES` on the dataset at ``data_dir`` and write ``<out_dir>/bundle``.

    ``reuse``: an earlier bundle whose autoencoders, mobility encoder and descriptors stand in for those
    stages (:func:`seed_stages`); the function encoder and the coefficients are trained.
    ``device``: where the three trainers take their steps (:func:`vertiakd.devices.resolve_device`);
    encoding, clustering and Eqn. 2 stay on the CPU. It is not part of a stage's checkpoint key: a
    stage trained on one device is reused on another. ``precision``: fp32, or bf16 for the trainers'
    forward passes (:func:`vertiakd.devices.autocast`); it is part of the keys (:func:`stage_keys`)."""
    dataset = Dataset.load(data_dir, mmap=True)  # streamed from the files: datasets larger than memory
    if dataset.manifest.patch_size != cfg.patch.size:
        raise ValueError(
            f"dataset patches are {dataset.manifest.patch_size} px but preset {cfg.name!r} uses "
            f"{cfg.patch.size} px; collect with the same preset"
        )
    out = Path(out_dir)
    ckpt = Checkpoints(out / "stages")
    data_key = content_sha256(data_dir)
    keys = stage_keys(cfg, data_key, precision)
    if reuse is not None and is_main():
        seed_stages(ckpt, keys, reuse, cfg, data_key)
    barrier()
    reused: list[str] = []
    progress_cm = progress_display(console)
    with progress_cm as progress:
        run = _Run(
            cfg, dataset, progress, progress if console is not None else None, torch.device(device), precision
        )
        for stage in STAGES:
            stage.prepare(run)
            with _timed(run.seconds, stage.name):
                meta, hit = _run_stage(stage, run, ckpt, keys[stage.name])
            if hit:
                reused.append(stage.name)
            run.meta[stage.name] = meta
            stage.finish(run)

    descriptors, alphas = _need(run.descriptors, "descriptors"), _need(run.alphas, "coefficients")
    sizes = torch.from_numpy(descriptors.sizes).to(alphas)
    models = TrainedModels(
        preset=cfg,
        terrain=_need(run.terrain, "terrain encoder"),
        autoencoders=(_need(run.elev_ae, "elevation autoencoder"), _need(run.rgb_ae, "RGB autoencoder")),
        encoder=_need(run.encoder, "mobility encoder"),
        descriptors=descriptors,
        basis=_need(run.basis, "basis"),
        alphas=alphas,
        fleet_alpha=(sizes[:, None] * alphas).sum(0) / sizes.sum(),
    )
    provenance = {
        "commit": git_commit(),
        "seed": cfg.seed,
        "config_digest": cfg.digest,
        "dataset_sha256": data_key,
        **({"precision": precision} if precision != "fp32" else {}),  # fp32 provenance as before
        "simulator": dataset.manifest.simulator,
        "vehicles": {v.vehicle_id: v.config.label() for v in dataset.manifest.vehicles},
        # The platform of each vehicle whose logs name one (issue 35): a fleet of four-wheelers names none.
        **({"platforms": platforms} if (platforms := dataset.platforms()) else {}),
        "worlds": [w.world_id for w in dataset.manifest.worlds],
        **({"stages_from": {stage: reuse.version for stage in REUSABLE_STAGES}} if reuse else {}),
        **(extra_provenance or {}),
    }
    metrics = {
        "stage_seconds": run.seconds,
        **{name: run.meta[name] for name in ("autoencoders", "encoder", "function_encoder", "coefficients")},
        "descriptors": {"k": descriptors.k, "sizes": descriptors.sizes.tolist()},
        "windows": {
            "train": len(_need(run.train_w, "training windows")),
            "heldout": len(_need(run.val_w, "held-out windows")),
        },
    }
    # Process 0 writes the bundle; under torchrun the others read its manifest once it is there.
    manifest = models.write(out / "bundle", provenance, metrics) if is_main() else None
    barrier()
    if manifest is None:
        manifest = Bundle.open(out / "bundle").manifest
    return TrainReport(out / "bundle", manifest, run.seconds, reused)
