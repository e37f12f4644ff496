"""The function-encoder dynamics for MPPI: shapes, exact agreement with ``predict`` on re-cropped patches
where the cheap terrain field is exact, the size of its approximation elsewhere, coefficient and map
updates reaching the traced step, and the predictive variance."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from client.dynamics import VARIANCE_DIM, FunctionEncoderDynamics, TerrainField, planar_variance
from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder
from vertiakd.config import preset
from vertiakd.frames import compose
from vertiakd.function_encoder import TerrainConditionedBasis, advance, input_dim, predict
from vertiakd.patches import GridMap, crop_patches
from vertiakd.rls import RLS

CFG = preset("quick")
PACKED_DIM = 6 + input_dim(CFG.function_encoder.history)  # [world pose, x_in]
C = CFG.autoencoder.feature_shape[0]  # channels of each feature map (elevation, then semantic)
PATCH = CFG.patch
MAP_CELLS = 128
CENTRE = (0.0, 0.0)  # the lattice centre falls on a map cell


def models(seed: int = 0) -> tuple[TerrainConditionedBasis, TerrainEncoder]:
    """The quick preset's architectures with random weights (the conventions do not depend on training)."""
    torch.manual_seed(seed)
    basis = TerrainConditionedBasis.from_config(CFG.function_encoder, CFG.autoencoder.feature_shape)
    elev = ConvAutoencoder("elevation", PATCH.size, CFG.autoencoder)
    rgb = ConvAutoencoder("rgb", PATCH.size, CFG.autoencoder)
    return basis.eval(), TerrainEncoder(elev, rgb, PATCH.elevation_scale).eval()


