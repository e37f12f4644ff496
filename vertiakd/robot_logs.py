"""A real robot's recording as a log of ours: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and
standalone MCAP files, read with ``rosbags`` and ``mcap`` (no ROS installation).

Three topics make a log (:class:`Topics`, each with a default name):

- odometry, ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or ``PoseWithCovarianceStamped``:
  the world pose; the state x_t and the next state x_{t+1} are formed from it as the simulator forms
  them (:meth:`sim.env.VehicleSim.state`: rates over the step that ended at t, motion in the
  gravity-aligned frame of t, :mod:`vertiakd.frames`);
- commands, ``geometry_msgs/Twist``, ``TwistStamped`` or ``ackermann_msgs/AckermannDrive(Stamped)``:
  held from one message to the next (zero after :data:`COMMAND_HOLD_S` without one) and normalised
  to u = [steer, speed] in [-1, 1] by :class:`Drive` (a twist's yaw rate becomes the bicycle model's
  steering angle atan(L r / v));
- the terrain, ``grid_map_msgs/GridMap`` with an elevation layer and a semantic colour layer (one
  layer of packed RGB, grid_map's own convention, or three layers of 0..255): the patches are cropped
  from the newest map at each step, as the simulator crops them (:func:`vertiakd.patches.crop_patches`).
  Unknown cells (NaN) take the value of the nearest known cell.

Everything is resampled to the log's 10 Hz: poses interpolated linearly (angles unwrapped), each
message stamped with its header time when it has a non-zero one, else with the time it was recorded.
An odometry gap over :data:`MAX_GAP_S` starts a new episode. Odometry and the map must share a frame
(no TF tree is read): a clear error names both frames otherwise.
"""

from __future__ import annotations

import itertools
import math
import re
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiakd.config import DT, MAX_SPEED_MPS, MAX_STEER_RAD, PatchConfig, VehicleConfig
from vertiakd.frames import quat_to_rpy, relative_motion, state_vector, wrap_angle
from vertiakd.logs import Log, LogMeta, make_log
from vertiakd.patches import GridMap, crop_patches

MAX_GAP_S = 0.5  # s without odometry that ends an episode
COMMAND_HOLD_S = 0.5  # s a command holds; later, the vehicle is taken to be commanded to stop
MIN_EPISODE_ROWS = 2  # transitions an episode needs to be kept
WHEELBASE_M = 0.33  # m, the simulated vehicle's; give the robot's with Drive(wheelbase_m=...)

ODOMETRY_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
COMMAND_TYPES = (
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/TwistStamped",
    "ackermann_msgs/msg/AckermannDrive",
    "ackermann_msgs/msg/AckermannDriveStamped",
)
MAP_TYPES = ("grid_map_msgs/msg/GridMap",)

# ROS 2 definitions of the message types outside rosbags' standard type store, for bags that do not
# carry their own (ROS 1 bags and MCAP files always do).
EXTRA_ROS2_TYPES = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\n"
    "float32 speed\nfloat32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\n"
    "ackermann_msgs/AckermannDrive drive\n",
    "grid_map_msgs/msg/GridMapInfo": "float64 resolution\nfloat64 length_x\nfloat64 length_y\n"
    "geometry_msgs/Pose pose\n",
    "grid_map_msgs/msg/GridMap": "std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\n"
    "string[] basic_layers\nstd_msgs/Float32MultiArray[] data\nuint16 outer_start_index\n"
    "uint16 inner_start_index\n",
}


class RobotLogError(ValueError):
    """A recording that cannot become a log; the message names what is missing or wrong."""


@dataclass(frozen=True)
class Topics:
    odometry: str = "/odom"
    command: str = "/cmd_vel"
    map: str = "/elevation_map"
    elevation_layer: str = "elevation"
    # One name: a layer of packed RGB (grid_map's colour convention); three: red, green, blue in 0..255.
    rgb_layers: tuple[str, ...] = ("color",)

    def __post_init__(self) -> None:
        if len(self.rgb_layers) not in (1, 3):
            raise RobotLogError(f"rgb layers: give one packed-colour layer or three, got {self.rgb_layers}")


