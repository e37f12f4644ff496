"""The small versioned file that rebuilds a world exactly (:class:`WorldSpec`: seed, difficulty, surface
classes with their friction, class layout scale) and the relief of each difficulty;
:func:`sim.terrain.generate` builds the world from it."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

WORLD_FORMAT = "vertiakd-world"
WORLD_FORMAT_VERSION = 1
Difficulty = Literal["flat", "low", "mid", "high"]
_SPEC_TEXT = re.compile(r"^\s*(\d+)\s*:\s*([a-z]+)\s*$")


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
