"""The checkpoints of :func:`vertiakd.pipeline.train`'s stages under ``<out>/stages``: their storage and
keys, the tensors the reusable stages save, seeding those from an earlier bundle, and the commit a
bundle's provenance records."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from vertiakd.autoencoder import ConvAutoencoder
from vertiakd.bundle import Bundle
from vertiakd.config import Preset
from vertiakd.descriptors import Descriptors
from vertiakd.library import TrainedModels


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