@dataclass(frozen=True)
class Drive:
    """How the robot's commands map to u = [steer, speed] in [-1, 1]."""

    max_speed_mps: float = MAX_SPEED_MPS  # m/s at speed = 1
    max_steer_rad: float = MAX_STEER_RAD  # rad of front wheel angle at steer = 1
    wheelbase_m: float = WHEELBASE_M  # m, for a twist's yaw rate -> steering angle

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_steer_rad", "wheelbase_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise RobotLogError(f"{name} must be finite and > 0, got {value}")

    def normalise(self, steering_rad: float, speed_mps: float) -> np.ndarray:
        u = np.array([steering_rad / self.max_steer_rad, speed_mps / self.max_speed_mps])
        return np.clip(u, -1.0, 1.0)


@dataclass
class _Series:
    """Stamped samples of one topic, in time order once :meth:`sorted`."""

    t: list[float] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    msgtype: str = ""
    frame: str = ""

    def add(self, t: float, value: Any) -> None:
        self.t.append(t)
        self.values.append(value)

    def sorted(self) -> _Series:
        order = np.argsort(np.asarray(self.t), kind="stable")
        return _Series([self.t[i] for i in order], [self.values[i] for i in order], self.msgtype, self.frame)


# --- reading messages -------------------------------------------------------------------------------


def _ros2_name(name: str) -> str:
    """``pkg/Type`` (ROS 1) or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _header(msg: Any) -> Any:
    """A message's std_msgs/Header, or None (ROS 1 grid maps keep theirs in ``info``)."""
    header = getattr(msg, "header", None)
    if header is None and hasattr(msg, "info"):
        header = getattr(msg.info, "header", None)
    return header


def _stamp_s(msg: Any, recorded_ns: int) -> float:
    stamp = getattr(_header(msg), "stamp", None)
    if stamp is not None:
        sec = getattr(stamp, "sec", getattr(stamp, "secs", 0))
        nsec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
        if sec or nsec:
            return sec + nsec * 1e-9
    return recorded_ns * 1e-9


def _frame(msg: Any) -> str:
    return str(getattr(_header(msg), "frame_id", "") or "")


def _read(path: Path, wanted: set[str]) -> tuple[dict[str, list[tuple[int, str, Any]]], dict[str, str]]:
    """(messages of the ``wanted`` topics as (recorded ns, type, message), every topic's type)."""
    if path.is_file() and path.suffix == ".mcap":
        return _read_mcap(path, wanted)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in EXTRA_ROS2_TYPES.items():
        store.register(get_types_from_msg(text, name))
    out: dict[str, list[tuple[int, str, Any]]] = {t: [] for t in wanted}
    try:
        with AnyReader([path], default_typestore=store) as reader:
            types = {c.topic: c.msgtype for c in reader.connections}
            connections = [c for c in reader.connections if c.topic in wanted]
            for connection, recorded, raw in reader.messages(connections=connections):
                out[connection.topic].append(
                    (recorded, connection.msgtype, reader.deserialize(raw, connection.msgtype))
                )
    except Exception as exc:  # rosbags raises its own error types per format; all mean "not readable"
        if isinstance(exc, RobotLogError):
            raise
        raise RobotLogError(f"{path}: not a readable ROS bag: {exc}") from exc
    return out, types


