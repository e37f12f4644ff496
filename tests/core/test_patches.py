import math

import numpy as np
import pytest
import torch

from vertiakd.patches import (
    GridMap,
    GridStack,
    crop_patches,
    normalize_elevation,
    normalize_rgb,
    patch_offsets,
)


def _ramp_map():
    # Elevation = 0.1 * x (a ramp rising along world +x); red channel = 10 * y + 100.
    n, res = 101, 0.1
    xs = np.arange(n) * res - 5.0
    xx, yy = np.meshgrid(xs, xs)  # rows follow y, columns follow x
    elevation = (0.1 * xx).astype(np.float32)
    rgb = np.zeros((n, n, 3), dtype=np.uint8)
    rgb[..., 0] = np.clip(10 * yy + 100, 0, 255).astype(np.uint8)
    return GridMap.from_arrays(elevation, rgb, origin=(-5.0, -5.0), resolution=res)


def test_sample_matches_the_map_convention():
    grid = _ramp_map()
    v = grid.sample(torch.tensor([1.0, -2.0]), torch.tensor([0.0, 3.0]))
    np.testing.assert_allclose(v[:, 0].numpy(), [0.1, -0.2], atol=1e-5)
    np.testing.assert_allclose(v[:, 1].numpy(), [100, 130], atol=1e-4)


def test_patches_are_vehicle_aligned_and_relative():
    grid = _ramp_map()
    size, res = 9, 0.2
    # Facing +x, forward rows climb the ramp; facing +y, the ramp rises to the right (-left).
    poses = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]])
    elev, rgb = crop_patches(grid, poses, size, res)
    assert elev.shape == (2, size, size) and rgb.shape == (2, size, size, 3)
    assert float(elev[0, 4, 4]) == pytest.approx(0.0, abs=1e-6)
    forward = (np.arange(size) - 4) * res
    np.testing.assert_allclose(elev[0, :, 4].numpy(), 0.1 * forward, atol=1e-5)
    np.testing.assert_allclose(elev[1, 4, :].numpy(), -0.1 * forward, atol=1e-5)


def test_patches_are_the_map_at_each_pixel_relative_to_the_pose_centre():
    grid = _ramp_map()
    poses = torch.tensor([[1.0, -0.5, 0.3], [-2.0, 1.0, -1.2], [0.5, 2.5, 2.9]])
    elev, rgb = crop_patches(grid, poses, 5, 0.2)
    forward, left = patch_offsets(5, 0.2)
    for i, (x, y, yaw) in enumerate(poses.tolist()):
        wx = x + math.cos(yaw) * forward - math.sin(yaw) * left
        wy = y + math.sin(yaw) * forward + math.cos(yaw) * left
        values = grid.sample(wx, wy)
        centre = grid.sample(torch.tensor([x]), torch.tensor([y]))[0, 0]
        torch.testing.assert_close(elev[i], values[..., 0] - centre, rtol=0, atol=1e-5)
        torch.testing.assert_close(rgb[i], values[..., 1:4], rtol=0, atol=1e-3)


def test_a_stack_crops_each_row_on_its_own_map_exactly():
    ramp = _ramp_map()
    data = ramp.data.numpy()
    flipped = GridMap.from_arrays(
        data[0, :, ::-1].copy(), np.moveaxis(data[1:], 0, -1).astype(np.uint8), ramp.origin, 0.1
    )
    shifted = GridMap.from_arrays(
        data[0] + 1.0, np.moveaxis(data[1:], 0, -1).astype(np.uint8), (-4.0, -6.0), 0.1
    )
    small = GridMap.from_arrays(
        data[0, :60, :70], np.moveaxis(data[1:, :60, :70], 0, -1).astype(np.uint8), ramp.origin, 0.1
    )
    grids = [ramp, flipped, shifted, small]  # three geometries: two maps share one
    stack = GridStack(grids)
    gen = torch.Generator().manual_seed(0)
    world = torch.tensor([2, 0, 1, 1, 3, 0, 2, 3, 1])
    poses = torch.rand(len(world), 3, generator=gen) * 6 - 3
    elev, rgb = stack.crop(world, poses, 7, 0.2)
    for i, w in enumerate(world.tolist()):
        one_elev, one_rgb = crop_patches(grids[w], poses[i : i + 1], 7, 0.2)
        assert torch.equal(elev[i], one_elev[0]) and torch.equal(rgb[i], one_rgb[0])
    # The ramp flipped along x: the same pose sees the slope reversed on map 1.
    assert not torch.allclose(elev[2], stack.crop(torch.tensor([0]), poses[2:3], 7, 0.2)[0][0], atol=1e-3)
    with pytest.raises(ValueError, match="map index out of range"):
        stack.crop(torch.tensor([4]), poses[:1], 7, 0.2)
    with pytest.raises(ValueError, match="world must be"):
        stack.crop(torch.tensor([0, 1]), poses[:1], 7, 0.2)
    with pytest.raises(ValueError, match="at least one map"):
        GridStack([])


def test_normalisation_ranges_and_layout():
    e = normalize_elevation(np.array([[-3.0, 0.5], [0.0, 2.0]]), scale=1.0)
    np.testing.assert_allclose(e.numpy(), [[-1, 0.5], [0, 1]])
    rgb = np.zeros((2, 4, 4, 3), dtype=np.uint8)
    rgb[..., 1] = 255
    n = normalize_rgb(rgb)
    assert n.shape == (2, 3, 4, 4)
    assert float(n[:, 0].max()) == -1.0 and float(n[:, 1].min()) == 1.0
    assert n.is_contiguous()  # channels first in memory, not a view of the channels-last input


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_normalisation_never_writes_the_callers_patches(dtype):
    elev = np.full((2, 4, 4), 3.0, dtype=dtype)
    normalize_elevation(elev, scale=2.0)
    normalize_elevation(torch.from_numpy(elev), scale=2.0)
    assert (elev == 3.0).all()
    rgb = np.full((2, 4, 4, 3), 200.0, dtype=dtype)
    normalize_rgb(rgb)
    normalize_rgb(torch.from_numpy(rgb))
    assert (rgb == 200.0).all()


def test_bad_inputs_are_refused():
    grid = _ramp_map()
    with pytest.raises(ValueError, match="poses must be"):
        crop_patches(grid, torch.zeros(3), 4, 0.1)
    with pytest.raises(ValueError, match="3 channels"):
        normalize_rgb(np.zeros((4, 4, 2)))
