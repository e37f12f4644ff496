"""The settings of the one-step MLP and its training."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OneStepSettings:
    """The MLP and its training."""

    steps: int = 8000  # most Adam steps of the one-step phase
    batch: int = 256  # transitions per step
    lr: float = 1e-3
    hidden: int = 128  # width of both hidden layers
    terrain_dim: int = 32  # fused terrain features
    val_fraction: float = 0.1  # From Scratch trajectories held back for early stopping
    eval_every: int = 200  # steps between validation losses
    patience: int = 10  # validation losses without a gain before training stops
    seed: int = 0  # initialisation, batch draws and the validation split
    # Optional second phase on the function encoder's own loss (rollouts of finetune_horizon steps).
    finetune_steps: int = 0
    finetune_horizon: int = 16
    finetune_batch: int = 32  # rollout segments per step
    finetune_lr: float = 3e-4

    def __post_init__(self) -> None:
        positive: tuple[str, ...] = ("steps", "batch", "hidden", "terrain_dim", "eval_every", "patience")
        positive += ("finetune_horizon", "finetune_batch")
        bad = [n for n in positive if getattr(self, n) < 1]
        bad += [n for n in ("lr", "finetune_lr") if not getattr(self, n) > 0]
        if self.finetune_steps < 0:
            bad.append("finetune_steps")
        if not 0 < self.val_fraction < 1:
            bad.append("val_fraction (in (0, 1))")
        if bad:
            raise ValueError(f"one-step settings must be positive: {', '.join(bad)}")