def _read_mcap(path: Path, wanted: set[str]) -> tuple[dict[str, list[tuple[int, str, Any]]], dict[str, str]]:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    stores = {"ros2msg": get_typestore(Stores.ROS2_HUMBLE), "ros1msg": get_typestore(Stores.ROS1_NOETIC)}
    registered: set[tuple[str, str]] = set()
    out: dict[str, list[tuple[int, str, Any]]] = {t: [] for t in wanted}
    types: dict[str, str] = {}
    try:
        with path.open("rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is not None:
                schemas = summary.schemas
                types = {
                    c.topic: _ros2_name(schemas[c.schema_id].name) if c.schema_id in schemas else "schemaless"
                    for c in summary.channels.values()
                }
            for schema, channel, message in reader.iter_messages(topics=sorted(wanted)):
                store = stores.get(schema.encoding) if schema is not None else None
                if schema is None or store is None:
                    encoding = schema.encoding if schema is not None else "schemaless"
                    raise RobotLogError(
                        f"{path}: topic {channel.topic} is {encoding} ({channel.message_encoding}); only "
                        "ROS 1 and ROS 2 messages are read"
                    )
                types[channel.topic] = name = _ros2_name(schema.name)
                if (schema.encoding, schema.name) not in registered:
                    store.register(_definitions(schema.data.decode(), name))
                    registered.add((schema.encoding, schema.name))
                decode = store.deserialize_cdr if schema.encoding == "ros2msg" else store.deserialize_ros1
                out[channel.topic].append((message.log_time, name, decode(message.data, name)))
    except RobotLogError:
        raise
    except Exception as exc:  # the mcap reader's and rosbags' errors alike mean "not readable"
        raise RobotLogError(f"{path}: not a readable MCAP file of ROS messages: {exc}") from exc
    return out, types


def _definitions(text: str, name: str) -> dict[str, Any]:
    """A ROS message definition as MCAP carries it (the type, then each dependency after a ``MSG:``
    line) -> the types to register."""
    from rosbags.typesys import get_types_from_msg

    sections = re.split(r"^=+\s*$", text, flags=re.MULTILINE)
    types = dict(get_types_from_msg(sections[0], name))
    for section in sections[1:]:
        head = re.search(r"^MSG:\s*(\S+)\s*$", section, flags=re.MULTILINE)
        if head is not None:
            body = section[head.end() :]
            types.update(get_types_from_msg(body, _ros2_name(head.group(1))))
    return types


# --- decoding ---------------------------------------------------------------------------------------


def _pose_of(msg: Any, msgtype: str) -> np.ndarray:
    pose = msg.pose.pose if msgtype.endswith(("Odometry", "PoseWithCovarianceStamped")) else msg.pose
    p, q = pose.position, pose.orientation
    rpy = quat_to_rpy(np.array([q.w, q.x, q.y, q.z], dtype=np.float64))
    return np.array([p.x, p.y, p.z, *rpy], dtype=np.float64)


def _command_of(msg: Any, msgtype: str, drive: Drive) -> np.ndarray:
    if "Ackermann" in msgtype:
        d = msg.drive if msgtype.endswith("Stamped") else msg
        return drive.normalise(float(d.steering_angle), float(d.speed))
    twist = msg.twist if msgtype.endswith("Stamped") else msg
    v, r = float(twist.linear.x), float(twist.angular.z)
    # Bicycle model: yaw rate r = v tan(delta) / L. Standing still, a yaw rate says nothing of steering.
    steering = math.atan(drive.wheelbase_m * r / v) if abs(v) > 0.05 else 0.0
    return drive.normalise(steering, v)


def grid_map_of(msg: Any, topics: Topics) -> GridMap:
    """A ``grid_map_msgs/GridMap`` -> our world-aligned map (:class:`vertiakd.patches.GridMap`).

    grid_map stores each layer column-major with its cell (0, 0) at the map's +x, +y corner, rows
    running to -x and columns to -y, in a circular buffer starting at (inner, outer) start index."""
    info = msg.info
    res = float(info.resolution)
    rows, cols = round(float(info.length_x) / res), round(float(info.length_y) / res)
    q = info.pose.orientation
    rpy = quat_to_rpy(np.array([q.w, q.x, q.y, q.z], dtype=np.float64))
    if np.abs(wrap_angle(rpy)).max() > 1e-3:
        raise RobotLogError(
            f"grid map pose is rotated (rpy {np.round(rpy, 4).tolist()}): only maps aligned "
            "with their frame are read"
        )
    if not (res > 0 and rows > 1 and cols > 1):
        raise RobotLogError(f"grid map of {rows} x {cols} cells at {res} m: too small to crop patches from")
    layers = list(msg.layers)

    def layer(name: str) -> np.ndarray:
        if name not in layers:
            raise RobotLogError(f"grid map has no layer {name!r}; it has {layers}")
        flat = np.asarray(msg.data[layers.index(name)].data, dtype=np.float32)
        if flat.size != rows * cols:
            raise RobotLogError(
                f"grid map layer {name!r} has {flat.size} cells, its info says {rows} x {cols}"
            )
        cells = flat.reshape(cols, rows).T  # column-major
        cells = np.roll(cells, (-int(msg.inner_start_index), -int(msg.outer_start_index)), axis=(0, 1))
        return cells[::-1, ::-1].T  # (i along +y, j along +x), as GridMap holds it

    elevation = _fill_unknown(layer(topics.elevation_layer), topics.elevation_layer)
    if len(topics.rgb_layers) == 1:
        packed = layer(topics.rgb_layers[0])
        bits = np.nan_to_num(packed, nan=0.0).astype("<f4").view("<u4")
        rgb = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=-1).astype(np.uint8)
    else:
        channels = [_fill_unknown(layer(name), name) for name in topics.rgb_layers]
        rgb = np.clip(np.stack(channels, axis=-1), 0, 255).round().astype(np.uint8)
    origin = (
        float(info.pose.position.x) - rows * res / 2 + res / 2,
        float(info.pose.position.y) - cols * res / 2 + res / 2,
    )
    return GridMap.from_arrays(elevation, rgb, origin, res)


