"""Procedural off-road worlds: an elevation map, a semantic class map and an RGB semantic image.

A world is fully described by a small versioned :class:`sim.world_spec.WorldSpec`; :func:`generate`
rebuilds it exactly, and the maps themselves can be saved next to a dataset with :meth:`World.save_maps`.
Where a wheel rests on it is :class:`sim.surface.WheelSurface`.

Map convention (the same as :class:`vertiakd.patches.GridMap`): cell ``[i, j]`` lies at world
``(x, y) = (origin_x + j * resolution, origin_y + i * resolution)``; rows follow +y, columns +x. The map
is centred on (0, 0), where a drivable clearing is kept for start poses.

Relief is built in layers: smooth hills whose steepest slope is exactly the difficulty's limit, then
stepped platforms, ridges, boulders and rocks (all bounded in height so the vehicle's clearance matters),
faded out inside the start clearing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from sim.surface import WheelSurface, smooth

# Most callers import the spec from here: `from sim.terrain import WorldSpec, generate`.
from sim.world_spec import RELIEF, Relief, WorldFormatError, WorldSpec
from vertiakd.patches import GridMap

# Independent random streams per layer, so that e.g. repainting never shifts the relief.
_RELIEF_STREAM, _CLASS_STREAM, _PAINT_STREAM = 0, 1, 2


@dataclass
class World:
    """Maps of one world; build with :func:`generate` or :meth:`load`."""

    spec: WorldSpec
    elevation: np.ndarray  # (H, W) float32, m
    classes: np.ndarray  # (H, W) uint8, index into spec.classes
    rgb: np.ndarray  # (H, W, 3) uint8, class colour plus texture noise
    origin: tuple[float, float]  # m, world (x, y) of cell (0, 0)
    _grid: GridMap | None = field(default=None, init=False, repr=False, compare=False)
    _surfaces: dict[tuple[float, float], WheelSurface] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        n = self.spec.cells
        if self.elevation.shape != (n, n) or self.elevation.dtype != np.float32:
            raise WorldFormatError(
                f"elevation must be ({n}, {n}) float32, got {self.elevation.shape} {self.elevation.dtype}"
            )
        if self.classes.shape != (n, n) or self.classes.dtype != np.uint8:
            raise WorldFormatError(
                f"classes must be ({n}, {n}) uint8, got {self.classes.shape} {self.classes.dtype}"
            )
        if self.rgb.shape != (n, n, 3) or self.rgb.dtype != np.uint8:
            raise WorldFormatError(f"rgb must be ({n}, {n}, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if not np.isfinite(self.elevation).all():
            raise WorldFormatError("elevation contains non-finite values")
        if int(self.classes.max()) >= len(self.spec.classes):
            raise WorldFormatError(
                f"class map holds index {int(self.classes.max())} "
                f"but the spec has {len(self.spec.classes)} classes"
            )

    @property
    def resolution(self) -> float:
        return self.spec.resolution

    def grid_map(self) -> GridMap:
        """The 4-channel ``[elevation_m, r, g, b]`` map for patch cropping (built once, then shared)."""
        if self._grid is None:
            self._grid = GridMap.from_arrays(self.elevation, self.rgb, self.origin, self.resolution)
        return self._grid

    def wheel_surface(self, radius: float, friction_blur_m: float) -> WheelSurface:
        """The :class:`WheelSurface` of wheels of ``radius`` m whose tyre patch averages the surface
        friction over ``friction_blur_m`` m on this world (built once per pair)."""
        key = (radius, friction_blur_m)
        if key not in self._surfaces:
            self._surfaces[key] = WheelSurface.build(self, radius, friction_blur_m)
        return self._surfaces[key]

    def cell(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Nearest (row, col) indices of world points (m), clamped to the map border."""
        n = self.spec.cells
        col = np.clip(np.rint((np.asarray(x) - self.origin[0]) / self.resolution), 0, n - 1).astype(np.intp)
        row = np.clip(np.rint((np.asarray(y) - self.origin[1]) / self.resolution), 0, n - 1).astype(np.intp)
        return row, col

    def class_at(self, x: float, y: float) -> int:
        row, col = self.cell(x, y)
        return int(self.classes[row, col])

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether (x, y) lies on the map at least ``margin`` metres inside its border."""
        half = self.spec.size_m / 2 - margin
        return abs(x) <= half and abs(y) <= half

    def with_uniform_class(self, name: str) -> World:
        """The same relief covered by one surface class (repainted), e.g. to compare rock with mud."""
        index = self.spec.class_index(name)
        classes = np.full_like(self.classes, index)
        rgb = _paint(self.spec, classes, np.random.default_rng([self.spec.seed, _PAINT_STREAM]))
        return World(self.spec, self.elevation, classes, rgb, self.origin)

    def save_maps(self, path: str | Path) -> None:
        """Compressed npz of the three maps and the spec JSON (no pickle)."""
        spec = np.frombuffer(self.spec.to_json().encode(), dtype=np.uint8)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, elevation=self.elevation, classes=self.classes, rgb=self.rgb, spec=spec)

    @classmethod
    def load(cls, spec: WorldSpec | str | Path, maps_path: str | Path) -> World:
        """Maps saved by :meth:`save_maps`, checked against ``spec`` (a WorldSpec or a spec file)."""
        if not isinstance(spec, WorldSpec):
            spec = WorldSpec.load(spec)
        try:
            with np.load(maps_path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in ("elevation", "classes", "rgb", "spec")}
        except KeyError as exc:
            raise WorldFormatError(f"{maps_path}: missing map {exc}") from exc
        except (OSError, ValueError) as exc:
            raise WorldFormatError(f"{maps_path}: not a world map file: {exc}") from exc
        stored = WorldSpec.from_json(arrays["spec"].tobytes().decode())
        if stored != spec:
            raise WorldFormatError(
                f"{maps_path}: maps belong to world {stored.world_id}, not {spec.world_id}"
            )
        return cls(spec, arrays["elevation"], arrays["classes"], arrays["rgb"], _origin(spec))


def slope_deg(elevation: np.ndarray, resolution: float) -> np.ndarray:
    """(H, W) slope angle in degrees from central differences of an (H, W) elevation map (m)."""
    if elevation.ndim != 2:
        raise ValueError(f"elevation must be (H, W), got shape {elevation.shape}")
    gy, gx = np.gradient(elevation.astype(np.float64), resolution)
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def _origin(spec: WorldSpec) -> tuple[float, float]:
    return (-spec.size_m / 2, -spec.size_m / 2)


def _start_mask(spec: WorldSpec, xs: np.ndarray, ys: np.ndarray, ramp_m: float) -> np.ndarray:
    """0 inside the start clearing, rising smoothly to 1 ``ramp_m`` metres further out."""
    r = np.hypot(xs, ys)
    t = np.clip((r - spec.start_clear_m) / ramp_m, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _hills(spec: WorldSpec, relief: Relief, rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """Smooth hills, level in the start clearing, scaled so their steepest slope is the limit."""
    n = spec.cells
    hills = smooth(rng.standard_normal((n, n)), 1.5, spec.resolution)
    centre = hills[n // 2, n // 2]
    hills = centre + (hills - centre) * mask
    steepest = np.tan(np.radians(slope_deg(hills, spec.resolution).max()))
    if relief.max_slope_deg == 0.0 or steepest == 0.0:
        return np.zeros((n, n))
    return (hills - centre) * np.tan(np.radians(relief.max_slope_deg)) / steepest


def _stamp_round(
    out: np.ndarray,
    spec: WorldSpec,
    rng: np.random.Generator,
    count: int,
    height: tuple[float, float],
    radius: tuple[float, float],
    exponent: float,
) -> None:
    """Round obstacles ``h * (1 - (r/R)^2)^exponent`` (jittered ellipses), merged by max into ``out``."""
    n, res = spec.cells, spec.resolution
    for _ in range(count):
        cx, cy = rng.uniform(-spec.size_m / 2, spec.size_m / 2, size=2)
        h, big = rng.uniform(*height), rng.uniform(*radius)
        aspect, angle = rng.uniform(0.6, 1.0), rng.uniform(0, np.pi)
        half = int(np.ceil(big / res)) + 1
        j0, i0 = round((cx + spec.size_m / 2) / res), round((cy + spec.size_m / 2) / res)
        rows = slice(max(i0 - half, 0), min(i0 + half + 1, n))
        cols = slice(max(j0 - half, 0), min(j0 + half + 1, n))
        if rows.start >= rows.stop or cols.start >= cols.stop:
            continue
        yy, xx = np.mgrid[rows, cols].astype(np.float64) * res - spec.size_m / 2
        dx, dy = xx - cx, yy - cy
        u = (np.cos(angle) * dx + np.sin(angle) * dy) / big
        v = (-np.sin(angle) * dx + np.cos(angle) * dy) / (big * aspect)
        bump = h * np.clip(1 - u * u - v * v, 0, None) ** exponent
        out[rows, cols] = np.maximum(out[rows, cols], bump)


def _stamp_linear(
    out: np.ndarray,
    spec: WorldSpec,
    rng: np.random.Generator,
    count: int,
    height: tuple[float, float],
    kind: Literal["step", "ridge"],
    xs: np.ndarray,
    ys: np.ndarray,
) -> None:
    """Stepped platforms (flat tops, one-cell edges) or triangular ridges, added into ``out``."""
    for _ in range(count):
        cx, cy = rng.uniform(-spec.size_m / 2, spec.size_m / 2, size=2)
        h, angle = rng.uniform(*height), rng.uniform(0, np.pi)
        length = rng.uniform(2.0, 6.0)
        u = np.cos(angle) * (xs - cx) + np.sin(angle) * (ys - cy)  # m, along the feature
        v = -np.sin(angle) * (xs - cx) + np.cos(angle) * (ys - cy)  # m, across it
        if kind == "step":
            depth = rng.uniform(1.0, 3.0)
            edge = spec.resolution
            inside = np.clip((length / 2 - np.abs(u)) / edge, 0, 1) * np.clip(
                (depth / 2 - np.abs(v)) / edge, 0, 1
            )
            out += h * inside
        else:
            width = rng.uniform(0.15, 0.4)
            along = np.clip((length / 2 - np.abs(u)) / width, 0, 1)
            out += h * np.clip(1 - np.abs(v) / width, 0, None) * along


def _classes(spec: WorldSpec, rng: np.random.Generator, obstacles: np.ndarray) -> np.ndarray:
    """Blobs of surface classes (argmax of smooth noise per class); obstacles get the obstacle class."""
    n, k = spec.cells, len(spec.classes)
    sigma = spec.class_patch_m / 4
    fields = np.stack([smooth(rng.standard_normal((n, n)), sigma, spec.resolution) for _ in range(k)])
    classes = np.argmax(fields, axis=0).astype(np.uint8)
    classes[obstacles > 0.01] = spec.class_index(spec.obstacle_class)
    return classes


def _paint(spec: WorldSpec, classes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """RGB semantic image: class colour plus fine mottling and per-pixel noise (0..255 uint8)."""
    n = spec.cells
    base = np.array([c.rgb for c in spec.classes], dtype=np.float64)[classes]
    mottle = smooth(rng.standard_normal((n, n)), 0.08, spec.resolution)
    mottle *= 14.0 / max(float(mottle.std()), 1e-9)
    grain = rng.normal(0.0, 8.0, size=(n, n, 3))
    return np.clip(np.rint(base + mottle[..., None] + grain), 0, 255).astype(np.uint8)


def generate(spec: WorldSpec) -> World:
    """The world of ``spec``, deterministic from ``spec.seed`` (numpy Generator streams per layer)."""
    relief = RELIEF[spec.difficulty]
    n = spec.cells
    origin = _origin(spec)
    ticks = origin[0] + np.arange(n) * spec.resolution
    xs, ys = np.meshgrid(ticks, ticks)  # (n, n) m; rows follow +y
    mask = _start_mask(spec, xs, ys, ramp_m=1.0)
    area = spec.size_m**2 / 100.0  # in 100 m^2

    def count(density: float) -> int:
        return round(density * area)

    relief_rng = np.random.default_rng([spec.seed, _RELIEF_STREAM])
    # Hills level out over a wider ramp so the blend never becomes the steepest slope.
    hills = _hills(spec, relief, relief_rng, _start_mask(spec, xs, ys, ramp_m=3.0))
    platforms = np.zeros((n, n))
    _stamp_linear(platforms, spec, relief_rng, count(relief.steps), relief.step_height, "step", xs, ys)
    _stamp_linear(platforms, spec, relief_rng, count(relief.ridges), relief.ridge_height, "ridge", xs, ys)
    obstacles = np.zeros((n, n))
    _stamp_round(
        obstacles, spec, relief_rng, count(relief.boulders), relief.boulder_height, relief.boulder_radius, 0.7
    )
    _stamp_round(
        obstacles, spec, relief_rng, count(relief.rocks), relief.rock_height, relief.rock_radius, 0.5
    )
    obstacles *= mask
    elevation = (hills + platforms * mask + obstacles).astype(np.float32)

    classes = _classes(spec, np.random.default_rng([spec.seed, _CLASS_STREAM]), obstacles)
    rgb = _paint(spec, classes, np.random.default_rng([spec.seed, _PAINT_STREAM]))
    return World(spec, elevation, classes, rgb, origin)
