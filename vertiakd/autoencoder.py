"""Terrain autoencoders (paper, Sec. IV-A) and the per-timestep terrain embedding used downstream.

Two separate convolutional autoencoders, one for elevation patches (1 channel) and one for RGB
semantic patches (3 channels), share the same encoder architecture and differ only in their input
channels. Each maps a normalised S x S patch to a (C, H, W) spatial feature map
(``AutoencoderConfig.feature_shape``; paper 128x128 -> 18x16x16) and is trained with an MSE
reconstruction loss.

Downstream, a :class:`TerrainEncoder` (both trained encoders) turns raw stored patches into
:class:`TerrainFeatures`: the spatial maps, reshaped into tokens for cross-attention, and the
flattened vector ``e_t = [e_elev, e_sem]`` (paper, Sec. III-A) used by the mobility encoder and the
terrain signatures of the triplet sampler.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from rich.progress import Progress
from torch import nn

from vertiakd.config import AutoencoderConfig, PatchConfig
from vertiakd.devices import autocast, check_precision
from vertiakd.logs import RowsOf
from vertiakd.patches import normalize_elevation, normalize_rgb

PatchKind = Literal["elevation", "rgb"]
CHANNELS: dict[str, int] = {"elevation": 1, "rgb": 3}


def normalize_patches(
    raw: np.ndarray | torch.Tensor, kind: PatchKind, elevation_scale: float
) -> torch.Tensor:
    """Raw stored patches -> model input (N, C_in, S, S) float32 in [-1, 1].

    ``raw`` is (N, S, S) elevation in metres (``kind="elevation"``) or (N, S, S, 3) RGB in 0..255
    (``kind="rgb"``), as stored in a log.
    """
    if kind == "elevation":
        if raw.ndim != 3 or raw.shape[1] != raw.shape[2]:
            raise ValueError(f"elevation patches must be (N, S, S), got shape {tuple(raw.shape)}")
        return normalize_elevation(raw, elevation_scale)[:, None]
    if kind == "rgb":
        if raw.ndim != 4 or raw.shape[1] != raw.shape[2] or raw.shape[3] != 3:
            raise ValueError(f"RGB patches must be (N, S, S, 3), got shape {tuple(raw.shape)}")
        return normalize_rgb(raw)
    raise ValueError(f"patch kind must be 'elevation' or 'rgb', got {kind!r}")


def _downsamplings(patch_size: int, feature_shape: tuple[int, int, int]) -> int:
    """Number of stride-2 stages taking an S x S patch to the H x W feature map."""
    _, h, w = feature_shape
    if h != w:
        raise ValueError(f"feature_shape must have square maps (C, H, H), got {feature_shape}")
    ratio = patch_size // h
    if patch_size % h or ratio & (ratio - 1):
        raise ValueError(
            f"patch size {patch_size} must be a power-of-two multiple of the feature map side {h}"
        )
    return ratio.bit_length() - 1


class ConvAutoencoder(nn.Module):
    """Convolutional autoencoder for one patch kind.

    Encoder: ``n`` stride-2 4x4 convs (``n = log2(S / H)``, the first from the input channels) -> 3x3
    conv to C channels, GELU between layers and none on the features. No layer runs at the full patch
    resolution: on a CPU the served prior encodes 2 x 600 patches per request, and a full-resolution
    stem cost most of that time. The decoder mirrors the encoder with transposed convs and ends in Tanh
    because inputs lie in [-1, 1].
    """

    def __init__(self, kind: PatchKind, patch_size: int, cfg: AutoencoderConfig):
        super().__init__()
        if kind not in CHANNELS:
            raise ValueError(f"patch kind must be 'elevation' or 'rgb', got {kind!r}")
        self.kind: PatchKind = kind
        self.patch_size = patch_size
        self.feature_shape: tuple[int, int, int] = cfg.feature_shape
        c_in, hid, c_feat = CHANNELS[kind], cfg.hidden, cfg.feature_shape[0]
        n_down = _downsamplings(patch_size, cfg.feature_shape)
        if n_down < 1:
            raise ValueError(
                f"the feature map {cfg.feature_shape} must be smaller than the {patch_size} px patch"
            )
        enc: list[nn.Module] = []
        dec: list[nn.Module] = [nn.Conv2d(c_feat, hid, 3, padding=1), nn.GELU()]
        for i in range(n_down):
            enc += [nn.Conv2d(c_in if i == 0 else hid, hid, 4, stride=2, padding=1), nn.GELU()]
            last = i == n_down - 1
            dec.append(nn.ConvTranspose2d(hid, c_in if last else hid, 4, stride=2, padding=1))
            dec.append(nn.Tanh() if last else nn.GELU())
        enc.append(nn.Conv2d(hid, c_feat, 3, padding=1))
        self.encoder = nn.Sequential(*enc)
        self.decoder = nn.Sequential(*dec)

    def _check(self, x: torch.Tensor) -> None:
        want = (CHANNELS[self.kind], self.patch_size, self.patch_size)
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(
                f"{self.kind} autoencoder expects normalised patches (N, {', '.join(map(str, want))}), "
                f"got shape {tuple(x.shape)}"
            )

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in, S, S) normalised patches -> (N, C, H, W) features."""
        self._check(x)
        return self.encoder(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in, S, S) -> reconstruction (N, C_in, S, S) in [-1, 1]."""
        return self.decoder(self.encode(x))


def reconstruction_loss(model: ConvAutoencoder, x: torch.Tensor) -> torch.Tensor:
    """Paper, Sec. IV-A: mean-squared reconstruction error of normalised patches ``x`` (N, C_in, S, S)."""
    return torch.mean((model(x) - x) ** 2)


def train_autoencoder(
    patches: np.ndarray | torch.Tensor | RowsOf,
    kind: PatchKind,
    cfg: AutoencoderConfig,
    patch: PatchConfig,
    *,
    seed: int,
    progress: Progress | None = None,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
) -> tuple[ConvAutoencoder, list[float]]:
    """Train one autoencoder with Adam (``cfg.lr``), batches of ``cfg.batch`` for ``cfg.steps`` steps.

    Args:
        patches: raw stored patches, (N, S, S) metres for ``"elevation"`` or (N, S, S, 3) 0..255 for
            ``"rgb"``; normalised one batch at a time so large uint8/float16 sets stay compact.
        kind: which autoencoder.
        seed: initialisation and batch sampling.
        progress: optional rich progress display; one task advances per step.
        device: where the steps run; patches stay on the CPU and the model is returned there.
        precision: ``fp32`` or ``bf16`` (:func:`vertiakd.devices.autocast`).

    Returns:
        the trained model (eval mode, on the CPU) and the training loss (MSE) of every step.
    """
    n = int(patches.shape[0])
    if n == 0:
        raise ValueError("no patches to train the autoencoder on")
    size = int(patches.shape[1])
    if size != patch.size:
        raise ValueError(f"patches are {size}x{size} but the preset's patch size is {patch.size}")
    normalize_patches(patches[:1], kind, patch.elevation_scale)  # shape check before any work
    check_precision(precision)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ConvAutoencoder(kind, size, cfg).to(device)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    task = progress.add_task(f"{kind} autoencoder", total=cfg.steps) if progress is not None else None
    history: list[float] = []
    model.train()
    for _ in range(cfg.steps):
        idx = torch.randint(n, (min(cfg.batch, n),), generator=gen).numpy()
        x = normalize_patches(patches[idx], kind, patch.elevation_scale).to(device)
        with autocast(device, precision):
            loss = reconstruction_loss(model, x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        if progress is not None and task is not None:
            progress.update(task, advance=1, description=f"{kind} autoencoder mse {history[-1]:.4f}")
    model.eval()
    return model.cpu(), history


@dataclass(frozen=True)
class TerrainFeatures:
    """Per-timestep terrain features: ``elev`` and ``sem`` (N, C, H, W) spatial maps."""

    elev: torch.Tensor
    sem: torch.Tensor

    def __post_init__(self) -> None:
        if self.elev.ndim != 4 or self.elev.shape != self.sem.shape:
            raise ValueError(
                f"elevation and semantic features must both be (N, C, H, W), "
                f"got {tuple(self.elev.shape)} and {tuple(self.sem.shape)}"
            )

    def __len__(self) -> int:
        return int(self.elev.shape[0])

    def tokens(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Spatial maps reshaped for cross-attention: two (N, H * W, C) token sequences (elev, sem)."""
        return self.elev.flatten(2).transpose(1, 2), self.sem.flatten(2).transpose(1, 2)

    def vector(self) -> torch.Tensor:
        """e_t = [e_elev, e_sem] (N, 2 * C * H * W), each map flattened in (C, H, W) order."""
        return torch.cat([self.elev.flatten(1), self.sem.flatten(1)], dim=1)


