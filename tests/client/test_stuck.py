"""The vehicle client's stuck rule over its control steps (client.vehicle_client.stuck)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from client.vehicle_client import stuck
from vertiakd.config import DT, StuckRule

RULE = StuckRule()


def steps(seconds: float, speed_mps: float, yaw_rate: float, command_mps: float = 1.0) -> deque:
    """Control steps every DT of a vehicle at ``speed_mps`` along x turning at ``yaw_rate`` rad/s."""
    t = np.arange(round(seconds / DT)) * DT
    return deque((float(ti), speed_mps * ti, 0.0, yaw_rate * ti, command_mps) for ti in t)


def now(history: deque, speed_mps: float, yaw_rate: float) -> tuple[float, np.ndarray]:
    t = history[-1][0] + DT
    return t, np.array([speed_mps * t, 0.0, 0.0, 0.0, 0.0, yaw_rate * t])


@pytest.mark.parametrize(
    ("speed", "yaw_rate", "pivots", "expected"),
    [
        (0.0, 0.0, False, True),  # commanded, and still
        (0.0, 0.0, True, True),  # still, whatever its steering
        (0.0, 1.0, False, True),  # a car does not turn on the spot: rotation without travel is stuck
        (0.0, 1.0, True, False),  # a skid-steered vehicle pivoting 3 rad in 3 s is turning, not stuck
        (0.0, -0.1, True, True),  # 0.3 rad in 3 s is under the rule's 0.5 rad
        (0.5, 0.0, False, False),  # 1.5 m in 3 s
    ],
)
def test_stuck_counts_rotation_only_for_a_vehicle_that_pivots(speed, yaw_rate, pivots, expected):
    history = steps(4.0, speed, yaw_rate)
    t, pose = now(history, speed, yaw_rate)
    assert stuck(RULE, history, t, pose, pivots=pivots) is expected
    # Steps older than the window are dropped; the window still spans it.
    assert t - history[1][0] < RULE.window_s <= t - history[0][0]


def test_yaw_wraps_at_pi():
    # Pivoting slowly across +-pi: the wrapped change is small, never a 2 pi jump counted as turning.
    history = deque((i * DT, 0.0, 0.0, float(np.pi - 0.001 + 0.002 * (i % 2)), 1.0) for i in range(40))
    history = deque((t, x, y, float((yaw + np.pi) % (2 * np.pi) - np.pi), c) for t, x, y, yaw, c in history)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, history[-1][3]])
    assert stuck(RULE, history, history[-1][0] + DT, pose, pivots=True)


def test_a_window_not_yet_full_or_a_slow_command_is_not_stuck():
    short = steps(2.0, 0.0, 0.0)
    assert not stuck(RULE, short, *now(short, 0.0, 0.0))
    idle = steps(4.0, 0.0, 0.0, command_mps=0.1)
    assert not stuck(RULE, idle, *now(idle, 0.0, 0.0))


def test_drive_refuses_an_unknown_steering_before_anything_else():
    from typer.testing import CliRunner

    from vertiakd.cli import app

    args = ["drive", "--vehicle-id", "v1", "--path", "straight", "--steering", "tank"]
    result = CliRunner().invoke(app, args, env={"VERTIAKD_API_KEY": "", "COLUMNS": "200"})
    assert result.exit_code == 2 and "unknown steering 'tank'; known: ackermann, skid" in result.output
