"""``vertiakd log import``: recordings the tests write with rosbags' and mcap's writers (tests/robot_bags.py)
become logs whose poses, states, commands and patches match the analytic truth they were made from."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("rosbags", reason="log import needs the interop extra (rosbags, mcap)")
pytest.importorskip("mcap", reason="log import needs the interop extra (rosbags, mcap)")

from tests.robot_bags import (
    SPEED,
    T0,
    YAW_RATE,
    Recording,
    terrain,
    true_command,
    true_pose,
    write_mcap,
    write_ros1_bag,
    write_ros2_bag,
)
from vertiakd.config import DT, VehicleConfig, preset
from vertiakd.frames import relative_motion, wrap_angle
from vertiakd.logs import read_log
from vertiakd.patches import crop_patches
from vertiakd.robot_logs import WHEELBASE_M, Drive, RobotLogError, Topics, import_bag

CONFIG = VehicleConfig.parse("1.1,0.8,1.0")
PATCH = preset("quick").patch
WRITERS = {
    "ros1": lambda d, rec: write_ros1_bag(d / "run.bag", rec),
    "ros2-sqlite3": lambda d, rec: write_ros2_bag(d / "run", rec),
    "ros2-mcap": lambda d, rec: write_ros2_bag(d / "run", rec, storage="mcap"),
    "mcap": lambda d, rec: write_mcap(d / "run.mcap", rec),
}


def expected_u(t: float) -> np.ndarray:
    v, r = true_command(t)
    return np.clip([math.atan(WHEELBASE_M * r / v) / 0.45, v / 5.0], -1, 1)


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_recording_becomes_the_log_its_truth_gives(kind, tmp_path):
    path = WRITERS[kind](tmp_path, Recording(map_start_index=(7, 13)))
    imported = import_bag(path, CONFIG, PATCH, vehicle_id="robot-1")
    log = imported.log

    # 8 s at 10 Hz from the first time all three topics have spoken, less the first row (no step behind
    # it) and the last (none after).
    assert imported.episodes == 1 and len(log) == 78
    (start,) = log.meta.extra["episode_start_s"]
    assert T0 + DT < start < T0 + DT + 0.011  # the first odometry after the first (unstamped) command
    t = np.asarray(log.t, dtype=np.float64) + start - T0
    truth = true_pose(t)
    np.testing.assert_allclose(log.pose[:, :3], truth[:, :3], atol=2e-4)
    np.testing.assert_allclose(wrap_angle(log.pose[:, 3:] - truth[:, 3:]), 0, atol=2e-4)
    np.testing.assert_allclose(log.x_next, relative_motion(truth, true_pose(t + DT)), atol=3e-4)
    # The state's rates over the step that ended at t: the arc's, exactly as the simulator forms them.
    np.testing.assert_allclose(log.x[:, 6], YAW_RATE, atol=1e-3)
    np.testing.assert_allclose(
        log.x[:, 7], 2 * (SPEED / YAW_RATE) * math.sin(YAW_RATE * DT / 2) / DT, atol=1e-3
    )
    np.testing.assert_allclose(log.u, np.stack([expected_u(float(s)) for s in t]), atol=1e-6)
    # The patches are those of the map the recording carried, at the imported poses.
    elev, rgb = crop_patches(terrain(), torch.from_numpy(log.pose), PATCH.size, PATCH.resolution)
    np.testing.assert_allclose(log.elev_patch, elev.numpy().astype(np.float16), atol=1e-3)
    assert np.abs(log.rgb_patch.astype(int) - rgb.round().numpy().astype(int)).max() <= 1
    assert (
        log.meta.vehicle_config == CONFIG and log.meta.vehicle_id == "robot-1" and log.meta.source == "robot"
    )
    assert imported.types == {
        "odometry": "nav_msgs/msg/Odometry",
        "command": "geometry_msgs/msg/Twist",
        "map": "grid_map_msgs/msg/GridMap",
    }
    assert imported.messages == {"odometry": 800, "command": 160, "map": 1}


def test_the_map_is_read_the_right_way_round(tmp_path):
    """Independent of the crop code: each patch pixel, placed by the documented patch axes (rows forward,
    columns left, vertiakd.patches), shows the terrain the recording's map was made from there."""
    log = import_bag(write_mcap(tmp_path / "run.mcap", Recording()), CONFIG, PATCH).log
    ticks = (np.arange(PATCH.size) - (PATCH.size - 1) / 2) * PATCH.resolution
    forward, left = np.meshgrid(ticks, ticks, indexing="ij")
    x, y, yaw = (log.pose[:, k, None, None] for k in (0, 1, 5))
    wx = x + np.cos(yaw) * forward - np.sin(yaw) * left
    wy = y + np.sin(yaw) * forward + np.cos(yaw) * left

    def height(px, py):
        return 0.1 * px + 0.05 * np.sin(py)

    relative = height(wx, wy) - height(x, y)
    np.testing.assert_allclose(log.elev_patch.astype(np.float64), relative, atol=3e-3)
    clear = np.abs(wy - 3.0) > 0.15  # away from the colour boundary, where bilinear reads blend
    red = log.rgb_patch[..., 0] == 200
    assert clear.sum() > 0.5 * clear.size and (red[clear] == (wy[clear] > 3.0)).all()
    assert red.any() and (~red).any()