def _fill_unknown(values: np.ndarray, name: str) -> np.ndarray:
    unknown = ~np.isfinite(values)
    if unknown.all():
        raise RobotLogError(f"grid map layer {name!r} has no known cell")
    if not unknown.any():
        return values
    from scipy.ndimage import distance_transform_edt

    nearest = distance_transform_edt(unknown, return_distances=False, return_indices=True)
    return values[tuple(nearest)]


# --- resampling -------------------------------------------------------------------------------------


def _series(messages: list[tuple[int, str, Any]], decode: Any) -> _Series:
    out = _Series()
    for recorded, msgtype, msg in messages:
        out.msgtype = msgtype
        out.frame = out.frame or _frame(msg)
        out.add(_stamp_s(msg, recorded), decode(msg, msgtype))
    return out.sorted()


def _interpolate_poses(t: np.ndarray, poses: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses (M, 6) at times t (M,) -> (len(at), 6): linear, angles unwrapped first."""
    unwrapped = poses.copy()
    unwrapped[:, 3:] = np.unwrap(poses[:, 3:], axis=0)
    out = np.stack([np.interp(at, t, unwrapped[:, k]) for k in range(6)], axis=1)
    out[:, 3:] = wrap_angle(out[:, 3:])
    return out


def _segments(t: np.ndarray, start: float, stop: float) -> list[tuple[float, float]]:
    """Stretches of [start, stop] with no odometry gap over MAX_GAP_S."""
    inside = t[(t >= start) & (t <= stop)]
    if len(inside) < 2:
        return []
    cuts = np.flatnonzero(np.diff(inside) > MAX_GAP_S)
    bounds = [0, *(cuts + 1).tolist(), len(inside)]
    return [(float(inside[a]), float(inside[b - 1])) for a, b in itertools.pairwise(bounds) if b - a > 1]


@dataclass(frozen=True)
class Imported:
    log: Log
    topics: dict[str, str]  # role -> topic
    types: dict[str, str]  # role -> message type
    messages: dict[str, int]  # role -> messages read
    episodes: int


def import_bag(
    path: str | Path,
    config: VehicleConfig,
    patch: PatchConfig,
    *,
    topics: Topics | None = None,
    drive: Drive | None = None,
    world_id: str | None = None,
    vehicle_id: str | None = None,
) -> Imported:
    """Read the recording at ``path`` (a ``.bag``, a ROS 2 bag folder or an ``.mcap``) into a validated
    10 Hz log of ``config``, with ``patch``'s geometry (module docstring). RobotLogError names what is
    missing: a topic (with the topics the file has), a message type, a map layer, overlapping data."""
    path = Path(path)
    topics, drive = topics or Topics(), drive or Drive()
    if not path.exists():
        raise RobotLogError(f"{path}: no such file or folder")
    roles = {"odometry": topics.odometry, "command": topics.command, "map": topics.map}
    raw, types = _read(path, set(roles.values()))
    for role, topic in roles.items():
        if not raw[topic]:
            listing = ", ".join(f"{t} ({m})" for t, m in sorted(types.items())) or "none"
            raise RobotLogError(
                f"{path}: no {role} messages on {topic!r} (--{role}-topic); its topics: {listing}"
            )
    accepted = {"odometry": ODOMETRY_TYPES, "command": COMMAND_TYPES, "map": MAP_TYPES}
    for role, topic in roles.items():
        msgtype = raw[topic][0][1]
        if msgtype not in accepted[role]:
            raise RobotLogError(f"{topic} is {msgtype}; {role} must be one of {', '.join(accepted[role])}")

    odometry = _series(raw[topics.odometry], _pose_of)
    commands = _series(raw[topics.command], lambda m, k: _command_of(m, k, drive))
    maps = _series(raw[topics.map], lambda m, _k: grid_map_of(m, topics))
    if odometry.frame and maps.frame and odometry.frame != maps.frame:
        raise RobotLogError(
            f"odometry is in frame {odometry.frame!r} and the map in {maps.frame!r}: record both in one "
            "frame (no TF tree is read)"
        )
    odo_t, odo_pose = np.asarray(odometry.t), np.stack(odometry.values)
    start = max(odo_t[0], commands.t[0], maps.t[0])
    stretches = _segments(odo_t, start, odo_t[-1])

    rows: dict[str, list[np.ndarray]] = {
        k: [] for k in ("x", "u", "x_next", "pose", "elev", "rgb", "episode", "t")
    }
    episode, starts = 0, []  # starts: each episode's first row on the recording's clock (s)
    for a, b in stretches:
        grid_t = a + DT * np.arange(math.floor((b - a) / DT + 1e-9) + 1)
        if len(grid_t) < MIN_EPISODE_ROWS + 2:
            continue
        poses = _interpolate_poses(odo_t, odo_pose, grid_t)
        before = relative_motion(poses[:-2], poses[1:-1])  # the step that ended at each row's t
        x = state_vector(poses[1:-1, 3], poses[1:-1, 4], before[:, 5] / DT, before[:, 0] / DT)
        x_next = relative_motion(poses[1:-1], poses[2:])
        at = grid_t[1:-1]
        u = np.stack([_held(commands, s) for s in at])
        elev, rgb = _patches(maps, at, poses[1:-1], patch)
        for key, value in (
            ("x", x),
            ("u", u),
            ("x_next", x_next),
            ("pose", poses[1:-1]),
            ("elev", elev),
            ("rgb", rgb),
        ):
            rows[key].append(value)
        rows["episode"].append(np.full(len(at), episode))
        rows["t"].append(at - at[0])
        starts.append(round(float(at[0]), 6))
        episode += 1
    if not episode:
        raise RobotLogError(
            f"{path}: no stretch of {(MIN_EPISODE_ROWS + 2) * DT:.1f} s with odometry (gaps under "
            f"{MAX_GAP_S} s) after the first command and map"
        )
    meta = LogMeta(
        world_id=world_id or _world_id(path),
        patch_size=patch.size,
        patch_resolution=patch.resolution,
        vehicle_config=config,
        vehicle_id=vehicle_id,
        source="robot",
        extra={
            "recording": path.name,
            "topics": roles,
            "frame": odometry.frame or maps.frame,
            "episode_start_s": starts,
        },
    )
    cat = {k: np.concatenate(v) for k, v in rows.items()}
    log = make_log(
        meta,
        x=cat["x"],
        u=cat["u"],
        x_next=cat["x_next"],
        pose=cat["pose"],
        elev_patch=cat["elev"],
        rgb_patch=cat["rgb"],
        episode=cat["episode"],
        t=cat["t"],
    )
    return Imported(
        log,
        roles,
        {"odometry": odometry.msgtype, "command": commands.msgtype, "map": maps.msgtype},
        {role: len(raw[topic]) for role, topic in roles.items()},
        episode,
    )


def _held(commands: _Series, t: float) -> np.ndarray:
    """The command in force at ``t``: the newest at or before it, zero once it is COMMAND_HOLD_S old."""
    i = bisect_right(commands.t, t + 1e-9) - 1
    if i < 0 or t - commands.t[i] > COMMAND_HOLD_S:
        return np.zeros(2)
    return np.asarray(commands.values[i], dtype=np.float64)


def _patches(
    maps: _Series, at: np.ndarray, poses: np.ndarray, patch: PatchConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Patches at ``poses`` from the newest map at or before each time ``at``, one crop per map."""
    which = np.asarray([max(bisect_right(maps.t, s + 1e-9) - 1, 0) for s in at])
    elev = np.empty((len(at), patch.size, patch.size), np.float32)
    rgb = np.empty((len(at), patch.size, patch.size, 3), np.uint8)
    for m in np.unique(which):
        sel = which == m
        e, c = crop_patches(maps.values[m], torch.from_numpy(poses[sel]), patch.size, patch.resolution)
        elev[sel], rgb[sel] = e.numpy(), c.round().clamp(0, 255).to(torch.uint8).numpy()
    return elev, rgb


def _world_id(path: Path) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", path.stem if path.is_file() else path.name).strip("-.")
    return stem or "robot"
