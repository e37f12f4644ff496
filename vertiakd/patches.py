"""Terrain maps, vehicle-aligned patch cropping, and the paper's patch normalisation (one place each).

Map convention (:class:`GridMap`): ``data[c, i, j]`` is the value at world
``(x, y) = (origin_x + j * resolution, origin_y + i * resolution)``; rows follow +y, columns +x.
A map stacks channels ``[elevation_m, r, g, b]`` (elevation in metres, colour in 0..255).

Patch convention: ``patch[..., a, b]`` is the terrain at body-frame (yaw-only) offset
``(forward, left) = ((a - (S - 1) / 2) * r, (b - (S - 1) / 2) * r)``, i.e. rows run forward and columns
run to the left, centred on the vehicle. The same code crops patches while recording in the simulator
and on the vehicle client, and during the function encoder's rollouts at predicted poses (MPPI reads
its terrain from :class:`client.dynamics.TerrainField` in the same convention).

Stored patches are *raw*: elevation in metres relative to the terrain under the vehicle centre
(float16) and RGB in uint8. :func:`normalize_elevation` and :func:`normalize_rgb` turn them into model
inputs in [-1, 1].
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F


def _as_tensor(a: torch.Tensor | np.ndarray) -> torch.Tensor:
    """``a`` as a tensor, sharing its memory. A read-only array (a memory-mapped log) is only read and
    copied by the callers, so torch's warning that writing to such a tensor is undefined does not apply."""
    if isinstance(a, np.ndarray) and not a.flags.writeable:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "The given NumPy array is not writable", UserWarning)
            return torch.as_tensor(a)
    return torch.as_tensor(a)


def normalize_elevation(relative_m: torch.Tensor | np.ndarray, scale: float) -> torch.Tensor:
    """Paper, Sec. IV-A: elevation globally normalised to [-1, 1].

    ``relative_m`` (..., S, S) metres relative to the terrain under the vehicle; one global ``scale``
    (``PatchConfig.elevation_scale``, metres) maps to +-1 and larger offsets are clipped.
    """
    # One float copy, scaled and clipped in place (the caller's array is never written).
    t = _as_tensor(relative_m).to(torch.float32, copy=True)
    return t.div_(scale).clamp_(-1.0, 1.0)


