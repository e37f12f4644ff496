"""Procedural off-road worlds: an elevation map, a semantic class map and an RGB semantic image.

A world is fully described by a small versioned :class:`WorldSpec` (seed, difficulty, surface classes
with their friction, class layout scale); :func:`generate` rebuilds it exactly, and the maps themselves
can be saved next to a dataset with :meth:`World.save_maps`.

Map convention (the same as :class:`vertiakd.patches.GridMap`): cell ``[i, j]`` lies at world
``(x, y) = (origin_x + j * resolution, origin_y + i * resolution)``; rows follow +y, columns +x. The map
is centred on (0, 0), where a drivable clearing is kept for start poses.

Relief is built in layers: smooth hills whose steepest slope is exactly the difficulty's limit, then
stepped platforms, ridges, boulders and rocks (all bounded in height so the vehicle's clearance matters),
faded out inside the start clearing.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from vertiakd.patches import GridMap

WORLD_FORMAT = "vertiakd-world"
WORLD_FORMAT_VERSION = 1
Difficulty = Literal["flat", "low", "mid", "high"]
_SPEC_TEXT = re.compile(r"^\s*(\d+)\s*:\s*([a-z]+)\s*$")
# Independent random streams per layer, so that e.g. repainting never shifts the relief.
_RELIEF_STREAM, _CLASS_STREAM, _PAINT_STREAM = 0, 1, 2


class WorldFormatError(ValueError):
    """A world spec or map file cannot be read; the message names the problem."""


class SurfaceClass(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1)
    rgb: tuple[int, int, int]  # 0..255 base colour in the semantic image
    friction: float = Field(gt=0)  # multiplier on the vehicle's tyre friction coefficient

    @model_validator(mode="after")
    def _colour(self) -> SurfaceClass:
        if not all(0 <= c <= 255 for c in self.rgb):
            raise ValueError(f"class {self.name!r}: rgb entries must lie in 0..255, got {self.rgb}")
        return self


DEFAULT_CLASSES: tuple[SurfaceClass, ...] = (
    SurfaceClass(name="rock", rgb=(128, 126, 122), friction=1.0),
    SurfaceClass(name="gravel", rgb=(176, 150, 110), friction=0.8),
    SurfaceClass(name="grass", rgb=(78, 138, 60), friction=0.65),
    SurfaceClass(name="mud", rgb=(92, 64, 40), friction=0.3),
)


@dataclass(frozen=True)
class Relief:
    """Relief of one difficulty. Heights in m, densities in features per 100 m^2."""

    max_slope_deg: float  # steepest slope of the smooth hills
    rocks: float
    rock_height: tuple[float, float]
    rock_radius: tuple[float, float]
    boulders: float
    boulder_height: tuple[float, float]
    boulder_radius: tuple[float, float]
    steps: float  # stepped platforms (sharp-edged ledges)
    step_height: tuple[float, float]
    ridges: float
    ridge_height: tuple[float, float]


_NONE = (0.0, 0.0)
RELIEF: dict[str, Relief] = {
    "flat": Relief(0.0, 0.0, _NONE, _NONE, 0.0, _NONE, _NONE, 0.0, _NONE, 0.0, _NONE),
    "low": Relief(
        max_slope_deg=8.0,
        rocks=30.0,
        rock_height=(0.015, 0.04),
        rock_radius=(0.06, 0.15),
        boulders=0.6,
        boulder_height=(0.04, 0.08),
        boulder_radius=(0.3, 0.6),
        steps=0.5,
        step_height=(0.02, 0.05),
        ridges=0.5,
        ridge_height=(0.02, 0.05),
    ),
    "mid": Relief(
        max_slope_deg=16.0,
        rocks=60.0,
        rock_height=(0.02, 0.07),
        rock_radius=(0.06, 0.18),
        boulders=1.5,
        boulder_height=(0.06, 0.15),
        boulder_radius=(0.3, 0.7),
        steps=1.0,
        step_height=(0.04, 0.09),
        ridges=1.0,
        ridge_height=(0.03, 0.08),
    ),
    "high": Relief(
        max_slope_deg=25.0,
        rocks=100.0,
        rock_height=(0.03, 0.10),
        rock_radius=(0.06, 0.20),
        boulders=2.5,
        boulder_height=(0.10, 0.25),
        boulder_radius=(0.3, 0.8),
        steps=1.5,
        step_height=(0.06, 0.14),
        ridges=1.5,
        ridge_height=(0.05, 0.12),
    ),
}


class WorldSpec(BaseModel):
    """The small versioned file that rebuilds a world exactly."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format_version: int = WORLD_FORMAT_VERSION
    seed: int = Field(ge=0)
    difficulty: Difficulty
    size_m: float = Field(default=25.6, gt=2.0)  # m, side of the square map
    resolution: float = Field(default=0.05, gt=0)  # m per cell
    classes: tuple[SurfaceClass, ...] = DEFAULT_CLASSES
    class_patch_m: float = Field(default=3.0, gt=0)  # m, typical size of one surface-class region
    obstacle_class: str = "rock"  # class painted on rocks and boulders
    start_clear_m: float = Field(default=1.5, ge=0)  # m, radius around (0, 0) kept free of obstacles

    @model_validator(mode="after")
    def _consistent(self) -> WorldSpec:
        if self.format_version != WORLD_FORMAT_VERSION:
            raise ValueError(
                f"world spec format_version {self.format_version} is not supported "
                f"(this build reads version {WORLD_FORMAT_VERSION})"
            )
        names = [c.name for c in self.classes]
        if len(names) < 2 or len(set(names)) != len(names):
            raise ValueError(f"classes need at least 2 distinct names, got {names}")
        if len(names) > 255:
            raise ValueError(f"at most 255 surface classes fit the uint8 class map, got {len(names)}")
        if self.obstacle_class not in names:
            raise ValueError(f"obstacle_class {self.obstacle_class!r} is not one of the classes {names}")
        if self.cells < 16:
            raise ValueError(f"size_m / resolution gives only {self.cells} cells per side; need >= 16")
        return self

    @classmethod
    def parse(cls, text: str) -> WorldSpec:
        """``"SEED:DIFFICULTY"``, e.g. ``"3:high"``; difficulty is one of flat, low, mid, high."""
        match = _SPEC_TEXT.match(text)
        if match is None or match.group(2) not in RELIEF:
            raise ValueError(
                f"world must be SEED:DIFFICULTY with a non-negative integer seed and difficulty in "
                f"{sorted(RELIEF)}, e.g. '3:high'; got {text!r}"
            )
        return cls(seed=int(match.group(1)), difficulty=match.group(2))  # type: ignore[arg-type]

    @property
    def cells(self) -> int:
        """Cells per side; cell centres span exactly ``size_m``."""
        return round(self.size_m / self.resolution) + 1

    @property
    def world_id(self) -> str:
        """Stable, filename-safe name: ``w3-high``, plus a content hash when any other field differs."""
        base = f"w{self.seed}-{self.difficulty}"
        if self == WorldSpec(seed=self.seed, difficulty=self.difficulty):
            return base
        digest = hashlib.sha256(self.model_dump_json().encode()).hexdigest()[:8]
        return f"{base}-{digest}"

    def class_index(self, name: str) -> int:
        names = [c.name for c in self.classes]
        if name not in names:
            raise ValueError(f"unknown surface class {name!r}; this world has {names}")
        return names.index(name)

    def to_json(self) -> str:
        return json.dumps({"format": WORLD_FORMAT, **self.model_dump(mode="json")}, indent=2)

    @classmethod
    def from_json(cls, text: str) -> WorldSpec:
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise WorldFormatError(f"world spec is not JSON: {exc}") from exc
        if not isinstance(raw, dict) or raw.pop("format", None) != WORLD_FORMAT:
            raise WorldFormatError(f"not a world spec: the 'format' entry must be {WORLD_FORMAT!r}")
        version = raw.get("format_version")
        if version != WORLD_FORMAT_VERSION:
            raise WorldFormatError(
                f"world spec format_version {version!r} is not supported "
                f"(this build reads version {WORLD_FORMAT_VERSION})"
            )
        try:
            return cls.model_validate(raw)
        except ValidationError as exc:
            raise WorldFormatError(f"invalid world spec: {exc}") from exc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> WorldSpec:
        return cls.from_json(Path(path).read_text())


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


