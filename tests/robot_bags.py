"""Small robot recordings that the tests write themselves with the ``rosbags`` and ``mcap`` writers: a
vehicle on a known circular arc, its commands, and a grid map of a known terrain, as ROS 1 bags, ROS 2
bags (sqlite3 or MCAP storage) and standalone MCAP files.

Every number is analytic, so an import can be checked against the truth: the pose at any time
(:func:`true_pose`), the command at any time (:func:`true_command`) and the terrain (:func:`terrain`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vertiakd.frames import rpy_to_quat
from vertiakd.patches import GridMap
from vertiakd.robot_logs import EXTRA_ROS2_TYPES

T0 = 1000.0  # s, header time of the first message
SPEED, YAW_RATE = 1.5, 0.3  # m/s, rad/s along the arc
RADIUS = SPEED / YAW_RATE
MAP_CENTRE, MAP_SIDE, MAP_RES = (3.0, 4.0), 24.0, 0.1  # m
FRAME = "odom"

ROS1_GRID_MAP = {
    "grid_map_msgs/msg/GridMapInfo": "Header header\nfloat64 resolution\nfloat64 length_x\nfloat64 length_y\n"
    "geometry_msgs/Pose pose\n",
    "grid_map_msgs/msg/GridMap": "grid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
    "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index\n",
    "ackermann_msgs/msg/AckermannDrive": EXTRA_ROS2_TYPES["ackermann_msgs/msg/AckermannDrive"],
    "ackermann_msgs/msg/AckermannDriveStamped": "Header header\nackermann_msgs/AckermannDrive drive\n",
}


def true_pose(t: np.ndarray) -> np.ndarray:
    """(N, 6) world pose at ``t`` s after T0: an arc of RADIUS from the origin, heading +x, up a slope."""
    a = YAW_RATE * np.asarray(t, dtype=np.float64)
    x, y = RADIUS * np.sin(a), RADIUS * (1 - np.cos(a))
    return np.stack([x, y, 0.1 * x, np.zeros_like(a), np.zeros_like(a), a], axis=1)


def true_command(t: float) -> tuple[float, float]:
    """(speed m/s, yaw rate rad/s) commanded at ``t`` s after T0: faster after 4 s."""
    return (SPEED if t < 4.0 else 2.0), YAW_RATE


def terrain() -> GridMap:
    """A ramp along +x with ripples along y (m); red where y > 3 m, blue elsewhere, green 40."""
    n = round(MAP_SIDE / MAP_RES)
    origin = (MAP_CENTRE[0] - MAP_SIDE / 2 + MAP_RES / 2, MAP_CENTRE[1] - MAP_SIDE / 2 + MAP_RES / 2)
    xs = origin[0] + MAP_RES * np.arange(n)
    ys = origin[1] + MAP_RES * np.arange(n)
    gx, gy = np.meshgrid(xs, ys)  # (i along y, j along x), as GridMap holds it
    elevation = (0.1 * gx + 0.05 * np.sin(gy)).astype(np.float32)
    rgb = np.zeros((n, n, 3), np.uint8)
    rgb[..., 0] = np.where(gy > 3.0, 200, 0)
    rgb[..., 1] = 40
    rgb[..., 2] = np.where(gy > 3.0, 0, 180)
    return GridMap.from_arrays(elevation, rgb, origin, MAP_RES)


@dataclass(frozen=True)
class Recording:
    seconds: float = 8.0
    odometry_hz: float = 100.0
    command_hz: float = 20.0
    gap: tuple[float, float] | None = None  # s after T0 with no odometry
    command_type: str = "geometry_msgs/msg/Twist"
    map_start_index: tuple[int, int] = (0, 0)  # grid_map's circular buffer (outer, inner)
    map_frame: str = FRAME
    unknown_cells: bool = False  # a NaN block in the elevation layer


def _messages(store: Any, rec: Recording, ros1: bool) -> list[tuple[str, str, float, Any]]:
    """(topic, type, time s after T0, message) of the recording, in time order."""
    T = store.types

    def header(t: float, frame: str = FRAME) -> Any:
        sec = math.floor(T0 + t)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((T0 + t - sec) * 1e9))
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def pose_msg(p: np.ndarray) -> Any:
        w, x, y, z = rpy_to_quat(p[3:6])
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
        )

    def vector(x: float, y: float, z: float) -> Any:
        return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    out: list[tuple[str, str, float, Any]] = []
    times = np.arange(0.0, rec.seconds, 1 / rec.odometry_hz)
    if rec.gap is not None:
        times = times[(times < rec.gap[0]) | (times > rec.gap[1])]
    zero36 = np.zeros(36)
    for t, p in zip(times, true_pose(times), strict=True):
        odometry = T["nav_msgs/msg/Odometry"](
            header=header(t),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose_msg(p), covariance=zero36),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=vector(SPEED, 0, 0), angular=vector(0, 0, YAW_RATE)
                ),
                covariance=zero36,
            ),
        )
        out.append(("/odom", "nav_msgs/msg/Odometry", float(t), odometry))
    for t in np.arange(0.0, rec.seconds, 1 / rec.command_hz):
        v, r = true_command(float(t))
        if rec.command_type == "geometry_msgs/msg/Twist":
            msg = T["geometry_msgs/msg/Twist"](linear=vector(v, 0, 0), angular=vector(0, 0, r))
        else:
            drive = T["ackermann_msgs/msg/AckermannDrive"](
                steering_angle=0.2, steering_angle_velocity=0.0, speed=v, acceleration=0.0, jerk=0.0
            )
            msg = T["ackermann_msgs/msg/AckermannDriveStamped"](header=header(float(t)), drive=drive)
        out.append(("/cmd_vel", rec.command_type, float(t), msg))
    out.append(
        (
            "/elevation_map",
            "grid_map_msgs/msg/GridMap",
            0.0,
            _grid_map(store, rec, header(0.0, rec.map_frame), ros1),
        )
    )
    out.sort(key=lambda m: m[2])
    return out


def _grid_map(store: Any, rec: Recording, head: Any, ros1: bool) -> Any:
    """:func:`terrain` as grid_map stores it: cell (0, 0) at the +x, +y corner, rows to -x, columns to
    -y, each layer column-major, rotated in its circular buffer by ``rec.map_start_index``."""
    T = store.types
    grid = terrain()
    elevation = grid.data[0].numpy().copy()
    if rec.unknown_cells:
        elevation[10:20, 10:20] = np.nan
    r, g, b = (grid.data[k].numpy().astype(np.uint32) for k in (1, 2, 3))
    packed = ((r << 16) | (g << 8) | b).astype("<u4").view("<f4")
    outer, inner = rec.map_start_index

    def layer(values: np.ndarray) -> Any:
        cells = values.T[::-1, ::-1]  # (row along -x, column along -y)
        cells = np.roll(cells, (inner, outer), axis=(0, 1))
        rows, cols = cells.shape
        dims = [
            T["std_msgs/msg/MultiArrayDimension"](label="column_index", size=cols, stride=rows * cols),
            T["std_msgs/msg/MultiArrayDimension"](label="row_index", size=rows, stride=rows),
        ]
        return T["std_msgs/msg/Float32MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0),
            data=np.ascontiguousarray(cells.T).reshape(-1).astype(np.float32),
        )

    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=MAP_CENTRE[0], y=MAP_CENTRE[1], z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    fields = dict(resolution=MAP_RES, length_x=MAP_SIDE, length_y=MAP_SIDE, pose=pose)
    info = (
        T["grid_map_msgs/msg/GridMapInfo"](header=head, **fields)
        if ros1
        else T["grid_map_msgs/msg/GridMapInfo"](**fields)
    )
    body = dict(
        info=info,
        layers=["elevation", "color"],
        basic_layers=["elevation"],
        data=[layer(elevation), layer(packed)],
        outer_start_index=outer,
        inner_start_index=inner,
    )
    return (
        T["grid_map_msgs/msg/GridMap"](**body)
        if ros1
        else T["grid_map_msgs/msg/GridMap"](header=head, **body)
    )


def _store(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    for name, text in (ROS1_GRID_MAP if ros1 else EXTRA_ROS2_TYPES).items():
        store.register(get_types_from_msg(text, name))
    return store


def _recorded_ns(t: float) -> int:
    return round((T0 + t + 0.003) * 1e9)  # recorded 3 ms after its header time


def _write_bag(writer: Any, store: Any, rec: Recording, ros1: bool) -> None:
    """The recording through a rosbags writer (ROS 1 or ROS 2), one connection per topic."""
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    connections: dict[str, Any] = {}
    for topic, msgtype, t, msg in _messages(store, rec, ros1=ros1):
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        writer.write(connections[topic], _recorded_ns(t), serialize(msg, msgtype))


def write_ros2_bag(path: Path, rec: Recording = Recording(), storage: str = "sqlite3") -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        _write_bag(writer, _store(ros1=False), rec, ros1=False)
    return path


def write_ros1_bag(path: Path, rec: Recording = Recording()) -> Path:
    from rosbags.rosbag1 import Writer

    with Writer(path) as writer:
        _write_bag(writer, _store(ros1=True), rec, ros1=True)
    return path


def write_mcap(path: Path, rec: Recording = Recording()) -> Path:
    """A standalone MCAP of ROS 2 messages (CDR, ``ros2msg`` schemas), as ``ros2 bag record`` or the
    Foxglove bridge writes it."""
    from mcap.writer import Writer

    store = _store(ros1=False)
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="vertiakd-tests")
        channels: dict[str, int] = {}
        for topic, msgtype, t, msg in _messages(store, rec, ros1=False):
            if topic not in channels:
                text = store.generate_msgdef(msgtype, ros_version=2)[0]
                schema = writer.register_schema(msgtype, "ros2msg", text.encode())
                channels[topic] = writer.register_channel(topic, "cdr", schema)
            ns = _recorded_ns(t)
            writer.add_message(
                channels[topic], log_time=ns, publish_time=ns, data=store.serialize_cdr(msg, msgtype)
            )
        writer.finish()
    return path
