"""Gravity-aligned body frame: the state contract (docs/design.md, section 3), in one place.

A world pose is ``[x, y, z, roll, pitch, yaw]`` (m, rad; z up, ZYX Euler angles). The paper resets
global position and yaw at every step and keeps roll and pitch, so

* ``x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v]`` (8) and
* ``x_{t+1} = [dx, dy, dz, roll', pitch', dyaw]`` (6), with ``(dx, dy, dz)`` the translation expressed in
  the yaw-only (gravity-aligned) frame of step t, ``dyaw`` the wrapped yaw change, and roll', pitch'
  absolute angles at t+1.

Every function works on numpy arrays and torch tensors alike and broadcasts over leading dims.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from vertiakd.config import NEXT_STATE_DIM

Array = Any  # numpy.ndarray or torch.Tensor


def _xp(a: Array) -> Any:
    return torch if isinstance(a, torch.Tensor) else np


def _stack(xp: Any, parts: list[Array]) -> Array:
    return xp.stack(parts, -1) if xp is torch else np.stack(parts, axis=-1)


def _atan2(xp: Any, y: Array, x: Array) -> Array:
    return torch.atan2(y, x) if xp is torch else np.arctan2(y, x)


def _check_last(a: Array, n: int, name: str) -> None:
    if a.shape[-1:] != (n,):
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(a.shape)}")


def wrap_angle(a: Array) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def quat_to_rpy(q: Array) -> Array:
    """(..., 4) unit quaternions ``[w, x, y, z]`` (MuJoCo order) -> (..., 3) ``[roll, pitch, yaw]`` (ZYX)."""
    _check_last(q, 4, "quaternion")
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = _atan2(xp, 2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = xp.clip(2 * (w * y - z * x), -1.0, 1.0)
    pitch = xp.arcsin(sinp) if xp is np else torch.asin(sinp)
    yaw = _atan2(xp, 2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return _stack(xp, [roll, pitch, yaw])


def rpy_to_quat(rpy: Array) -> Array:
    """(..., 3) ``[roll, pitch, yaw]`` (ZYX) -> (..., 4) ``[w, x, y, z]``."""
    _check_last(rpy, 3, "rpy")
    xp = _xp(rpy)
    cr, sr = xp.cos(rpy[..., 0] / 2), xp.sin(rpy[..., 0] / 2)
    cp, sp = xp.cos(rpy[..., 1] / 2), xp.sin(rpy[..., 1] / 2)
    cy, sy = xp.cos(rpy[..., 2] / 2), xp.sin(rpy[..., 2] / 2)
    return _stack(
        xp,
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
    )


def yaw_rate(rpy: Array, omega_body: Array) -> Array:
    """ZYX Euler kinematics: d(yaw)/dt from body angular rates (..., 3) ``[p, q, r]`` (rad/s)."""
    _check_last(omega_body, 3, "omega_body")
    xp = _xp(rpy)
    roll, pitch = rpy[..., 0], rpy[..., 1]
    q, r = omega_body[..., 1], omega_body[..., 2]
    cos_pitch = xp.clip(xp.cos(pitch), 1e-6, None)
    return (q * xp.sin(roll) + r * xp.cos(roll)) / cos_pitch


def state_vector(roll: Array, pitch: Array, yaw_rate_: Array, speed: Array) -> Array:
    """x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v] (..., 8)."""
    xp = _xp(roll)
    zero = roll * 0
    return _stack(xp, [zero, zero, zero, roll, pitch, zero, yaw_rate_, speed])


def relative_motion(pose_t: Array, pose_t1: Array) -> Array:
    """World poses (..., 6) at t and t+1 -> x_{t+1} (..., 6) in the gravity-aligned frame of t."""
    _check_last(pose_t, 6, "pose_t")
    _check_last(pose_t1, 6, "pose_t1")
    xp = _xp(pose_t)
    yaw = pose_t[..., 5]
    c, s = xp.cos(yaw), xp.sin(yaw)
    d = pose_t1[..., :3] - pose_t[..., :3]
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    dyaw = wrap_angle(pose_t1[..., 5] - yaw)
    return _stack(xp, [dx, dy, d[..., 2], pose_t1[..., 3], pose_t1[..., 4], dyaw])


def compose(pose_t: Array, x_next: Array) -> Array:
    """Inverse of :func:`relative_motion`: world pose (..., 6) at t and x_{t+1} (..., 6) -> pose at t+1."""
    _check_last(pose_t, 6, "pose_t")
    _check_last(x_next, NEXT_STATE_DIM, "x_next")
    xp = _xp(pose_t)
    yaw = pose_t[..., 5]
    c, s = xp.cos(yaw), xp.sin(yaw)
    dx, dy = x_next[..., 0], x_next[..., 1]
    return _stack(
        xp,
        [
            pose_t[..., 0] + c * dx - s * dy,
            pose_t[..., 1] + s * dx + c * dy,
            pose_t[..., 2] + x_next[..., 2],
            x_next[..., 3],
            x_next[..., 4],
            wrap_angle(yaw + x_next[..., 5]),
        ],
    )
