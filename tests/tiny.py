"""A real, tiny library for tests: a short simulated fleet dataset and a bundle trained on it with the
quick preset's architecture and a handful of steps per stage (built once per test session)."""

from __future__ import annotations

from pathlib import Path

from vertiakd.config import Preset, VehicleConfig, preset

TINY_VEHICLES = (
    ("tiny-a", VehicleConfig.parse("0.6,0.65,0.8")),
    ("tiny-b", VehicleConfig.parse("1.8,0.85,1.6")),
    ("tiny-c", VehicleConfig.parse("1.2,0.75,1.2")),
)
TINY_WORLD = "1:low"
TINY_MINUTES = 1.0
TINY_EPISODE_S = 20.0


def tiny_preset() -> Preset:
    q = preset("quick")
    return q.model_copy(
        update={
            "autoencoder": q.autoencoder.model_copy(update={"steps": 30}),
            "encoder": q.encoder.model_copy(
                update={"max_iters": 20, "eval_every": 10, "pool_refresh": 10, "eval_windows": 64}
            ),
            "descriptors": q.descriptors.model_copy(update={"k_max": 4, "ood_repeats": 16}),
            "function_encoder": q.function_encoder.model_copy(update={"steps": 4}),
            "coefficients": q.coefficients.model_copy(update={"refine_steps": 3, "refine_trajectories": 8}),
        }
    )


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
