"""The one-step MLP: state input, control and fused terrain features to the increment, with its input
and output normalisation."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from vertiakd.config import CONTROL_DIM, NEXT_STATE_DIM
from vertiakd.function_encoder import input_dim


def _safe(std: Tensor) -> Tensor:
    """Unit scale where a column never varies (the zero columns of x_t)."""
    return torch.where(std > 1e-8, std, torch.ones_like(std))


class OneStepMLP(nn.Module):
    """``forward(x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> y (N, 6)`` (m, rad):
    the increment x_{t+1} - s0, from [normalised x_in, u, fused terrain features] through two SiLU
    layers. :meth:`normalized` gives the output before its de-normalisation (the training target)."""

    x_mean: Tensor
    x_std: Tensor
    elev_mean: Tensor
    elev_std: Tensor
    sem_mean: Tensor
    sem_std: Tensor
    y_mean: Tensor
    y_std: Tensor

    def __init__(
        self, feature_shape: tuple[int, int, int], history: int, hidden: int = 128, terrain_dim: int = 32
    ) -> None:
        super().__init__()
        if len(feature_shape) != 3 or min(feature_shape) < 1:
            raise ValueError(f"feature_shape must be (C, H, W) positive, got {feature_shape}")
        self.feature_shape = tuple(int(v) for v in feature_shape)
        self.history, self.state_dim = int(history), input_dim(history)
        channels = self.feature_shape[0]
        self.terrain = nn.Linear(2 * math.prod(self.feature_shape), terrain_dim)
        self.net = nn.Sequential(
            nn.Linear(self.state_dim + CONTROL_DIM + terrain_dim, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, NEXT_STATE_DIM),
        )
        for name, size in (("x", self.state_dim), ("elev", channels), ("sem", channels)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))
        self.register_buffer("y_mean", torch.zeros(NEXT_STATE_DIM))
        self.register_buffer("y_std", torch.ones(NEXT_STATE_DIM))

    @torch.no_grad()
    def fit_normalization(self, x: Tensor, y: Tensor, elev: Tensor, sem: Tensor) -> None:
        """Input and output statistics of training transitions: x (M, 8 + 2H), increments y (M, 6), terrain
        maps (M, C, H, W) per channel."""
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(_safe(x.std(0)))
        self.y_mean.copy_(y.mean(0))
        self.y_std.copy_(_safe(y.std(0)))
        for feats, mean, std in ((elev, self.elev_mean, self.elev_std), (sem, self.sem_mean, self.sem_std)):
            flat = feats.transpose(0, 1).reshape(feats.shape[1], -1)
            mean.copy_(flat.mean(1))
            std.copy_(_safe(flat.std(1)))

    def normalized(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """The z-scored increment (N, 6)."""

        def maps(f: Tensor, mean: Tensor, std: Tensor) -> Tensor:
            return ((f.to(mean) - mean[:, None, None]) / std[:, None, None]).flatten(1)

        terrain = self.terrain(
            torch.cat([maps(elev, self.elev_mean, self.elev_std), maps(sem, self.sem_mean, self.sem_std)], -1)
        )
        xn = (x.to(self.x_mean) - self.x_mean) / self.x_std
        return self.net(torch.cat([xn, u.to(xn), terrain], -1))

    def forward(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        return self.normalized(x, u, elev, sem) * self.y_std + self.y_mean
