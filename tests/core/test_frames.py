import math

import numpy as np
import pytest
import torch

from vertiakd import frames


def test_quaternion_round_trip_and_analytic_yaw():
    rng = np.random.default_rng(0)
    rpy = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1.2, 1.2, 50), rng.uniform(-3, 3, 50)])
    back = frames.quat_to_rpy(frames.rpy_to_quat(rpy))
    np.testing.assert_allclose(back, rpy, atol=1e-12)
    # A pure 90 degree yaw is the quaternion [cos 45, 0, 0, sin 45].
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(frames.quat_to_rpy(q), [0, 0, math.pi / 2], atol=1e-12)


def test_relative_motion_analytic_case():
    # Heading +y (yaw 90 deg) and moving 1 m along world +y is 1 m forward in the body frame;
    # moving along world -x is 1 m to the left.
    pose0 = np.array([2.0, 3.0, 0.5, 0.0, 0.0, math.pi / 2])
    ahead = np.array([2.0, 4.0, 0.7, 0.1, -0.2, math.pi / 2 + 0.3])
    left = np.array([1.0, 3.0, 0.5, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(frames.relative_motion(pose0, ahead), [1, 0, 0.2, 0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(frames.relative_motion(pose0, left), [0, 1, 0, 0, 0, 0], atol=1e-12)


def test_compose_inverts_relative_motion_numpy_and_torch():
    rng = np.random.default_rng(1)
    p0 = np.column_stack(
        [rng.normal(size=(100, 3)), rng.uniform(-0.5, 0.5, (100, 2)), rng.uniform(-3, 3, 100)]
    )
    p1 = np.column_stack(
        [rng.normal(size=(100, 3)), rng.uniform(-0.5, 0.5, (100, 2)), rng.uniform(-3, 3, 100)]
    )
    rel = frames.relative_motion(p0, p1)
    back = frames.compose(p0, rel)
    np.testing.assert_allclose(back[:, :5], p1[:, :5], atol=1e-12)
    np.testing.assert_allclose(frames.wrap_angle(back[:, 5] - p1[:, 5]), 0, atol=1e-12)
    t_rel = frames.relative_motion(torch.from_numpy(p0), torch.from_numpy(p1))
    np.testing.assert_allclose(t_rel.numpy(), rel, atol=1e-12)


def test_yaw_rate_on_level_ground_is_body_z_rate():
    assert frames.yaw_rate(np.zeros(3), np.array([0.3, 0.1, 0.7])) == pytest.approx(0.7)


def test_state_vector_layout_and_shape_errors():
    x = frames.state_vector(np.float64(0.1), np.float64(0.2), np.float64(0.3), np.float64(2.0))
    np.testing.assert_allclose(x, [0, 0, 0, 0.1, 0.2, 0, 0.3, 2.0])
    with pytest.raises(ValueError, match="pose_t must have last dimension 6"):
        frames.relative_motion(np.zeros(5), np.zeros(6))