class TerrainEncoder(nn.Module):
    """The encoders of both trained autoencoders, applied to a timestep's pair of patches."""

    def __init__(self, elev: ConvAutoencoder, sem: ConvAutoencoder, elevation_scale: float):
        super().__init__()
        if elev.kind != "elevation" or sem.kind != "rgb":
            raise ValueError(f"need an elevation and an rgb autoencoder, got {elev.kind} and {sem.kind}")
        if elev.patch_size != sem.patch_size or elev.feature_shape != sem.feature_shape:
            raise ValueError("elevation and rgb autoencoders must share patch size and feature shape")
        self.elev = elev.encoder
        self.sem = sem.encoder
        self.patch_size = elev.patch_size
        self.feature_shape = elev.feature_shape
        self.elevation_scale = elevation_scale

    @property
    def vector_dim(self) -> int:
        """De, the length of e_t."""
        c, h, w = self.feature_shape
        return 2 * c * h * w

    def forward(self, elev: torch.Tensor, rgb: torch.Tensor) -> TerrainFeatures:
        """Normalised patches elev (N, 1, S, S) and rgb (N, 3, S, S) -> features (differentiable)."""
        s = self.patch_size
        if elev.ndim != 4 or tuple(elev.shape[1:]) != (1, s, s):
            raise ValueError(f"normalised elevation must be (N, 1, {s}, {s}), got {tuple(elev.shape)}")
        if rgb.ndim != 4 or tuple(rgb.shape[1:]) != (3, s, s) or rgb.shape[0] != elev.shape[0]:
            raise ValueError(f"normalised rgb must be ({elev.shape[0]}, 3, {s}, {s}), got {tuple(rgb.shape)}")
        return TerrainFeatures(self.elev(elev), self.sem(rgb))

    @torch.no_grad()
    def embed_raw(
        self, elev_patch: np.ndarray | torch.Tensor, rgb_patch: np.ndarray | torch.Tensor, batch: int = 1024
    ) -> TerrainFeatures:
        """Raw stored patches -> features on the CPU, in batches on the encoder's device, without gradients.

        Args:
            elev_patch: (N, S, S) elevation in metres relative to the ground under the vehicle.
            rgb_patch: (N, S, S, 3) RGB semantic patch, 0..255.
        """
        if elev_patch.shape[0] != rgb_patch.shape[0]:
            raise ValueError(f"{elev_patch.shape[0]} elevation patches but {rgb_patch.shape[0]} RGB patches")
        # Toggled only when needed: eval() walks every submodule, ~0.5 ms per served prior.
        was_training = self.training
        if was_training:
            self.eval()
        device = next(self.parameters()).device
        elev_out, sem_out = [], []
        for a in range(0, int(elev_patch.shape[0]), batch):
            e = normalize_patches(elev_patch[a : a + batch], "elevation", self.elevation_scale)
            r = normalize_patches(rgb_patch[a : a + batch], "rgb", self.elevation_scale)
            out = self(e.to(device), r.to(device))
            elev_out.append(out.elev.cpu())
            sem_out.append(out.sem.cpu())
        if was_training:
            self.train()
        if not elev_out:
            c, h, w = self.feature_shape
            empty = torch.zeros(0, c, h, w)
            return TerrainFeatures(empty, empty.clone())
        return TerrainFeatures(torch.cat(elev_out), torch.cat(sem_out))
