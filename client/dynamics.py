"""The function encoder as MPPI dynamics, with cheap terrain conditioning from the vehicle's local map.

State packing (what :class:`client.mppi.MPPI` carries for every sample):
``[world pose (6), x_in (8 + 2H)]`` = ``[x, y, z, roll, pitch, yaw, 0, 0, 0, roll, pitch, 0, yaw_rate, v,
yaw_rate - yaw_rate_{t-1}, v - v_{t-1}, ...]`` (m, rad, rad/s, m/s): the basis' state input with the
change of its rates over ``history`` earlier steps (:func:`vertiakd.function_encoder.with_history`), plus, for
:class:`FunctionEncoderDynamics` built with ``variance=True``, the predictive variance ``diag(G P G^T)``
(6) of the step that led to the state, for ``[dx, dy, dz, droll, dpitch, dyaw]`` (m^2, rad^2), last.

Terrain conditioning
--------------------
Training re-crops a vehicle-aligned patch at every predicted pose and encodes it with the terrain
autoencoders (:class:`vertiakd.training_data.MapTerrain`); for K x T samples per control step that is far too
slow (K = 256, T = 20: 5120 patches, ~30 GFLOP). The encoders are convolutional, so a :class:`TerrainField`
encodes the whole local map once per control step instead, in ``yaw_bins`` orientations: for bin k of
heading ``2 pi k / yaw_bins`` the map is resampled onto a lattice whose rows run along that heading and
whose columns run to its left (the patch axes of :mod:`vertiakd.patches`), centred on the vehicle, with
elevation relative to the terrain under the vehicle, and encoded. A sample's terrain tokens are then
the feature cells at the world points of its patch's feature grid, read bilinearly from the two bins
nearest its yaw and blended linearly in yaw, then attended to by the basis on their raw channels.

The approximation, against exact re-crop + re-encode: features near a patch's border see the terrain
beyond it (a patch's encoder sees zero padding there), elevation is relative to the terrain under the
vehicle now rather than under each predicted pose, and a yaw between two bins blends their features.
A vehicle at the field's centre heading along a bin, with a field of the patch's size, gets exactly
the patch's tokens. ``bench/terrain.py`` measures the difference on recorded drives.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiakd.autoencoder import TerrainEncoder
from vertiakd.config import CONTROL_DIM, DT, NEXT_STATE_DIM, STATE_DIM, PatchConfig
from vertiakd.devices import on_device
from vertiakd.frames import compose
from vertiakd.function_encoder import FoldedWeights, TerrainConditionedBasis, advance, initial_state
from vertiakd.patches import GridMap, normalize_elevation, normalize_rgb, patch_offsets
from vertiakd.tracing import trace
from vertiakd.wire import POSE_DIM

VARIANCE_DIM = NEXT_STATE_DIM  # diag(G P G^T) of the step's increment, the last columns when carried


def _check(t: Tensor, shape: tuple[int | None, ...], name: str) -> None:
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape, strict=True)):
        dims = ", ".join("*" if s is None else str(s) for s in shape)
        want = f"({dims},)" if len(shape) == 1 else f"({dims})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def read_features(
    atlas: Tensor, centre: Tensor, poses: Tensor, offsets: Tensor, cell_m: float, yaw_bins: int
) -> Tensor:
    """Terrain features (N, 2C, h, w) at world poses (N, 6) from an encoded field.

    Args:
        atlas: (1, 2C, cells, yaw_bins * cells) elevation then semantic features, one tile per bin.
        centre: (2,) world (x, y) (m) of the tiles' centre.
        offsets: (h, w, 2) body-frame (forward, left) offsets (m) of the token grid.
        cell_m: m per feature cell.
    """
    n, (h, w) = poses.shape[0], offsets.shape[:2]
    cells = atlas.shape[2]
    yaw = poses[:, 5]
    position = torch.remainder(yaw, 2 * math.pi) * (yaw_bins / (2 * math.pi))
    lower = position.floor().clamp(max=yaw_bins - 1)  # remainder may round up to 2 pi
    bins = torch.cat([lower, torch.remainder(lower + 1, yaw_bins)])  # (2N,) the two bins around each yaw
    heading = bins * (2 * math.pi / yaw_bins)
    delta = yaw.repeat(2) - heading  # each sample's yaw relative to each of its bins' headings
    cd, sd = torch.cos(delta), torch.sin(delta)
    ch, sh = torch.cos(heading), torch.sin(heading)
    dx, dy = (poses[:, 0] - centre[0]).repeat(2), (poses[:, 1] - centre[1]).repeat(2)
    # The tile cell of a token at body offset (f, l): row = (along + f cos(delta) - l sin(delta)) / cell
    # + half, column = (across + f sin(delta) + l cos(delta)) / cell + half, in grid_sample's [-1, 1]
    # (align_corners=True): one affine map of (f, l) per sample and bin, applied as one batched matmul.
    half = (cells - 1) / 2
    sx, sy = 2 / (yaw_bins * cells - 1), 2 / (cells - 1)
    tile = bins * cells
    linear = torch.stack([sd * sx, cd * sy, cd * sx, -sd * sy], -1).reshape(-1, 2, 2) / cell_m
    col = (-sh * dx + ch * dy) / cell_m + half + tile
    row = (ch * dx + sh * dy) / cell_m + half
    offset = torch.stack([col * sx - 1, row * sy - 1], -1)[:, None]  # (2N, 1, 2)
    # Clamped to each bin's own tile, so that off-map points repeat its border cells.
    lo = torch.stack([tile * sx - 1, torch.full_like(tile, -1.0)], -1)[:, None]
    hi = torch.stack([(tile + 2 * half) * sx - 1, torch.ones_like(tile)], -1)[:, None]
    grid = torch.baddbmm(offset, offsets.reshape(1, -1, 2).expand(2 * n, -1, -1), linear).clamp(lo, hi)
    read = F.grid_sample(atlas, grid.reshape(1, 1, -1, 2), mode="bilinear", align_corners=True)
    read = read.reshape(-1, 2, n, h * w)  # (2C, 2, N, h*w)
    blend = position - lower  # (N,) weight of the upper bin
    return torch.lerp(read[:, 0], read[:, 1], blend[:, None]).transpose(0, 1).reshape(n, -1, h, w)


class TerrainField:
    """The terrain features of one local map in ``yaw_bins`` orientations, readable at any poses.

    Args:
        basis: the function encoder (its ``feature_shape`` gives the token grid).
        terrain: the terrain autoencoders' encoders.
        patch: the library's patch size and resolution (the lattice spacing is the patch resolution).
        local_map: ``[elevation_m, r, g, b]`` map around the vehicle (e.g. ``LocalMapMsg.grid_map()``).
        centre: (2,) world (x, y) (m) of the lattice centre, normally the vehicle's position.
        yaw_bins: orientations encoded (4: every 90 degrees, exact resampling of an axis-aligned map).
        size: lattice side in pixels, a multiple of patch size / feature side; default: the map's side
            rounded up to one.

    The map is resampled on the CPU (where the vehicle's map arrives) and encoded on the device of
    ``basis`` and ``terrain``, where the atlas, centre and offsets then live.
    """

    def __init__(
        self,
        basis: TerrainConditionedBasis,
        terrain: TerrainEncoder,
        patch: PatchConfig,
        local_map: GridMap,
        centre: Tensor,
        yaw_bins: int = 4,
        size: int | None = None,
    ) -> None:
        c, h, _ = basis.feature_shape
        if terrain.feature_shape != basis.feature_shape or terrain.patch_size != patch.size:
            raise ValueError(
                f"terrain encoder ({terrain.patch_size} px -> {terrain.feature_shape}) does not fit the "
                f"basis ({basis.feature_shape}) and patch size {patch.size}"
            )
        if yaw_bins < 1:
            raise ValueError(f"yaw_bins must be >= 1, got {yaw_bins}")
        centre = torch.as_tensor(centre, dtype=torch.float32).cpu()
        _check(centre, (2,), "centre")
        device = next(basis.parameters()).device
        stride = patch.size // h  # map pixels per feature cell
        size = size or stride * math.ceil(max(local_map.shape) / stride)
        if size % stride:
            raise ValueError(f"size must be a multiple of {stride} (patch size / feature side), got {size}")
        self.basis, self.yaw_bins, self.centre = basis, yaw_bins, centre.to(device)
        self.cell_m = stride * patch.resolution  # m per feature cell
        # (h, w, 2) token (forward, left), m
        self.offsets = torch.stack(patch_offsets(h, self.cell_m), -1).to(device)
        forward, left = patch_offsets(size, patch.resolution)  # (size, size) lattice offsets, m
        headings = torch.arange(yaw_bins, dtype=torch.float32) * (2 * math.pi / yaw_bins)
        cos, sin = torch.cos(headings)[:, None, None], torch.sin(headings)[:, None, None]
        wx = centre[0] + cos * forward - sin * left  # (B, size, size)
        wy = centre[1] + sin * forward + cos * left
        values = local_map.sample(wx, wy)  # (B, size, size, 4)
        ground = local_map.sample(centre[:1], centre[1:])[0, 0]  # m, terrain under the centre
        elev = normalize_elevation(values[..., 0] - ground, terrain.elevation_scale)[:, None].to(device)
        rgb = normalize_rgb(values[..., 1:4]).to(device)
        with torch.no_grad():
            feats = torch.cat([terrain.elev(elev), terrain.sem(rgb)], 1)  # (B, 2C, cells, cells)
        cells = size // stride
        # One atlas, the bins' tiles side by side along the columns; channels-last storage makes each
        # point's channels one contiguous read in grid_sample.
        atlas = feats.permute(2, 0, 3, 1).reshape(cells, yaw_bins * cells, 2 * c)
        self.atlas = atlas.contiguous().permute(2, 0, 1)[None]  # (1, 2C, cells, B * cells)

    def features(self, poses: Tensor) -> Tensor:
        """Elevation then semantic features (N, 2C, h, w) at world poses (N, 6)."""
        _check(poses, (None, POSE_DIM), "poses")
        return read_features(
            self.atlas, self.centre, poses.to(self.atlas), self.offsets, self.cell_m, self.yaw_bins
        )


class _Step(nn.Module):
    """One dynamics step as a function of its tensor inputs only, so that it can be traced once and then
    run with new coefficients, covariance and maps."""

    offsets: Tensor  # (h, w, 2) token offsets, m (a buffer)

    def __init__(self, basis: TerrainConditionedBasis, offsets: Tensor, cell_m: float, yaw_bins: int):
        super().__init__()
        self.basis, self.cell_m, self.yaw_bins = basis, cell_m, yaw_bins
        self.packed_dim = POSE_DIM + basis.state_dim
        self.register_buffer("offsets", offsets)
        # The basis is fixed on the vehicle (RLS adapts alpha only): fold its weights once, not per step.
        with torch.no_grad():
            self.folded: FoldedWeights = basis.folded_weights()

    def forward(
        self, state: Tensor, u: Tensor, alpha: Tensor, covariance: Tensor, atlas: Tensor, centre: Tensor
    ) -> Tensor:
        pose, x = state[:, :POSE_DIM], state[:, POSE_DIM : self.packed_dim]
        feats = read_features(atlas, centre, pose, self.offsets, self.cell_m, self.yaw_bins)
        c = feats.shape[1] // 2
        h = self.basis.features(x, u, feats[:, :c], feats[:, c:])
        G = self.basis.increments(x, h, self.folded)  # (K, 6, K_b)
        x_next = initial_state(x) + G @ alpha
        parts = [compose(pose, x_next), advance(x, x_next, DT)]
        if state.shape[1] > self.packed_dim:
            parts.append(((G @ covariance) * G).sum(-1))  # diag(G P G^T), (K, 6)
        return torch.cat(parts, 1)


class FunctionEncoderDynamics:
    """``(state (K, n), u (K, 2), t) -> state (K, n)``: one function-encoder step for every sample.

    ``n = 6 + 8 + 2H`` (pose, x_in: :attr:`packed_dim`), plus 6 with ``variance=True``, where each state
    ends in ``diag(G P G^T)``
    (6) of the step that led to it, P being ``covariance``. Call :meth:`set_map` with the vehicle's
    local map and pose before rolling out (once per control step); ``alpha`` (K_b,) and ``covariance``
    (K_b, K_b) may be replaced at any time (RLS updates them).

    ``trace=True`` runs the step through ``torch.jit.trace`` (traced on the first call for each sample
    count and map size; 10-20% faster than eager on the CPU: Python overhead).

    ``device``: where the rollouts compute. Off the CPU the dynamics hold their own copies of the basis
    and the terrain encoders there (the library's stay where they are, for RLS on the CPU); alpha, the
    covariance, :meth:`pack`'s states and the terrain field live there too.
    """

    def __init__(
        self,
        basis: TerrainConditionedBasis,
        terrain: TerrainEncoder,
        patch: PatchConfig,
        alpha: Tensor,
        *,
        variance: bool = False,
        yaw_bins: int = 4,
        trace: bool = True,
        device: torch.device | str = "cpu",
    ) -> None:
        self.device = torch.device(device)
        self.basis, self.terrain = (
            on_device(basis, self.device).eval(),
            on_device(terrain, self.device).eval(),
        )
        self.patch = patch
        self.variance, self.yaw_bins, self.trace = variance, yaw_bins, trace
        self.packed_dim = POSE_DIM + basis.state_dim  # [world pose (6), x_in (8 + 2H)]
        self.state_dim = self.packed_dim + (VARIANCE_DIM if variance else 0)
        k = basis.n_basis
        self.alpha = alpha
        self.covariance = torch.zeros(k, k)
        self.field: TerrainField | None = None
        self._step: _Step | None = None
        self._traced: dict[tuple[int, ...], Callable[..., Tensor]] = {}
        self._tracing = threading.Lock()  # MPPI workers call concurrently; each shape is traced once

    @property
    def alpha(self) -> Tensor:
        """Coefficients (K_b,) float32, on :attr:`device`."""
        return self._alpha

    @alpha.setter
    def alpha(self, value: Tensor) -> None:
        a = torch.as_tensor(value).to(self.device, torch.float32)
        _check(a, (self.basis.n_basis,), "alpha")
        if not bool(torch.isfinite(a).all()):
            raise ValueError("alpha must be finite")
        self._alpha = a.clone()

    @property
    def covariance(self) -> Tensor:
        """P (K_b, K_b) float32 of alpha (zeros until set), used with ``variance=True``; on :attr:`device`."""
        return self._covariance

    @covariance.setter
    def covariance(self, value: Tensor) -> None:
        p = torch.as_tensor(value).to(self.device, torch.float32)
        _check(p, (self.basis.n_basis, self.basis.n_basis), "covariance")
        if not bool(torch.isfinite(p).all()):
            raise ValueError("covariance must be finite")
        self._covariance = p.clone()

    def set_map(self, local_map: GridMap, pose: Tensor) -> None:
        """Encode ``local_map`` around the vehicle's world pose (6,) for the next rollouts."""
        pose = torch.as_tensor(pose, dtype=torch.float32)
        _check(pose, (POSE_DIM,), "pose")
        self.field = TerrainField(self.basis, self.terrain, self.patch, local_map, pose[:2], self.yaw_bins)
        if self._step is None:
            self._step = _Step(self.basis, self.field.offsets, self.field.cell_m, self.yaw_bins)

    def pack(self, pose: Tensor, x: Tensor) -> Tensor:
        """The packed state (n,) of a vehicle at world pose (6,) with the basis' state input x (8 + 2H,)
        (:func:`vertiakd.function_encoder.with_history`; zero variance), on :attr:`device`."""
        pose, x = torch.as_tensor(pose, dtype=torch.float32), torch.as_tensor(x, dtype=torch.float32)
        _check(pose, (POSE_DIM,), "pose")
        _check(x, (self.basis.state_dim,), "x")
        return torch.cat([pose, x, pose.new_zeros(self.state_dim - self.packed_dim)]).to(self.device)

    @torch.no_grad()
    def __call__(self, state: Tensor, u: Tensor, t: int = 0) -> Tensor:
        if self.field is None or self._step is None:
            raise RuntimeError("call set_map(local_map, pose) before rolling out")
        _check(state, (None, self.state_dim), "state")
        _check(u, (state.shape[0], CONTROL_DIM), "u")
        inputs = (state, u, self._alpha, self._covariance, self.field.atlas, self.field.centre)
        if not self.trace:
            return self._step(*inputs)
        key = (state.shape[0], *self.field.atlas.shape)
        traced = self._traced.get(key)
        if traced is None:
            with self._tracing:
                traced = self._traced.get(key)
                if traced is None:
                    traced = trace(self._step, inputs)  # shapes frozen per key
                    self._traced[key] = traced
        return traced(*inputs)


def planar_variance(state: Tensor, u: Tensor, t: int) -> Tensor:
    """Predicted variance of the step's planar displacement, var(dx) + var(dy) (m^2) -> (K,).

    A :data:`client.costs.UncertaintyFn` for states of :class:`FunctionEncoderDynamics` with variance,
    which end in the step's variance (6): ``[..., var(dx), var(dy), ...]``.
    """
    if state.ndim != 2 or state.shape[1] < POSE_DIM + STATE_DIM + VARIANCE_DIM:
        raise ValueError(
            f"state must be (K, n) with n >= {POSE_DIM + STATE_DIM + VARIANCE_DIM} (pose, x_in, variance), "
            f"got {tuple(state.shape)}"
        )
    return state[:, -VARIANCE_DIM] + state[:, 1 - VARIANCE_DIM]
