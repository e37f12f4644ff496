"""The sizes of one Table II run (:class:`FewShotSettings`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from vertiakd.experiments.prediction.settings import PredictionSettings


@dataclass(frozen=True)
class FewShotSettings:
    """Table II: every baseline fit on the training fleet once per seed, adapted to each novel vehicle with
    each amount of its data, scored on Table I's held-out windows (``prediction`` decides the split, the
    horizon and the collection, so that the windows are Table I's)."""

    prediction: PredictionSettings
    seeds: int = 3  # fits per baseline (seeds prediction.seed, +1, ...): the spread of a result
    trajectories: tuple[int, ...] = (3, 400)  # adaptation data: trajectories of the novel vehicle (paper)
    segment_length: int = 16  # steps per fleet training segment (the basis' training rollouts are 16)
    max_segments: int = 2000  # per training vehicle, a seeded subsample beyond it
    baselines: tuple[str, ...] = field(default=("maml", "anycar", "anycar_terrain"))

    def __post_init__(self) -> None:
        bad = [n for n in ("seeds", "segment_length", "max_segments") if getattr(self, n) < 1]
        if (
            not self.trajectories
            or min(self.trajectories) < 1
            or len(set(self.trajectories)) != len(self.trajectories)
        ):
            bad.append("trajectories (distinct, >= 1)")
        if not self.baselines:
            bad.append("baselines (at least one)")
        if bad:
            raise ValueError(f"few-shot settings must be positive: {', '.join(bad)}")
        if max(self.trajectories) > self.prediction.scratch_trajectories and max(self.trajectories) > (
            self.prediction.adapt_trajectories
        ):
            raise ValueError(
                f"{max(self.trajectories)} adaptation trajectories exceed the split's "
                f"{self.prediction.scratch_trajectories} From Scratch trajectories"
            )
