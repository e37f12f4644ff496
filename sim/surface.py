"""Where a wheel rests on a world and what friction its tyre patch feels (:class:`WheelSurface`, queried
at every physics step), and the Gaussian smoothing of grid fields that world generation uses too."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim.terrain import World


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


def smooth(field_: np.ndarray, sigma_m: float, resolution: float) -> np.ndarray:
    """(H, W) field low-passed by a Gaussian of ``sigma_m`` metres (FFT, periodic borders)."""
    h, w = field_.shape
    ky = np.fft.fftfreq(h, d=resolution)[:, None]  # 1/m
    kx = np.fft.rfftfreq(w, d=resolution)[None, :]
    kernel = np.exp(-2 * (np.pi * sigma_m) ** 2 * (kx**2 + ky**2))
    return np.fft.irfft2(np.fft.rfft2(field_) * kernel, s=(h, w))