def terrain_map(seed: int = 0) -> GridMap:
    """A 12.8 m local map of rolling hills (0.5 m) with colour patches, centred on CENTRE."""
    rng = np.random.default_rng(seed)
    ticks = (np.arange(MAP_CELLS) - MAP_CELLS // 2) * PATCH.resolution
    xs, ys = np.meshgrid(ticks, ticks)  # rows +y, columns +x
    elevation = 0.25 * np.sin(0.9 * xs + 0.3) * np.cos(0.6 * ys) + 0.05 * xs
    rgb = np.stack([(np.sin(c * xs) * np.cos(c * ys) > 0) * 200 + 20 for c in (0.7, 1.1, 1.9)], -1)
    rgb = np.clip(rgb + rng.integers(0, 30, rgb.shape), 0, 255).astype(np.uint8)
    origin = (CENTRE[0] + ticks[0], CENTRE[1] + ticks[0])
    return GridMap.from_arrays(elevation.astype(np.float32), rgb, origin, PATCH.resolution)


def packed_next(state: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
    return torch.cat([compose(state[:, :6], x_next), advance(state[:, 6:PACKED_DIM], x_next)], 1)


def exact_features(
    terrain: TerrainEncoder, grid: GridMap, poses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Features (K, C, H, W) x 2 of patches re-cropped at world poses (K, 6) and re-encoded."""
    feats = terrain.embed_raw(*crop_patches(grid, poses, PATCH.size, PATCH.resolution))
    return feats.elev, feats.sem


def states(poses: list[list[float]]) -> torch.Tensor:
    """Packed states (K, PACKED_DIM) at world poses [x, y, yaw], rolling at 2 m/s with a little roll and
    pitch, having sped up by 0.4 m/s and turned 0.05 rad/s faster in each step before."""
    out = torch.zeros(len(poses), PACKED_DIM)
    for row, (x, y, yaw) in zip(out, poses, strict=True):
        row[[0, 1, 5]] = torch.tensor([x, y, yaw])
        row[6 + 3], row[6 + 4], row[6 + 6], row[6 + 7] = 0.05, -0.03, 0.1, 2.0
        row[6 + 8 :: 2], row[6 + 9 :: 2] = 0.05, 0.4
    return out


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on a busy 2-core machine, two make these small tensor ops many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def setup() -> tuple[TerrainConditionedBasis, TerrainEncoder, torch.Tensor, GridMap]:
    basis, terrain = models()
    alpha = torch.linspace(0.5, 1.5, basis.n_basis)
    return basis, terrain, alpha, terrain_map()


@pytest.mark.parametrize("trace", [False, True])
def test_shapes_and_refusals(setup, trace: bool) -> None:
    basis, terrain, alpha, grid = setup
    dyn = FunctionEncoderDynamics(basis, terrain, PATCH, alpha, trace=trace)
    state = states([[0.0, 0.0, 0.0]] * 5)
    u = torch.zeros(5, 2)
    with pytest.raises(RuntimeError, match="set_map"):
        dyn(state, u, 0)
    dyn.set_map(grid, state[0, :6])
    out = dyn(state, u, 0)
    assert out.shape == (5, PACKED_DIM) and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert torch.equal(out[:, [6, 7, 8, 11]], torch.zeros(5, 4)), "x_t keeps zero x, y, z and yaw columns"
    # The history shifts by one step: the change of the rates over the step just predicted comes first.
    torch.testing.assert_close(out[:, 6 + 8 : 6 + 10], out[:, 6 + 6 : 6 + 8] - state[:, 6 + 6 : 6 + 8])
    torch.testing.assert_close(out[:, 6 + 10 :], state[:, 6 + 8 : PACKED_DIM - 2])
    with pytest.raises(ValueError, match=rf"state must have shape \(\*, {PACKED_DIM}\)"):
        dyn(torch.zeros(5, PACKED_DIM - 1), u, 0)
    with pytest.raises(ValueError, match=r"u must have shape \(5, 2\)"):
        dyn(state, torch.zeros(4, 2), 0)
    with pytest.raises(ValueError, match=r"alpha must have shape \(8,\)"):
        dyn.alpha = torch.zeros(7)
    with pytest.raises(ValueError, match="pose must have shape"):
        dyn.set_map(grid, torch.zeros(3))
    assert dyn.pack(torch.zeros(6), torch.zeros(PACKED_DIM - 6)).shape == (PACKED_DIM,)
    with pytest.raises(ValueError, match=rf"x must have shape \({PACKED_DIM - 6},\)"):
        dyn.pack(torch.zeros(6), torch.zeros(PACKED_DIM - 7))


@pytest.mark.parametrize("bin_", range(4))
def test_field_is_exact_where_it_is_a_patch(setup, bin_: int) -> None:
    """A field of the patch's size, read at its centre heading along one of its bins, holds the patch's
    features: checks rows and columns, offsets, the rotation of each bin and the choice of bin."""
    basis, terrain, _, grid = setup
    pose = torch.tensor([[*CENTRE, 0.0, 0.0, 0.0, bin_ * math.pi / 2 - (2 * math.pi if bin_ == 3 else 0.0)]])
    field = TerrainField(basis, terrain, PATCH, grid, pose[0, :2], size=PATCH.size)
    elev, sem = exact_features(terrain, grid, pose)
    torch.testing.assert_close(field.features(pose), torch.cat([elev, sem], 1), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("trace", [False, True])
def test_step_is_predict_on_the_fields_features(setup, trace: bool) -> None:
    """One step equals ``vertiakd.function_encoder.predict`` given the field's features at the same poses,
    composed into the next pose and state."""
    basis, terrain, alpha, grid = setup
    dyn = FunctionEncoderDynamics(basis, terrain, PATCH, alpha, trace=trace)
    state = states([[0.3, -1.2, 0.4], [2.5, 1.0, -2.9], [-1.0, 0.2, 1.6]])
    u = torch.tensor([[0.3, 0.6], [-1.0, 0.2], [0.0, -0.5]])
    dyn.set_map(grid, torch.tensor([0.1, 0.1, 0.0, 0.0, 0.0, 0.3]))
    assert dyn.field is not None
    feats = dyn.field.features(state[:, :6])
    with torch.no_grad():
        x_next = predict(basis, alpha, state[:, 6:PACKED_DIM], u, (feats[:, :C], feats[:, C:]))
    torch.testing.assert_close(dyn(state, u, 0), packed_next(state, x_next), atol=1e-5, rtol=1e-5)


def test_approximation_on_a_whole_map_is_small(setup) -> None:
    """Away from the exact case (a whole map, off-lattice positions, yaws between bins, poses up to 3 m
    from the centre), features differ from the re-crop's by their border cells' view past the patch
    edge (35% of their norm, median, with these weights and the quick encoder, whose first layer is
    strided: of an 8 x 8 grid, the 28 border cells see the padding) and the one-step displacement by
    under 1% (0.4%)."""
    basis, terrain, alpha, grid = setup
    rng = np.random.default_rng(1)
    n = 64
    poses = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-math.pi, math.pi, n)])
    state = states(poses.tolist())
    u = torch.from_numpy(rng.uniform(-1, 1, (n, 2))).float()
    dyn = FunctionEncoderDynamics(basis, terrain, PATCH, alpha)
    dyn.set_map(grid, torch.tensor([*CENTRE, 0.0, 0.0, 0.0, 0.0]))
    assert dyn.field is not None
    exact = exact_features(terrain, grid, state[:, :6])

    def feature_error(poses: torch.Tensor) -> float:
        diff = (dyn.field.features(poses) - torch.cat(exact, 1)).flatten(1).norm(dim=1)
        return float((diff / torch.cat(exact, 1).flatten(1).norm(dim=1)).median())

    assert feature_error(state[:, :6]) < 0.45
    with torch.no_grad():
        want = packed_next(state, predict(basis, alpha, state[:, 6:PACKED_DIM], u, exact))
    step = (want[:, :3] - state[:, :3]).norm(dim=1)
    error = (dyn(state, u, 0)[:, :3] - want[:, :3]).norm(dim=1)
    assert float((error / step).median()) < 0.01


@pytest.mark.parametrize("trace", [False, True])
def test_new_coefficients_and_maps_reach_the_step(setup, trace: bool) -> None:
    """alpha (RLS updates it) and the map are inputs of the traced step, not constants frozen in it."""
    basis, terrain, alpha, grid = setup
    dyn = FunctionEncoderDynamics(basis, terrain, PATCH, alpha, trace=trace)
    state = states([[0.5, 0.5, 0.2], [-1.0, 2.0, 2.0]])
    u = torch.tensor([[0.2, 0.5], [-0.4, 0.8]])
    dyn.set_map(grid, state[0, :6])
    before = dyn(state, u, 0)
    dyn.alpha = 2 * alpha
    doubled = dyn(state, u, 0)
    # The increment sum_i alpha_i G_i doubles: twice the step in the body frame, twice the yaw change.
    s0_roll_pitch = state[:, [9, 10]]
    torch.testing.assert_close(doubled[:, 3:5] - s0_roll_pitch, 2 * (before[:, 3:5] - s0_roll_pitch))
    torch.testing.assert_close(doubled[:, 12], 2 * before[:, 12])  # yaw rate = dyaw / dt
    dyn.alpha = alpha
    dyn.set_map(terrain_map(seed=3), state[0, :6])  # other colours
    assert not torch.allclose(dyn(state, u, 0), before)


def test_predictive_variance_is_diag_g_p_gt(setup) -> None:
    basis, terrain, alpha, grid = setup
    dyn = FunctionEncoderDynamics(basis, terrain, PATCH, alpha, variance=True)
    assert dyn.state_dim == PACKED_DIM + VARIANCE_DIM
    state = torch.cat([states([[0.5, 0.5, 0.2], [-1.0, 2.0, 2.0]]), torch.zeros(2, VARIANCE_DIM)], 1)
    u = torch.tensor([[0.2, 0.5], [-0.4, 0.8]])
    dyn.set_map(grid, state[0, :6])
    assert torch.equal(dyn(state, u, 0)[:, PACKED_DIM:], torch.zeros(2, VARIANCE_DIM)), "P starts at zero"
    rls = RLS(alpha.double(), lam=1e-3)
    dyn.covariance = torch.from_numpy(rls.covariance)
    out = dyn(state, u, 0)
    assert dyn.field is not None
    feats = dyn.field.features(state[:, :6])
    with torch.no_grad():
        G = basis(state[:, 6:PACKED_DIM], u, feats[:, :C], feats[:, C:])
    want = np.diagonal(rls.prediction_covariance(G.numpy()), axis1=-2, axis2=-1)
    np.testing.assert_allclose(out[:, PACKED_DIM:].numpy(), want, rtol=1e-3)
    assert (out[:, PACKED_DIM:] > 0).all()
    torch.testing.assert_close(planar_variance(out, u, 0), out[:, PACKED_DIM] + out[:, PACKED_DIM + 1])
    # The next step starts from a state that carries variance columns: they do not feed the model.
    torch.testing.assert_close(
        dyn(out, u, 1)[:, :PACKED_DIM],
        dyn(torch.cat([out[:, :PACKED_DIM], torch.zeros(2, 6)], 1), u, 1)[:, :PACKED_DIM],
    )
