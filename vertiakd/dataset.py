"""A fleet dataset on disk: the logs of several vehicles over several worlds, plus the world maps.

Layout::

    dataset.json                  DatasetManifest (vehicles, worlds, logs, preset, seed)
    logs/<vehicle>__<world>.npz   one log per vehicle and world (vertiakd.logs format)
    worlds/<world>.json           the world spec (rebuilds the world exactly with sim.terrain.generate)
    worlds/<world>.map.npz        the world's terrain map (vertiakd.patches.GridMap), for re-cropping
                                  patches at predicted poses during training and evaluation
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from vertiakd.config import VehicleConfig
from vertiakd.logs import Log, read_log
from vertiakd.patches import GridMap

DATASET_FORMAT = "vertiakd-dataset"
DATASET_FORMAT_VERSION = 1
MANIFEST = "dataset.json"


class DatasetError(ValueError):
    """A dataset directory is missing files or its manifest is invalid."""


class VehicleEntry(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    vehicle_id: str
    config: VehicleConfig


class WorldEntry(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    world_id: str
    spec_file: str  # relative to the dataset root
    map_file: str


class LogEntry(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    file: str
    vehicle_id: str
    world_id: str
    transitions: int
    episodes: int
    seed: int
    episode_end: dict[str, int] = Field(default_factory=dict)  # reason -> count
    wall_s: float = 0.0  # s spent collecting this log


class DatasetManifest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    format: str = DATASET_FORMAT
    format_version: int = DATASET_FORMAT_VERSION
    preset: str
    seed: int
    patch_size: int
    patch_resolution: float
    simulator: str | None = None  # what recorded the logs (``sim.vehicle.SIMULATOR``); None: unknown
    vehicles: list[VehicleEntry]
    worlds: list[WorldEntry]
    logs: list[LogEntry]


def log_filename(vehicle_id: str, world_id: str) -> str:
    return f"logs/{vehicle_id}__{world_id}.npz"


def write_manifest(root: str | os.PathLike[str], manifest: DatasetManifest) -> Path:
    path = Path(root) / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(manifest.model_dump_json(indent=1))
    os.replace(tmp, path)
    return path


def read_manifest(root: str | os.PathLike[str]) -> DatasetManifest:
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{root} is not a dataset: {MANIFEST} is missing")
    try:
        manifest = DatasetManifest.model_validate_json(path.read_text())
    except ValidationError as exc:
        raise DatasetError(f"{path}: invalid manifest: {exc}") from exc
    if manifest.format != DATASET_FORMAT or manifest.format_version != DATASET_FORMAT_VERSION:
        raise DatasetError(
            f"{path}: unsupported dataset format {manifest.format!r} v{manifest.format_version}"
        )
    return manifest


def content_sha256(root: str | os.PathLike[str]) -> str:
    """A key for what a dataset holds: its manifest without collection wall times, and the bytes of every
    log, world spec and map it lists. Recollecting the same data gives the same key (the manifest alone
    differs in ``wall_s``) and changing any file's content changes it (the manifest alone does not)."""
    base = Path(root)
    manifest = read_manifest(base)
    digest = hashlib.sha256(manifest.model_dump_json(exclude={"logs": {"__all__": {"wall_s"}}}).encode())
    files = [e.file for e in manifest.logs] + [f for w in manifest.worlds for f in (w.spec_file, w.map_file)]
    for name in files:
        with (base / name).open("rb") as fh:  # in chunks: a log at the paper's sizes is gigabytes
            digest.update(name.encode() + b"\0" + hashlib.file_digest(fh, "sha256").digest())
    return digest.hexdigest()


@dataclass
class Dataset:
    """A dataset: logs in manifest order and the terrain map of every world, in memory or, loaded with
    ``mmap``, each log's arrays memory-mapped from its file (:func:`vertiakd.logs.read_log`)."""

    root: Path
    manifest: DatasetManifest
    logs: list[Log]
    maps: dict[str, GridMap]

    @classmethod
    def load(cls, root: str | os.PathLike[str], *, mmap: bool = False) -> Dataset:
        base = Path(root)
        manifest = read_manifest(base)
        maps = {w.world_id: GridMap.load(base / w.map_file) for w in manifest.worlds}
        logs = []
        for entry in manifest.logs:
            if entry.world_id not in maps:
                raise DatasetError(f"{entry.file}: world {entry.world_id!r} is not listed in the manifest")
            logs.append(read_log(base / entry.file, mmap=mmap))
        return cls(base, manifest, logs, maps)

    def platforms(self) -> dict[str, str]:
        """vehicle id -> the platform its logs name (:attr:`vertiakd.logs.LogMeta.platform`); vehicles
        whose logs name none are left out.
        DatasetError when one vehicle's logs name two platforms."""
        found: dict[str, str] = {}
        for log in self.logs:
            name = log.meta.platform
            if name is None:
                continue
            vid = str(log.meta.vehicle_id)
            if found.setdefault(vid, name) != name:
                raise DatasetError(f"vehicle {vid!r}: its logs name platforms {found[vid]!r} and {name!r}")
        return found

    def vehicle(self, vehicle_id: str) -> VehicleConfig:
        for v in self.manifest.vehicles:
            if v.vehicle_id == vehicle_id:
                return v.config
        raise DatasetError(f"unknown vehicle {vehicle_id!r} in dataset {self.root}")
