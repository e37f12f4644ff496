"""The Zenoh contract between a vehicle (the simulated vehicle process) and its client: the one home
of the key expressions, the message schemas and the session configuration.

Key expressions (one vehicle id per process; ``{id}`` passes :func:`check_vehicle_id`):

=======================================  ==================  =============================================
key                                      kind                payload
=======================================  ==================  =============================================
``vertiakd/@v1/vehicle/{id}/state``      put, vehicle        :class:`StateMsg`, every step (10 Hz)
``vertiakd/@v1/vehicle/{id}/map``        put, vehicle        :class:`LocalMapMsg`, every map_every steps
``vertiakd/@v1/vehicle/{id}/cmd``        put, client         :class:`CommandMsg`
``vertiakd/@v1/vehicle/{id}/reset``      queryable, vehicle  query :class:`ResetRequest`, reply
                                                             :class:`ResetReply`
``vertiakd/@v1/vehicle/{id}/alive``      liveliness token    (none)
=======================================  ==================  =============================================

The ``@v1`` chunk is verbatim in Zenoh: wildcards never match it, so a peer speaking another wire
version cannot subscribe to these keys by accident.

Payload layout (all messages; never pickle)::

    b"VKD" | version u8 | kind u8 | header length u32 (little-endian) | UTF-8 JSON header | arrays

The JSON header holds the scalar fields plus ``"_shapes"`` (the shape of every array); the arrays
follow in the schema's order as raw little-endian C-order bytes. :meth:`decode` checks the version,
kind, header fields and types, shapes, lengths and finiteness, and raises :class:`WireError` naming
``Message.field`` at fault. Constructing a message runs the same checks, so nothing invalid is sent.
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from vertiakd.config import CONTROL_DIM, STATE_DIM, is_vehicle_id
from vertiakd.patches import GridMap

if TYPE_CHECKING:
    import zenoh

WIRE_VERSION = 1
KEY_PREFIX = f"vertiakd/@v{WIRE_VERSION}"
ALIVE_ALL = f"{KEY_PREFIX}/vehicle/*/alive"  # liveliness key expression matching every vehicle
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where `vertiakd sim` listens and clients connect by default
WATCHDOG_S = 0.3  # s without a command after which a vehicle brakes to a stop
POSE_DIM = 6  # [x, y, z, roll, pitch, yaw] (m, rad)

_MAGIC = b"VKD"
_PREFIX = struct.Struct("<3sBBI")  # magic, version, kind, header length
_LEAVES = ("state", "map", "cmd", "reset", "alive")


class WireError(ValueError):
    """A message is invalid; ``field`` is ``Message.field`` (or ``Message`` for the framing)."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


# --- Key expressions ----------------------------------------------------------------------------