@dataclass(frozen=True)
class WheelSurface:
    """Where a wheel (a sphere) rests on the terrain: the terrain dilated by the sphere.

    ``maps[i, j] = [Z, dZ/dx, dZ/dy, mu]`` at world ``origin + (j, i) * resolution``, with ``Z`` the
    height (m) of the centre of a sphere of ``radius`` resting on the terrain above that point. A sphere
    whose centre lies below ``Z`` penetrates the terrain by about ``(Z - z) * n_z``, along the normal
    ``n ~ (-dZ/dx, -dZ/dy, 1)``. Bilinear interpolation makes height and normal continuous in the wheel
    position, unlike per-triangle heightfield collisions whose contacts appear and vanish at cell edges.
    ``mu`` is the surface classes' friction multiplier blurred by a Gaussian over the tyre patch, so a
    tyre straddling two classes gets a blend and its friction never jumps from one cell to the next.
    """

    maps: np.ndarray  # (H', W', 4) float64: Z (m), dZ/dx, dZ/dy, friction multiplier
    origin: tuple[float, float]  # m, world (x, y) of cell (0, 0)
    resolution: float  # m per cell
    radius: float  # m

    @classmethod
    def build(cls, world: World, radius: float, friction_blur_m: float, upsample: int = 2) -> WheelSurface:
        """Dilate ``world``'s elevation (bilinearly upsampled ``upsample`` times) by a ``radius`` m sphere,
        and blur its class friction by a Gaussian of ``friction_blur_m`` m."""
        if radius <= 0 or friction_blur_m <= 0:
            raise ValueError(
                f"wheel radius and friction blur must be positive, got {radius}, {friction_blur_m}"
            )
        res = world.resolution / upsample
        n = world.spec.cells
        fine = np.linspace(0, n - 1, (n - 1) * upsample + 1)
        i0 = np.minimum(np.floor(fine).astype(np.intp), n - 2)
        t = fine - i0

        def upsampled(field_: np.ndarray) -> np.ndarray:
            rows = field_[i0] * (1 - t)[:, None] + field_[i0 + 1] * t[:, None]
            return rows[:, i0] * (1 - t)[None, :] + rows[:, i0 + 1] * t[None, :]

        ground = upsampled(world.elevation.astype(np.float64))
        class_friction = np.array([c.friction for c in world.spec.classes])[world.classes]
        edge = int(np.ceil(4 * friction_blur_m / world.resolution))  # the FFT blur wraps; pad past its reach
        blurred = smooth(np.pad(class_friction, edge, mode="edge"), friction_blur_m, world.resolution)
        friction = upsampled(blurred[edge:-edge, edge:-edge])
        reach = int(np.floor(radius / res))
        padded = np.pad(ground, reach, mode="edge")
        height = np.full_like(ground, -np.inf)
        size = ground.shape[0]
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                d2 = (di * di + dj * dj) * res * res
                if d2 <= radius * radius:
                    shifted = padded[reach + di : reach + di + size, reach + dj : reach + dj + size]
                    height = np.maximum(height, shifted + np.sqrt(radius * radius - d2))
        # A fine cell of blur evens out the kinks the discrete max leaves; they would kick the wheels.
        pad = 4 * upsample
        height = smooth(np.pad(height, pad, mode="edge"), res, res)[pad:-pad, pad:-pad]
        grad_y, grad_x = np.gradient(height, res)
        maps = np.stack([height, grad_x, grad_y, friction], axis=-1)
        return cls(np.ascontiguousarray(maps), world.origin, res, radius)

    def query(self, xy: np.ndarray) -> np.ndarray:
        """(N, 4) bilinear ``[Z, dZ/dx, dZ/dy, mu]`` at world points ``xy`` (N, 2) float64 m, border-clamped.

        Called for every wheel at every physics step, hence the few, plain numpy operations.
        """
        h, w = self.maps.shape[:2]
        cells = np.minimum(
            np.maximum((xy - self.origin) / self.resolution, 0.0), (w - 1.000001, h - 1.000001)
        )
        corner = cells.astype(np.intp)
        frac = cells - corner
        k = corner[:, 1] * w + corner[:, 0]
        c = self.maps.reshape(-1, self.maps.shape[2])[k[:, None] + (0, 1, w, w + 1)]  # (N, 4, 4)
        tx, ty = frac[:, :1], frac[:, 1:]
        low = c[:, 0] + (c[:, 1] - c[:, 0]) * tx
        high = c[:, 2] + (c[:, 3] - c[:, 2]) * tx
        return low + (high - low) * ty


def slope_deg(elevation: np.ndarray, resolution: float) -> np.ndarray:
    """(H, W) slope angle in degrees from central differences of an (H, W) elevation map (m)."""
    if elevation.ndim != 2:
        raise ValueError(f"elevation must be (H, W), got shape {elevation.shape}")
    gy, gx = np.gradient(elevation.astype(np.float64), resolution)
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def smooth(field_: np.ndarray, sigma_m: float, resolution: float) -> np.ndarray:
    """(H, W) field low-passed by a Gaussian of ``sigma_m`` metres (FFT, periodic borders)."""
    h, w = field_.shape
    ky = np.fft.fftfreq(h, d=resolution)[:, None]  # 1/m
    kx = np.fft.rfftfreq(w, d=resolution)[None, :]
    kernel = np.exp(-2 * (np.pi * sigma_m) ** 2 * (kx**2 + ky**2))
    return np.fft.irfft2(np.fft.rfft2(field_) * kernel, s=(h, w))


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
