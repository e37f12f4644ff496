"""The sizes of one Table I run (:class:`PredictionSettings`), and the conventions its parts share: the
key a model's results go under (:func:`model_key`) and the wall time of a phase (:func:`timed`)."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from vertiakd.config import DT, Preset


@dataclass(frozen=True)
class PredictionSettings:
    """Sizes of one Table I run (defaults: :meth:`from_preset`)."""

    horizon: int  # steps of autoregressive prediction (and of every scratch / held-out trajectory)
    adapt_trajectories: int  # trajectories of L steps behind the main prior (paper: three)
    adapt_minutes: float  # minutes of driving behind the second prior
    scratch_trajectories: int  # From Scratch training trajectories (paper: 400)
    heldout_windows: int  # held-out windows scored per vehicle (at most)
    scratch_steps: int  # gradient steps of the From Scratch function encoder
    minutes: float  # simulated minutes collected per novel vehicle, spread evenly over the worlds
    episode_seconds: float  # s, longest collected episode
    seed: int = 0
    # From Scratch bases trained per vehicle, seeds seed, seed + 1, ...: their 64-step errors spread by
    # about a quarter between training seeds on the same data, so one run alone decides little.
    scratch_seeds: int = 1
    workers: int = 2  # parallel processes of the collection and of the From Scratch trainings
    path_windows: int = 3  # held-out windows drawn in the path plot

    @classmethod
    def from_preset(cls, cfg: Preset, **overrides: Any) -> PredictionSettings:
        """Sizes from the preset's ``eval``, ``collect`` and ``function_encoder`` sections."""
        base: dict[str, Any] = {
            "horizon": cfg.eval.horizon,
            "adapt_trajectories": 3,
            "adapt_minutes": 1.0,
            "scratch_trajectories": cfg.eval.scratch_trajectories,
            "heldout_windows": cfg.eval.heldout_windows,
            "scratch_steps": cfg.function_encoder.steps,
            "minutes": cfg.collect.novel_minutes,
            "episode_seconds": cfg.collect.episode_seconds,
            "seed": cfg.seed,
        }
        return cls(**(base | overrides))

    def __post_init__(self) -> None:
        counts = (
            "horizon",
            "adapt_trajectories",
            "scratch_trajectories",
            "heldout_windows",
            "scratch_steps",
            "scratch_seeds",
        )
        bad = [n for n in counts if getattr(self, n) < 1]
        bad += [n for n in ("adapt_minutes", "minutes", "episode_seconds") if not getattr(self, n) > 0]
        if bad:
            raise ValueError(f"prediction settings must be positive: {', '.join(bad)}")


def minute_trajectories(settings: PredictionSettings, window: int) -> int:
    """Trajectories of ``window`` steps that hold at least ``adapt_minutes`` of driving."""
    return math.ceil(settings.adapt_minutes * 60 / DT / window)


def model_key(family: str, mode: str = "", subset: str = "") -> str:
    """The key a model's results go under: ``family[/mode][/subset]``, e.g. ``vertiakd/c/trajectories``."""
    return "/".join(p for p in (family, mode, subset) if p)


@contextmanager
def timed(seconds: dict[str, float], phase: str) -> Iterator[None]:
    """Record the wall time of the ``with`` block in ``seconds[phase]`` (s, two decimals)."""
    start = time.perf_counter()
    yield
    seconds[phase] = round(time.perf_counter() - start, 2)