def check_vehicle_id(vehicle_id: str) -> str:
    """Return ``vehicle_id`` if it is one (:func:`vertiakd.config.is_vehicle_id`), else ValueError."""
    if not is_vehicle_id(vehicle_id):
        raise ValueError(
            f"vehicle id {vehicle_id!r} is invalid: use 1-64 characters of letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return vehicle_id


def vehicle_key(vehicle_id: str) -> str:
    """``vertiakd/@v1/vehicle/{id}``, the root of one vehicle's keys."""
    return f"{KEY_PREFIX}/vehicle/{check_vehicle_id(vehicle_id)}"


def state_key(vehicle_id: str) -> str:
    return f"{vehicle_key(vehicle_id)}/state"


def map_key(vehicle_id: str) -> str:
    return f"{vehicle_key(vehicle_id)}/map"


def cmd_key(vehicle_id: str) -> str:
    return f"{vehicle_key(vehicle_id)}/cmd"


def reset_key(vehicle_id: str) -> str:
    return f"{vehicle_key(vehicle_id)}/reset"


def alive_key(vehicle_id: str) -> str:
    return f"{vehicle_key(vehicle_id)}/alive"


def vehicle_id_from_key(key: str) -> str:
    """The vehicle id in a key such as ``vertiakd/@v1/vehicle/{id}/alive`` (e.g. a liveliness sample)."""
    parts = str(key).split("/")
    if len(parts) != 5 or "/".join(parts[:3]) != f"{KEY_PREFIX}/vehicle" or parts[4] not in _LEAVES:
        raise ValueError(f"{key!r} is not a {KEY_PREFIX}/vehicle/{{id}}/{{{'|'.join(_LEAVES)}}} key")
    return check_vehicle_id(parts[3])


# --- Field validators (shared by construction and decoding) -------------------------------------

_Validator = Callable[[str, Any], Any]


def _int(field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireError(field, f"must be an integer, got {type(value).__name__}")
    return int(value)


def _count(field: str, value: Any) -> int:
    n = _int(field, value)
    if n < 0:
        raise WireError(field, f"must be >= 0, got {n}")
    return n


def _float(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise WireError(field, f"must be a number, got {type(value).__name__}")
    f = float(value)
    if not math.isfinite(f):
        raise WireError(field, f"must be finite, got {f}")
    return f


def _positive(field: str, value: Any) -> float:
    f = _float(field, value)
    if f <= 0:
        raise WireError(field, f"must be positive, got {f}")
    return f


def _bool(field: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise WireError(field, f"must be a boolean, got {type(value).__name__}")
    return bool(value)


def _str(field: str, value: Any) -> str:
    if not isinstance(value, str):
        raise WireError(field, f"must be a string, got {type(value).__name__}")
    return value


def _vehicle_id(field: str, value: Any) -> str:
    try:
        return check_vehicle_id(value)
    except ValueError as exc:
        raise WireError(field, str(exc)) from None


def _floats(n: int) -> _Validator:
    def check(field: str, value: Any) -> tuple[float, ...]:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise WireError(field, f"must be {n} numbers, got {value!r}")
        return tuple(_float(f"{field}[{i}]", v) for i, v in enumerate(value))

    return check


def _optional(check: _Validator) -> _Validator:
    def optional(field: str, value: Any) -> Any:
        return None if value is None else check(field, value)

    return optional


def _array(
    field: str, value: Any, dtype: np.dtype, pattern: tuple[int | str, ...], dims: dict[str, int]
) -> np.ndarray:
    """``value`` as ``dtype`` shaped like ``pattern``; named dims bind across arrays through ``dims``."""
    a = np.asarray(value)
    if dtype.kind == "u" and a.dtype != dtype:
        raise WireError(field, f"must be {dtype.name}, got {a.dtype}")
    if a.dtype.kind not in "fiu":
        raise WireError(field, f"must be numeric, got {a.dtype}")
    a = a.astype(dtype, copy=False)
    expected = "(" + ", ".join(str(p) for p in pattern) + ("," if len(pattern) == 1 else "") + ")"
    if a.ndim != len(pattern):
        raise WireError(field, f"must have shape {expected}, got {a.shape}")
    for size, want in zip(a.shape, pattern, strict=True):
        if isinstance(want, int):
            if size != want:
                raise WireError(field, f"must have shape {expected}, got {a.shape}")
        elif size < 1:
            raise WireError(field, f"dimension {want} must be >= 1, got shape {a.shape}")
        elif dims.setdefault(want, size) != size:
            raise WireError(
                field, f"dimension {want}={size} disagrees with {want}={dims[want]} of another array"
            )
    if dtype.kind == "f" and not np.isfinite(a).all():
        raise WireError(field, "contains NaN or infinite values")
    return a


def _in_unit_box(field: str, u: np.ndarray) -> None:
    if np.abs(u).max() > 1.0:
        raise WireError(field, f"controls are normalised to [-1, 1], got {u.tolist()}")


# --- Messages -----------------------------------------------------------------------------------

_F64, _F32, _U8 = np.dtype("<f8"), np.dtype("<f4"), np.dtype("u1")


class _Message:
    """Shared codec. Subclasses are frozen dataclasses declaring KIND, SCALARS and ARRAYS."""

    KIND: ClassVar[int]
    SCALARS: ClassVar[dict[str, _Validator]]  # header fields, in order
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]]  # name -> (dtype, shape pattern)

    def __post_init__(self) -> None:
        name = type(self).__name__
        for field, check in self.SCALARS.items():
            object.__setattr__(self, field, check(f"{name}.{field}", getattr(self, field)))
        dims: dict[str, int] = {}
        for field, (dtype, pattern) in self.ARRAYS.items():
            array = _array(f"{name}.{field}", getattr(self, field), dtype, pattern, dims)
            object.__setattr__(self, field, array)
        self._check()

    def _check(self) -> None:
        """Message-specific checks beyond types and shapes."""

    def encode(self) -> bytes:
        arrays = [getattr(self, field) for field in self.ARRAYS]
        header: dict[str, Any] = {field: getattr(self, field) for field in self.SCALARS}
        header["_shapes"] = {field: list(a.shape) for field, a in zip(self.ARRAYS, arrays, strict=True)}
        text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
        prefix = _PREFIX.pack(_MAGIC, WIRE_VERSION, self.KIND, len(text))
        return b"".join([prefix, text, *(np.ascontiguousarray(a).tobytes() for a in arrays)])

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse and validate ``payload``; raises :class:`WireError` naming the field at fault."""
        name = cls.__name__
        buf = bytes(payload)
        if len(buf) < _PREFIX.size:
            raise WireError(
                name, f"payload of {len(buf)} bytes is shorter than the {_PREFIX.size}-byte prefix"
            )
        magic, version, kind, header_len = _PREFIX.unpack_from(buf)
        if magic != _MAGIC:
            raise WireError(f"{name}.magic", f"not a vertiakd wire message (starts {magic!r})")
        if version != WIRE_VERSION:
            raise WireError(f"{name}.version", f"wire version {version}, this build speaks {WIRE_VERSION}")
        if kind != cls.KIND:
            raise WireError(f"{name}.kind", f"message kind {_KIND_NAMES.get(kind, kind)}, expected {name}")
        end = _PREFIX.size + header_len
        if len(buf) < end:
            raise WireError(
                f"{name}.header", f"truncated: {header_len} bytes declared, {len(buf) - _PREFIX.size} present"
            )
        try:
            header = json.loads(buf[_PREFIX.size : end])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise WireError(f"{name}.header", f"not valid JSON ({exc})") from None
        if not isinstance(header, dict):
            raise WireError(f"{name}.header", f"must be a JSON object, got {type(header).__name__}")
        shapes = header.pop("_shapes", None)
        missing = [f for f in cls.SCALARS if f not in header]
        if missing:
            raise WireError(f"{name}.{missing[0]}", "missing")
        unknown = sorted(set(header) - set(cls.SCALARS))
        if unknown:
            raise WireError(f"{name}.{unknown[0]}", "unknown field")
        if not isinstance(shapes, dict) or set(shapes) != set(cls.ARRAYS):
            raise WireError(
                f"{name}._shapes", f"must give the shapes of {sorted(cls.ARRAYS)}, got {shapes!r}"
            )
        arrays: dict[str, np.ndarray] = {}
        offset = end
        for field, (dtype, pattern) in cls.ARRAYS.items():
            shape = shapes[field]
            if (
                not isinstance(shape, list)
                or len(shape) != len(pattern)
                or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
            ):
                raise WireError(f"{name}.{field}", f"declared shape {shape!r} does not fit {pattern}")
            count = math.prod(shape)
            if offset + count * dtype.itemsize > len(buf):
                raise WireError(
                    f"{name}.{field}",
                    f"truncated: needs {count * dtype.itemsize} bytes at offset {offset}, "
                    f"payload has {len(buf)}",
                )
            arrays[field] = np.frombuffer(buf, dtype, count=count, offset=offset).reshape(shape)
            offset += count * dtype.itemsize
        if offset != len(buf):
            raise WireError(name, f"{len(buf) - offset} unexpected bytes after the last array")
        return cls(**header, **arrays)


@dataclass(frozen=True, eq=False)
class StateMsg(_Message):
    """What a vehicle publishes every step on :func:`state_key`."""

    vehicle_id: str
    seq: int  # step counter of the process, +1 per published state
    t: float  # s, simulated time since the last reset
    stamp: float  # s, wall clock (time.time()) when published, for latency measurements
    episode: int  # resets so far; a reset starts a new episode
    rolled_over: bool
    braking: bool  # the watchdog is braking because no command arrived for WATCHDOG_S
    # s, from publishing state ``CommandMsg.state_seq`` to receiving that command, measured on the
    # vehicle's clock for the latest command that echoed a state (None before the first one).
    command_latency: float | None
    pose: np.ndarray  # (6,) float64 world pose [x, y, z, roll, pitch, yaw] (m, rad)
    x: np.ndarray  # (8,) float32 x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v] (rad, rad/s, m/s)
    u: np.ndarray  # (2,) float32 u applied during the step that led here, [steer, speed] in [-1, 1]

    KIND: ClassVar[int] = 1
    SCALARS: ClassVar[dict[str, _Validator]] = {
        "vehicle_id": _vehicle_id,
        "seq": _count,
        "t": _float,
        "stamp": _float,
        "episode": _count,
        "rolled_over": _bool,
        "braking": _bool,
        "command_latency": _optional(_float),
    }
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]] = {
        "pose": (_F64, (POSE_DIM,)),
        "x": (_F32, (STATE_DIM,)),
        "u": (_F32, (CONTROL_DIM,)),
    }

    def _check(self) -> None:
        _in_unit_box("StateMsg.u", self.u)


@dataclass(frozen=True, eq=False)
class CommandMsg(_Message):
    """A control command a client puts on :func:`cmd_key`; the vehicle applies the newest one."""

    seq: int  # client's command counter
    stamp: float  # s, wall clock when sent
    state_seq: int | None  # seq of the StateMsg this command answers (None: not an answer)
    u: np.ndarray  # (2,) float32 [steer, speed] in [-1, 1]

    KIND: ClassVar[int] = 2
    SCALARS: ClassVar[dict[str, _Validator]] = {
        "seq": _count,
        "stamp": _float,
        "state_seq": _optional(_count),
    }
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]] = {"u": (_F32, (CONTROL_DIM,))}

    def _check(self) -> None:
        _in_unit_box("CommandMsg.u", self.u)


@dataclass(frozen=True, eq=False)
class LocalMapMsg(_Message):
    """A world-aligned window of the terrain around the vehicle, on :func:`map_key`.

    Axes follow :class:`vertiakd.patches.GridMap`: ``elevation[i, j]`` is the absolute terrain height at
    world ``(origin[0] + j * resolution, origin[1] + i * resolution)``; rows run +y, columns +x.
    """

    vehicle_id: str
    seq: int  # seq of the StateMsg published with this map
    t: float  # s, simulated time of that state
    origin: tuple[float, float]  # m, world (x, y) of cell (0, 0)
    resolution: float  # m per cell
    elevation: np.ndarray  # (H, W) float32, m, absolute terrain height
    rgb: np.ndarray  # (H, W, 3) uint8 semantic colour

    KIND: ClassVar[int] = 3
    SCALARS: ClassVar[dict[str, _Validator]] = {
        "vehicle_id": _vehicle_id,
        "seq": _count,
        "t": _float,
        "origin": _floats(2),
        "resolution": _positive,
    }
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]] = {
        "elevation": (_F32, ("H", "W")),
        "rgb": (_U8, ("H", "W", 3)),
    }

    def grid_map(self) -> GridMap:
        """The window as a 4-channel :class:`GridMap` ``[elevation_m, r, g, b]`` for patch cropping."""
        return GridMap.from_arrays(self.elevation, self.rgb, self.origin, self.resolution)


@dataclass(frozen=True, eq=False)
class ResetRequest(_Message):
    """Query payload for :func:`reset_key`: put the vehicle back at a start pose."""

    start: tuple[float, float, float] | None = None  # (x m, y m, yaw rad); None: the process's start pose

    KIND: ClassVar[int] = 4
    SCALARS: ClassVar[dict[str, _Validator]] = {"start": _optional(_floats(3))}
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]] = {}


@dataclass(frozen=True, eq=False)
class ResetReply(_Message):
    """Reply to a :class:`ResetRequest`."""

    vehicle_id: str
    ok: bool
    reason: str  # why a reset was refused ("" when ok)
    episode: int  # episode that starts with this reset (unchanged when refused)
    pose: np.ndarray  # (6,) float64 world pose after the reset (m, rad)

    KIND: ClassVar[int] = 5
    SCALARS: ClassVar[dict[str, _Validator]] = {
        "vehicle_id": _vehicle_id,
        "ok": _bool,
        "reason": _str,
        "episode": _count,
    }
    ARRAYS: ClassVar[dict[str, tuple[np.dtype, tuple[int | str, ...]]]] = {"pose": (_F64, (POSE_DIM,))}


_KIND_NAMES = {
    cls.KIND: cls.__name__ for cls in (StateMsg, CommandMsg, LocalMapMsg, ResetRequest, ResetReply)
}


# --- Session ------------------------------------------------------------------------------------

_ENDPOINT = re.compile(r"[a-z][a-z0-9]*/\S+")


def _check_locator(name: str, value: str) -> None:
    if not _ENDPOINT.fullmatch(value):
        raise ValueError(f"{name} {value!r} is not a Zenoh locator such as 'tcp/127.0.0.1:7447'")


def session_config(endpoint: str | None = None, listen: str | None = None) -> zenoh.Config:
    """A Zenoh peer configuration with multicast scouting off.

    Args:
        endpoint: locator to connect to, e.g. ``"tcp/127.0.0.1:7447"`` (a vehicle process on loopback,
            or a router in deployment). None: connect to nobody; others must connect here.
        listen: locator to listen on. None: an ephemeral loopback port, so nothing is reachable from
            other machines unless asked for.
    """
    import zenoh

    for name, value in (("endpoint", endpoint), ("listen", listen)):
        if value is not None:
            _check_locator(name, value)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen or "tcp/127.0.0.1:0"]))
    if endpoint is not None:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return conf


def router_config(listen: Sequence[str], multicast: bool = False) -> zenoh.Config:
    """A Zenoh router configuration: vehicles and clients in different processes or machines connect to
    one of the ``listen`` locators and the router forwards between them (what the ``eclipse/zenoh``
    image's ``zenohd`` does in a deployment). Multicast scouting stays off unless ``multicast``."""
    import zenoh

    if not listen:
        raise ValueError("listen: give at least one locator, e.g. 'tcp/0.0.0.0:7447'")
    for value in listen:
        _check_locator("listen", value)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf
