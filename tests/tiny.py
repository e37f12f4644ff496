"""A real, tiny library for tests: a short simulated fleet dataset and a bundle trained on it with the
quick preset's architecture and a handful of steps per stage (built once per test session, or copied
from pytest's cache when none of the code that builds it changed: :func:`cached_tiny`)."""

from __future__ import annotations

import hashlib
import shutil
import tempfile
from pathlib import Path

from vertiakd.config import Preset, VehicleConfig, preset, with_overrides

TINY_VEHICLES = (
    ("tiny-a", VehicleConfig.parse("0.6,0.65,0.8")),
    ("tiny-b", VehicleConfig.parse("1.8,0.85,1.6")),
    ("tiny-c", VehicleConfig.parse("1.2,0.75,1.2")),
)
TINY_WORLD = "1:low"
TINY_MINUTES = 1.0
TINY_EPISODE_S = 20.0


# The quick preset's architecture with a handful of steps per stage, as `vertiakd train --set` takes it.
TINY_OVERRIDES = (
    "autoencoder.steps=30",
    "encoder.max_iters=20",
    "encoder.eval_every=10",
    "encoder.pool_refresh=10",
    "encoder.eval_windows=64",
    "descriptors.k_max=4",
    "descriptors.ood_repeats=16",
    "function_encoder.steps=4",
    "coefficients.refine_steps=3",
    "coefficients.refine_trajectories=8",
)


def tiny_preset() -> Preset:
    return with_overrides(preset("quick"), TINY_OVERRIDES)


def build_tiny(root: Path) -> tuple[Path, Path]:
    """(dataset dir, bundle dir) under ``root``."""
    from sim.collect import collect
    from sim.terrain import WorldSpec
    from vertiakd.pipeline import train

    data = root / "data"
    collect(
        list(TINY_VEHICLES),
        [WorldSpec.parse(TINY_WORLD)],
        data,
        minutes=TINY_MINUTES,
        seed=0,
        workers=2,
        show_progress=False,
        episode_seconds=TINY_EPISODE_S,
    )
    report = train(data, root / "train", tiny_preset())
    return data, report.bundle


ROOT = Path(__file__).resolve().parent.parent
BUILT_BY = ("sim", "vertiakd")  # the packages whose code collects and trains the tiny library
# Wiring that neither sim nor the learning core may import (the import-linter contracts in pyproject).
NOT_BUILT_BY = ("vertiakd/cli", "vertiakd/experiments")


def source_key() -> str:
    """Hash of what the tiny library is a function of: every module of ``BUILT_BY`` outside
    ``NOT_BUILT_BY``, this file, and the versions of the numerical libraries."""
    import mujoco
    import numpy
    import torch

    h = hashlib.sha256()
    sources = sorted(
        p
        for d in BUILT_BY
        for p in (ROOT / d).rglob("*.py")
        if not str(p.relative_to(ROOT)).startswith(NOT_BUILT_BY)
    )
    for path in [*sources, Path(__file__).resolve()]:
        h.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    h.update(" ".join(m.__version__ for m in (mujoco, numpy, torch)).encode())
    return h.hexdigest()[:16]


def cached_tiny(cache: Path | None, dest: Path) -> tuple[Path, Path]:
    """(dataset dir, bundle dir) of the tiny library under ``dest``: built there when ``cache`` is None,
    else copied from ``cache/<source_key>``, which is built first when missing (and older keys
    removed). A session gets its own copy, so a test that writes into the library spoils no other
    session's; the fast test tier skips the minute of collection and training on repeat runs."""
    if cache is None:
        return build_tiny(dest)
    entry = cache / source_key()
    if not entry.is_dir():
        staging = Path(tempfile.mkdtemp(dir=cache, prefix=".building-"))
        build_tiny(staging)
        try:
            staging.rename(entry)  # atomic: a session never copies half a build
        except OSError:  # another session finished the same key first
            shutil.rmtree(staging)
        for old in cache.iterdir():
            if old != entry and not old.name.startswith("."):
                shutil.rmtree(old, ignore_errors=True)
    shutil.copytree(entry, dest, dirs_exist_ok=True)
    return dest / "data", dest / "train" / "bundle"