def normalize_rgb(rgb: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Paper, Sec. IV-A: RGB semantic images normalised channel-wise to [-1, 1].

    ``rgb`` (..., S, S, 3) in 0..255 (uint8 or float) -> (..., 3, S, S) float32, channels first.
    """
    t = _as_tensor(rgb)
    if t.shape[-1] != 3:
        raise ValueError(f"RGB patches must end in 3 channels, got shape {tuple(t.shape)}")
    # Channels first in memory too: a channels-last view sends the encoder's convolutions down a slower
    # path (600 patches: 13.4 against 15.5 ms on one thread). Stored bytes are transposed as bytes, a
    # quarter of the memory to move (600 patches: 1.56 against 2.13 ms); then one float copy, scaled in
    # place.
    t = t.movedim(-1, -3)
    if t.dtype == torch.uint8:
        t = t.contiguous()
    return t.to(torch.float32, memory_format=torch.contiguous_format, copy=True).div_(127.5).sub_(1.0)


@dataclass(frozen=True)
class GridMap:
    """A world-aligned raster: ``data`` (C, H, W) float32 with its origin and resolution."""

    data: torch.Tensor
    origin: tuple[float, float]  # m, world (x, y) of cell (0, 0)
    resolution: float  # m per cell

    def __post_init__(self) -> None:
        if self.data.ndim != 3:
            raise ValueError(f"GridMap data must be (C, H, W), got shape {tuple(self.data.shape)}")
        if self.resolution <= 0:
            raise ValueError(f"GridMap resolution must be positive, got {self.resolution}")

    @classmethod
    def from_arrays(
        cls, elevation: np.ndarray, rgb: np.ndarray, origin: tuple[float, float], resolution: float
    ) -> GridMap:
        """``elevation`` (H, W) metres and ``rgb`` (H, W, 3) 0..255 -> a 4-channel map."""
        if elevation.ndim != 2 or rgb.shape != (*elevation.shape, 3):
            raise ValueError(
                f"elevation must be (H, W) and rgb (H, W, 3); got {elevation.shape} and {rgb.shape}"
            )
        stacked = np.concatenate([elevation[None].astype(np.float32), np.moveaxis(rgb, -1, 0)], axis=0)
        return cls(torch.from_numpy(np.ascontiguousarray(stacked, dtype=np.float32)), origin, resolution)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write as ``.npz`` (elevation float32 m, rgb uint8, origin, resolution); no pickle."""
        rgb = np.moveaxis(self.data[1:4].numpy(), 0, -1).round().clip(0, 255).astype(np.uint8)
        np.savez_compressed(
            path,
            elevation=self.data[0].numpy(),
            rgb=rgb,
            origin=np.asarray(self.origin, dtype=np.float64),
            resolution=np.float64(self.resolution),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GridMap:
        try:
            with np.load(Path(path), allow_pickle=False) as npz:
                elevation, rgb = npz["elevation"], npz["rgb"]
                origin = npz["origin"].astype(float)
                resolution = float(npz["resolution"])
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a terrain map file: {exc}") from exc
        if not np.isfinite(elevation).all():
            raise ValueError(f"{path}: elevation contains NaN or Inf")
        return cls.from_arrays(elevation, rgb, (float(origin[0]), float(origin[1])), resolution)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.data.shape[1]), int(self.data.shape[2])

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres, cell centres."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, x0 + (w - 1) * self.resolution, y0, y0 + (h - 1) * self.resolution

    def normalized(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """World points x, y (any equal shapes) -> ``grid_sample`` coordinates (..., 2), +-1 at the edges."""
        h, w = self.shape
        gx = (x - self.origin[0]) / (self.resolution * (w - 1)) * 2 - 1
        gy = (y - self.origin[1]) / (self.resolution * (h - 1)) * 2 - 1
        return torch.stack([gx, gy], dim=-1)

    def sample(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Bilinear values at world points ``x, y`` (any equal shapes P) -> (P..., C); border-clamped."""
        grid = self.normalized(x.to(torch.float32), y.to(torch.float32)).reshape(1, 1, -1, 2)
        out = F.grid_sample(
            self.data[None], grid, mode="bilinear", padding_mode="border", align_corners=True
        )  # (1, C, 1, P)
        return out[0, :, 0].T.reshape(*x.shape, self.data.shape[0])


@functools.lru_cache(maxsize=16)
def patch_offsets(size: int, resolution: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Body-frame (forward, left) offsets (S, S) of every patch pixel, in metres.

    Cached (rollouts crop at every step) and so shared: callers must not modify them in place.
    """
    ticks = (torch.arange(size, dtype=torch.float32) - (size - 1) / 2) * resolution
    forward, left = torch.meshgrid(ticks, ticks, indexing="ij")
    return forward, left


def _check_poses(poses: torch.Tensor | np.ndarray) -> torch.Tensor:
    p = torch.as_tensor(poses, dtype=torch.float32)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"poses must be (N, 3) or (N, 6), got shape {tuple(p.shape)}")
    return p


def _patch_points(p: torch.Tensor, size: int, resolution: float) -> tuple[torch.Tensor, torch.Tensor]:
    """World x, y (N, S * S + 1) of every pixel of each pose's patch, then of the pose centre itself (so
    that one sampling call reads both)."""
    x, y, yaw = p[:, 0], p[:, 1], p[:, -1]
    forward, left = patch_offsets(size, resolution)
    c, s = torch.cos(yaw)[:, None, None], torch.sin(yaw)[:, None, None]
    wx = x[:, None, None] + c * forward - s * left
    wy = y[:, None, None] + s * forward + c * left
    n = p.shape[0]
    return torch.cat([wx.reshape(n, -1), x[:, None]], 1), torch.cat([wy.reshape(n, -1), y[:, None]], 1)


def _relative(values: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sampled (N, S * S + 1, C) -> elevation relative to the centre (N, S, S), rgb (N, S, S, 3)."""
    centre = values[:, -1, 0]  # (N,) terrain height under the vehicle
    patch = values[:, :-1].reshape(values.shape[0], size, size, -1)
    return patch[..., 0] - centre[:, None, None], patch[..., 1:4]


def crop_patches(
    grid: GridMap, poses: torch.Tensor | np.ndarray, size: int, resolution: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Vehicle-aligned patches at planar poses.

    Args:
        grid: map with channels ``[elevation_m, r, g, b]``.
        poses: (N, >=3) world poses; columns 0, 1 are x, y (m) and the last column is yaw (rad), so a
            full (N, 6) pose ``[x, y, z, roll, pitch, yaw]`` or an (N, 3) ``[x, y, yaw]`` both work.
        size: S, patch side in pixels.
        resolution: metres per patch pixel.

    Returns:
        elevation (N, S, S) metres relative to the terrain under each pose centre, and
        rgb (N, S, S, 3) float32 in 0..255.
    """
    return _relative(grid.sample(*_patch_points(_check_poses(poses), size, resolution)), size)


class GridStack:
    """Several worlds' maps, cropped in one sampling call per map geometry (shape, origin, resolution):
    a rollout step's few dozen patches on a dataset's worlds cost per call, not per patch. Each row's
    patches equal :func:`crop_patches` on its own map (the same bilinear reads)."""

    def __init__(self, grids: Sequence[GridMap]):
        if not grids:
            raise ValueError("GridStack needs at least one map")
        channels = {int(g.data.shape[0]) for g in grids}
        if len(channels) != 1:
            raise ValueError(f"maps disagree on their channels: {sorted(channels)}")
        self.size, self.channels = len(grids), channels.pop()
        groups: dict[tuple[Any, ...], list[int]] = {}
        for i, g in enumerate(grids):
            groups.setdefault((tuple(g.data.shape), g.origin, g.resolution), []).append(i)
        # Per geometry: a template map (for the coordinate transform), the stacked data, the world indices.
        self._groups = [
            (grids[rows[0]], torch.stack([grids[i].data for i in rows]), torch.tensor(rows))
            for rows in groups.values()
        ]

    def crop(
        self, world: torch.Tensor, poses: torch.Tensor | np.ndarray, size: int, resolution: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Patches of row i on map ``world[i]`` (N,) (index into the maps given): as :func:`crop_patches`."""
        p = _check_poses(poses)
        world = torch.as_tensor(world, dtype=torch.long)
        if world.shape != (p.shape[0],):
            raise ValueError(f"world must be ({p.shape[0]},) map indices, got shape {tuple(world.shape)}")
        if len(world) and (int(world.min()) < 0 or int(world.max()) >= self.size):
            raise ValueError(f"map index out of range 0..{self.size - 1}")
        px, py = _patch_points(p, size, resolution)
        values = px.new_empty(*px.shape, self.channels)
        for template, data, members in self._groups:
            rows = torch.isin(world, members).nonzero().squeeze(1)
            if not len(rows):
                continue
            layer = torch.searchsorted(members, world[rows])  # the row's map within this group's stack
            # Rows sit in slots of their map's layer: (maps, slots, S * S + 1) points, unused slots at 0.
            counts = torch.bincount(layer, minlength=len(members))
            order = torch.argsort(layer, stable=True)
            slot = torch.empty_like(layer)
            slot[order] = torch.arange(len(rows)) - (torch.cumsum(counts, 0) - counts)[layer[order]]
            coords = template.normalized(px[rows], py[rows])  # (rows, P, 2)
            grid = coords.new_zeros(len(members), int(counts.max()), coords.shape[1], 2)
            grid[layer, slot] = coords
            out = F.grid_sample(data, grid, mode="bilinear", padding_mode="border", align_corners=True)
            values[rows] = out.permute(0, 2, 3, 1)[layer, slot]  # (rows, P, C)
        return _relative(values, size)