def test_an_odometry_gap_starts_a_new_episode_and_ackermann_commands_are_read(tmp_path):
    rec = Recording(gap=(3.0, 4.2), command_type="ackermann_msgs/msg/AckermannDriveStamped")
    log = import_bag(write_ros1_bag(tmp_path / "run.bag", rec), CONFIG, PATCH).log
    assert sorted(set(log.episode.tolist())) == [0, 1]
    first, second = (log.t[log.episode == e] for e in (0, 1))
    assert first[0] == second[0] == 0.0 and len(first) == 28
    np.testing.assert_allclose(log.u[:, 0], 0.2 / 0.45, atol=1e-6)  # the steering angle, normalised
    np.testing.assert_allclose(log.u[log.episode == 1, 1], 2.0 / 5.0, atol=1e-6)


def test_unknown_cells_take_the_nearest_known_value(tmp_path):
    log = import_bag(write_ros2_bag(tmp_path / "run", Recording(unknown_cells=True)), CONFIG, PATCH).log
    assert np.isfinite(log.elev_patch).all()


def test_the_drive_scaling_and_topic_names_come_from_options(tmp_path):
    path = write_ros2_bag(tmp_path / "run", Recording())
    log = import_bag(
        path, CONFIG, PATCH, drive=Drive(max_speed_mps=3.0, max_steer_rad=0.3, wheelbase_m=0.5)
    ).log
    v, r = true_command(1.0)
    np.testing.assert_allclose(log.u[5], [math.atan(0.5 * r / v) / 0.3, v / 3.0], atol=1e-6)
    with pytest.raises(
        RobotLogError, match=r"no odometry messages on '/state'.*/odom \(nav_msgs/msg/Odometry\)"
    ):
        import_bag(path, CONFIG, PATCH, topics=Topics(odometry="/state"))


@pytest.mark.parametrize(
    ("recording", "topics", "problem"),
    [
        (Recording(), Topics(command="/odom"), r"/odom is nav_msgs/msg/Odometry; command must be one of"),
        (
            Recording(),
            Topics(elevation_layer="height"),
            r"no layer 'height'; it has \['elevation', 'color'\]",
        ),
        (Recording(map_frame="map"), Topics(), r"odometry is in frame 'odom' and the map in 'map'"),
        (Recording(seconds=0.3), Topics(), r"no stretch of 0.4 s with odometry"),
    ],
)
def test_what_cannot_become_a_log_is_named(tmp_path, recording, topics, problem):
    path = write_mcap(tmp_path / "run.mcap", recording)
    with pytest.raises(RobotLogError, match=problem):
        import_bag(path, CONFIG, PATCH, topics=topics)


def test_files_that_are_no_recording_are_refused(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(RobotLogError, match="not a readable MCAP"):
        import_bag(tmp_path / "junk.mcap", CONFIG, PATCH)
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\nnothing")
    with pytest.raises(RobotLogError, match="not a readable ROS bag"):
        import_bag(tmp_path / "junk.bag", CONFIG, PATCH)
    with pytest.raises(RobotLogError, match="no such file"):
        import_bag(tmp_path / "missing.bag", CONFIG, PATCH)


def test_the_cli_writes_a_valid_log_and_says_what_it_read(tmp_path):
    from typer.testing import CliRunner

    from vertiakd.cli import app

    def cli_runner(args):
        return CliRunner().invoke(app, args)

    path = write_ros2_bag(tmp_path / "run", Recording(), storage="mcap")
    out = tmp_path / "robot.npz"
    result = cli_runner(
        ["log", "import", str(path), "--config", "1.1,0.8,1.0", "--out", str(out), "--world", "yard"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    log = read_log(out)
    assert summary["transitions"] == len(log) == 78 and log.meta.world_id == "yard"
    missing = cli_runner(
        ["log", "import", str(path), "--config", "1,1,1", "--out", str(out), "--map-topic", "/map"]
    )
    assert missing.exit_code == 1 and "no map messages on '/map'" in missing.output
