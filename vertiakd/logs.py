"""The log format: one file format for sim recordings, training datasets and uploads.

A log is an ``.npz`` (never pickled) holding one vehicle's transitions in one world. Members are
written stored, not deflated: terrain patches shrink by ~11% compressed while decompressing a one-minute
upload cost 48 ms of the server's prior request against 7 ms stored. Compressed archives are read too.

=============  ========  ===============  ==========================================================
field          dtype     shape            meaning
=============  ========  ===============  ==========================================================
``x``          float32   (N, 8)           x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v] (rad, rad/s, m/s)
``u``          float32   (N, 2)           u_t = [steer, speed] normalised to [-1, 1]
``x_next``     float32   (N, 6)           x_{t+1} = [dx, dy, dz, roll', pitch', dyaw] (m, rad)
``pose``       float64   (N, 6)           world pose at t: [x, y, z, roll, pitch, yaw] (m, rad)
``elev_patch`` float16   (N, S, S)        elevation patch, metres relative to the ground under the
                                          vehicle (see :mod:`vertiakd.patches` for the axes)
``rgb_patch``  uint8     (N, S, S, 3)     RGB semantic patch
``episode``    int32     (N,)             episode id; an episode's rows are contiguous, in time order
``t``          float32   (N,)             s since the start of the episode
``metadata``   uint8     (bytes,)         UTF-8 JSON of :class:`LogMeta`
=============  ========  ===============  ==========================================================

:func:`read_log` validates everything and raises :class:`LogFormatError` naming the field at fault; it
checks every member's npy header before it decompresses an array, so a file is refused by the dtypes,
shapes and size it declares without costing that size in memory.
"""

from __future__ import annotations

import copy
import io
import itertools
import json
import math
import os
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from vertiakd.config import (
    CONTROL_DIM,
    DT,
    NEXT_STATE_DIM,
    STATE_DIM,
    VEHICLE_ID_RULE,
    VehicleConfig,
    is_vehicle_id,
)

LOG_FORMAT = "vertiakd-log"
LOG_FORMAT_VERSION = 1
DEFAULT_MAX_UNCOMPRESSED = 4 << 30  # bytes; a guard against archives whose arrays declare huge shapes
MAX_METADATA_BYTES = 1 << 20  # a log's JSON metadata; a few hundred bytes in practice
MAX_DIRECTORY_BYTES = 64 << 10  # a log file's zip central directory, which lists its members
# The zip end record: signature, two disk numbers, two entry counts, directory size and offset, comment
# length.
_END_RECORD = struct.Struct("<4s4H2LH")
_ZERO_STATE_COLUMNS = (0, 1, 2, 5)  # x, y, z and yaw are reset to zero in the body frame


PLATFORM_KEY = "platform"  # the key of LogMeta.extra that names the vehicle's platform


class LogFormatError(ValueError):
    """A file is not a valid log; the message names the field or the problem."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class LogMeta(BaseModel):
    """Metadata of one log (JSON inside the archive)."""

    model_config = ConfigDict(extra="forbid")

    format: str = LOG_FORMAT
    format_version: int = LOG_FORMAT_VERSION
    world_id: str = Field(min_length=1, description="id of the world the log was recorded in")
    patch_size: int = Field(gt=0, description="S, patch side in pixels")
    patch_resolution: float = Field(gt=0, description="metres per patch pixel")
    dt: float = Field(default=DT, gt=0, description="s between consecutive transitions")
    vehicle_config: VehicleConfig | None = None
    vehicle_id: str | None = None
    source: str = "sim"
    # The simulator and physics version that recorded a sim log (``sim.vehicle.SIMULATOR``); None for a
    # real robot or a log older than the field. Data of different physics must not be mixed.
    simulator: str | None = None
    # Why each episode ended, by episode id ("time_limit", "rollover", "stuck", ...).
    episode_end: dict[str, str] = Field(default_factory=dict)
    # Free-form; ``platform`` in it, when there, names the vehicle's platform (see :attr:`platform`).
    extra: dict[str, Any] = Field(default_factory=dict)

    @field_validator("extra")
    @classmethod
    def _platform_is_a_name(cls, extra: dict[str, Any]) -> dict[str, Any]:
        name = extra.get(PLATFORM_KEY)
        if name is not None and not is_vehicle_id(name):
            raise ValueError(f"{PLATFORM_KEY} {name!r} must be {VEHICLE_ID_RULE}")
        return extra

    @property
    def platform(self) -> str | None:
        """The vehicle's platform as the log names it (``extra["platform"]``: the simulator writes it for
        every platform but the fleet's four-wheeler, ``sim.vehicle.PLATFORMS``); None when it names none."""
        name = self.extra.get(PLATFORM_KEY)
        return None if name is None else str(name)


# name -> (dtype kind check, stored dtype, trailing shape builder from patch size)
_FLOAT = "f"
_ARRAY_SPECS: dict[str, tuple[str, np.dtype, Any]] = {
    "x": (_FLOAT, np.dtype(np.float32), lambda s: (STATE_DIM,)),
    "u": (_FLOAT, np.dtype(np.float32), lambda s: (CONTROL_DIM,)),
    "x_next": (_FLOAT, np.dtype(np.float32), lambda s: (NEXT_STATE_DIM,)),
    "pose": (_FLOAT, np.dtype(np.float64), lambda s: (6,)),
    "elev_patch": (_FLOAT, np.dtype(np.float16), lambda s: (s, s)),
    "rgb_patch": ("u1", np.dtype(np.uint8), lambda s: (s, s, 3)),
    "episode": ("i", np.dtype(np.int32), lambda s: ()),
    "t": (_FLOAT, np.dtype(np.float32), lambda s: ()),
}


@dataclass(frozen=True)
class Log:
    """One vehicle's transitions in one world; arrays as in the module table, N rows each."""

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    pose: np.ndarray
    elev_patch: np.ndarray
    rgb_patch: np.ndarray
    episode: np.ndarray
    t: np.ndarray
    meta: LogMeta

    def __post_init__(self) -> None:
        validate(self)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}

    def with_vehicle_config(self, config: VehicleConfig | None) -> Log:
        """The same log with ``meta.vehicle_config`` replaced. The arrays are shared, not re-validated:
        the configuration constrains none of them, and checking a one-minute log again cost the served
        prior ~0.6 ms."""
        log = copy.copy(self)  # a shallow copy does not run __init__, so validate() stays untouched
        object.__setattr__(log, "meta", self.meta.model_copy(update={"vehicle_config": config}))
        return log

    def select(self, rows: np.ndarray | slice) -> Log:
        """A log of the given rows (indices, boolean mask or slice); episodes must stay contiguous."""
        sliced: dict[str, Any] = {k: v[rows] for k, v in self.arrays().items()}
        return replace(self, **sliced)

    def episode_slices(self) -> Iterator[slice]:
        """Row slices of each episode, in order."""
        if len(self) == 0:
            return
        cuts = np.flatnonzero(np.diff(self.episode)) + 1
        bounds = [0, *cuts.tolist(), len(self)]
        for a, b in itertools.pairwise(bounds):
            yield slice(a, b)

    def window_starts(self, length: int, stride: int) -> np.ndarray:
        """First rows of every window of ``length`` consecutive transitions inside one episode."""
        if length <= 0 or stride <= 0:
            raise ValueError(f"window length and stride must be positive, got {length}, {stride}")
        starts = [np.arange(s.start, s.stop - length + 1, stride) for s in self.episode_slices()]
        return np.concatenate(starts).astype(np.int64) if starts else np.zeros(0, dtype=np.int64)

    def window_rows(self, length: int, stride: int) -> np.ndarray:
        """(N,) bool: the rows inside at least one of :meth:`window_starts`' windows."""
        covered = np.zeros(len(self) + 1, dtype=np.int64)
        starts = self.window_starts(length, stride)
        np.add.at(covered, starts, 1)
        np.add.at(covered, starts + length, -1)
        return np.cumsum(covered[:-1]) > 0

    @property
    def duration(self) -> float:
        """Seconds of driving in the log."""
        return len(self) * self.meta.dt


def _fail(field: str, problem: str) -> LogFormatError:
    return LogFormatError(field, problem)


def _non_finite(arr: np.ndarray) -> np.ndarray:
    """Boolean mask of the NaN and Inf entries of a float array."""
    if arr.dtype == np.float16:
        # An all-ones exponent is Inf or NaN: an integer test on the bits is ~9x faster than isfinite,
        # which converts every half float (the elevation patches, the bulk of an upload).
        return (arr.view(np.uint16) & 0x7C00) == 0x7C00
    return ~np.isfinite(arr)


def _check_layout(layout: Mapping[str, tuple[np.dtype, tuple[int, ...]]], patch_size: int) -> int:
    """The rows of arrays of these dtypes and shapes (name -> (dtype, shape)) if they make a log of
    patches of side ``patch_size``; else :class:`LogFormatError`. Decided on dtypes and shapes alone, so
    a file's npy headers are checked before any array is read."""
    n = None
    for name, (kind, stored, trailing) in _ARRAY_SPECS.items():
        dtype, shape = layout[name]
        ok_kind = dtype.kind == kind if kind != "u1" else dtype == np.uint8
        if kind == "i":
            ok_kind = dtype.kind in "iu"
        if not ok_kind:
            raise _fail(name, f"wrong dtype {dtype}, expected {stored}")
        want = trailing(patch_size)
        if len(shape) != 1 + len(want) or tuple(shape[1:]) != want:
            raise _fail(name, f"wrong shape {tuple(shape)}, expected (N, {', '.join(map(str, want))})")
        if n is None:
            n = shape[0]
        elif shape[0] != n:
            raise _fail(name, f"has {shape[0]} rows but x has {n}")
    assert n is not None
    return n


def validate(log: Log) -> None:
    """Check dtypes, shapes, finiteness and the body-frame contract; raise :class:`LogFormatError`."""
    meta = log.meta
    if meta.format != LOG_FORMAT:
        raise _fail("metadata.format", f"expected {LOG_FORMAT!r}, got {meta.format!r}")
    if meta.format_version != LOG_FORMAT_VERSION:
        raise _fail(
            "metadata.format_version",
            f"version {meta.format_version} is not supported (this reader reads {LOG_FORMAT_VERSION})",
        )
    arrays = log.arrays()
    for name, arr in arrays.items():
        if not isinstance(arr, np.ndarray):
            raise _fail(name, f"must be a numpy array, got {type(arr).__name__}")
    _check_layout({name: (arr.dtype, arr.shape) for name, arr in arrays.items()}, meta.patch_size)
    for name, (kind, _, _) in _ARRAY_SPECS.items():
        if kind == _FLOAT and (bad := int(np.count_nonzero(_non_finite(arrays[name])))):
            raise _fail(name, f"contains {bad} NaN or Inf values")
    if np.abs(log.u).max(initial=0.0) > 1.0 + 1e-6:
        raise _fail("u", "controls must be normalised to [-1, 1]")
    if np.abs(log.x[:, _ZERO_STATE_COLUMNS]).max(initial=0.0) > 1e-6:
        raise _fail("x", "columns 0, 1, 2, 5 (x, y, z, yaw) must be zero in the gravity-aligned body frame")
    if len(log.episode):
        changes = log.episode[1:] != log.episode[:-1]
        if len(np.unique(log.episode)) != int(np.count_nonzero(changes)) + 1:
            raise _fail("episode", "rows of each episode must be contiguous")
        same = ~changes
        if np.any(np.diff(log.t)[same] <= 0):
            raise _fail("t", "time must increase within an episode")


def make_log(meta: LogMeta, **arrays: np.ndarray) -> Log:
    """Build a log, casting each array to its stored dtype (after checking its kind)."""
    missing = sorted(set(_ARRAY_SPECS) - set(arrays))
    if missing:
        raise _fail(missing[0], "missing field")
    cast = {}
    for name, (kind, dtype, _) in _ARRAY_SPECS.items():
        arr = np.asarray(arrays[name])
        if kind == _FLOAT and arr.dtype.kind not in "fiu":
            raise _fail(name, f"wrong dtype {arr.dtype}, expected {dtype}")
        cast[name] = arr.astype(dtype, copy=False) if arr.dtype.kind in "fiu" else arr
    return Log(meta=meta, **cast)


@contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """A binary file that becomes ``path`` (its folder made) only when the block succeeds: written to a
    temp file beside it, then renamed, so a reader never sees half a file and a failure leaves none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_log(path: str | os.PathLike[str], log: Log) -> Path:
    """Write atomically (:func:`atomic_output`) so a reader never sees half a log."""
    with atomic_output(path) as fh:
        fh.write(log_bytes(log))
    return Path(path)


def log_bytes(log: Log) -> bytes:
    """The log file's bytes (what an upload sends), members stored (see the module docstring)."""
    meta = np.frombuffer(log.meta.model_dump_json().encode(), dtype=np.uint8)
    buf = io.BytesIO()
    payload: dict[str, Any] = {"metadata": meta, **log.arrays()}
    np.savez(buf, **payload)
    return buf.getvalue()


def max_log_bytes(transitions: int, patch_size: int) -> int:
    """The most bytes :func:`read_log` decompresses for a log of at most ``transitions`` rows of
    ``patch_size`` patches in the stored dtypes: its arrays and the largest metadata it takes."""
    row = sum(_nbytes(dtype, trailing(patch_size)) for _, dtype, trailing in _ARRAY_SPECS.values())
    return transitions * row + MAX_METADATA_BYTES


def read_log(
    source: str | os.PathLike[str] | bytes | IO[bytes],
    *,
    max_uncompressed_bytes: int = DEFAULT_MAX_UNCOMPRESSED,
    mmap: bool = False,
) -> Log:
    """Read and validate a log from a path, bytes or a binary file object. Every member's npy header
    (dtype, shape, rows, and their total bytes against ``max_uncompressed_bytes``) is checked before
    any array but the metadata is decompressed.

    ``mmap`` (a path only): the arrays of stored members, as :func:`write_log` writes them, are
    memory-mapped read-only from the file instead of read into memory, after the same checks, each
    member's CRC-32 included (read in chunks); a deflated member is read as usual. Training streams
    from such logs: the operating system pages in the rows a step reads, and can drop them again.

    Raises:
        LogFormatError: the file is not a valid log; ``.field`` names what is wrong.
    """
    mapped = Path(source) if mmap and isinstance(source, str | os.PathLike) else None
    with _archive(source, in_memory=mapped is None) as zf:
        meta, _ = _declared(zf, max_uncompressed_bytes)
        # zipfile checks a member's CRC-32 once it is read to its end, and _declared made each member
        # exactly its header and the data that declares: corruption is caught without a second pass.
        if mapped is not None:
            arrays = {name: _mapped_array(zf, mapped, name) for name in _ARRAY_SPECS}
        else:
            arrays = {name: _read_array(zf, name) for name in _ARRAY_SPECS}
    return Log(meta=meta, **arrays)


_LOCAL_HEADER = struct.Struct("<4s5H3L2H")  # a zip member's local header, before its name and extra field
_CRC_CHUNK = 16 << 20  # bytes read at a time to check a mapped member's CRC-32


def _mapped_array(zf: zipfile.ZipFile, path: Path, name: str) -> np.ndarray:
    """Member ``name`` of the log at ``path`` memory-mapped read-only (read, when it is deflated)."""
    info = zf.getinfo(f"{name}.npy")
    if info.compress_type != zipfile.ZIP_STORED:
        return _read_array(zf, name)
    with zf.open(info) as member:
        version = np.lib.format.read_magic(member)
        shape, fortran, dtype = _NPY_HEADERS[version](member)
        start = member.tell()
        while member.read(_CRC_CHUNK):  # zipfile raises BadZipFile at the end if the CRC-32 differs
            pass
    with path.open("rb") as fh:
        fh.seek(info.header_offset)
        local = _LOCAL_HEADER.unpack(fh.read(_LOCAL_HEADER.size))
    if local[0] != b"PK\x03\x04":
        raise _fail("file", f"member {name}.npy has no local header where the directory says")
    offset = int(info.header_offset + _LOCAL_HEADER.size + local[-2] + local[-1] + start)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


class RowsOf:
    """The rows of several arrays of one dtype and row shape (e.g. every log's patches) as one (N, ...)
    array without copying them: ``rows[index]`` (an integer array or a slice) gathers just those rows,
    from memory-mapped logs only the pages that hold them."""

    def __init__(self, parts: list[np.ndarray]):
        if not parts:
            raise ValueError("RowsOf needs at least one array")
        shapes, dtypes = {p.shape[1:] for p in parts}, {p.dtype for p in parts}
        if len(shapes) != 1 or len(dtypes) != 1:
            raise ValueError(
                f"arrays disagree on their row shape or dtype: {sorted(map(str, shapes | dtypes))}"
            )
        self._parts = parts
        self._ends = np.cumsum([len(p) for p in parts])
        self.dtype = parts[0].dtype
        self.shape = (int(self._ends[-1]), *parts[0].shape[1:])
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: np.ndarray | slice) -> np.ndarray:
        rows = np.arange(self.shape[0])[index] if isinstance(index, slice) else np.asarray(index).reshape(-1)
        if len(rows) and (rows.min() < -self.shape[0] or rows.max() >= self.shape[0]):
            raise IndexError(f"row index out of range for {self.shape[0]} rows")
        rows = rows % max(self.shape[0], 1)
        part = np.searchsorted(self._ends, rows, side="right")
        local = rows - (self._ends - [len(p) for p in self._parts])[part]
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        for p in np.unique(part):
            chosen = part == p
            out[chosen] = self._parts[p][local[chosen]]
        return out


def declared_transitions(source: IO[bytes]) -> int:
    """The transitions a log file's headers declare, checked as :func:`read_log` checks them, without
    decompressing any array: a log can be refused by its length before it costs its size in memory."""
    with _archive(source) as zf:
        return _declared(zf, DEFAULT_MAX_UNCOMPRESSED)[1]


@contextmanager
def _archive(
    source: str | os.PathLike[str] | bytes | IO[bytes], in_memory: bool = True
) -> Iterator[zipfile.ZipFile]:
    """The log file as a zip archive; whatever makes it unreadable is ``LogFormatError("file", ...)``.
    A path is read into memory whole unless ``in_memory`` is False (then it is read from the file)."""
    with ExitStack() as stack:
        if isinstance(source, bytes | bytearray):
            if not source:
                raise _fail("file", "is empty")
            fh: IO[bytes] = io.BytesIO(source)
        elif isinstance(source, str | os.PathLike):
            p = Path(source)
            if not p.is_file():
                raise _fail("file", f"{p} does not exist")
            if p.stat().st_size == 0:
                raise _fail("file", f"{p} is empty")
            fh = io.BytesIO(p.read_bytes()) if in_memory else stack.enter_context(p.open("rb"))
        else:
            fh = source
            if fh.seek(0, io.SEEK_END) == 0:
                raise _fail("file", "is empty")
        _check_directory(fh)
        fh.seek(0)
        try:
            with zipfile.ZipFile(fh) as zf:
                yield zf
        except LogFormatError:
            raise
        # RuntimeError: an encrypted member; NotImplementedError: a compression zipfile lacks; ValueError:
        # data that ends before its header's shape does.
        except (
            zipfile.BadZipFile,
            zlib.error,
            EOFError,
            OSError,
            RuntimeError,
            NotImplementedError,
            ValueError,
        ) as exc:
            raise _fail("file", f"is not a readable .npz archive (truncated or not a log): {exc}") from exc


def _check_directory(fh: IO[bytes]) -> None:
    """Refuse a zip whose end record declares a central directory over MAX_DIRECTORY_BYTES, or a zip64
    one, before zipfile reads it: zipfile builds an object of about 500 bytes per member it lists, some
    ten times the directory's size. A log's nine members take under 1 kB."""
    end = fh.seek(0, io.SEEK_END)
    fh.seek(max(0, end - _END_RECORD.size - 0xFFFF))  # the record, then a comment of up to 64 KiB
    tail = fh.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or at + _END_RECORD.size > len(tail):
        return  # no end record: zipfile says so
    size = _END_RECORD.unpack_from(tail, at)[5]
    if tail[max(0, at - 20) : at].startswith(b"PK\x06\x07"):  # the zip64 locator, just before it
        raise _fail("file", "is a zip64 archive; a log is not")
    if size > MAX_DIRECTORY_BYTES:
        raise _fail("file", f"lists {size} bytes of members, over the limit of {MAX_DIRECTORY_BYTES}")


def _nbytes(dtype: np.dtype, shape: tuple[int, ...]) -> int:
    return math.prod(shape) * dtype.itemsize


_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def _header(zf: zipfile.ZipFile, name: str) -> tuple[np.dtype, tuple[int, ...]]:
    """The dtype and shape that member ``name``'s npy header declares, read without its data."""
    try:
        info = zf.getinfo(f"{name}.npy")
    except KeyError:
        raise _fail(name, "missing field") from None
    with zf.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version not in _NPY_HEADERS:
                raise ValueError(f"npy format version {version} is not supported")
            shape, _, dtype = _NPY_HEADERS[version](fh)
        except ValueError as exc:
            raise _fail(name, f"has no readable npy header: {exc}") from exc
        held = info.file_size - fh.tell()
    if dtype.hasobject:
        raise _fail("file", "holds data that cannot be read without pickle")
    if (declared := _nbytes(dtype, shape)) != held:
        raise _fail(name, f"declares shape {shape} of {dtype} ({declared} bytes) but holds {held} bytes")
    return dtype, shape


def _declared(zf: zipfile.ZipFile, max_bytes: int) -> tuple[LogMeta, int]:
    """The metadata and rows of the log in ``zf``, every array's header checked against them and the
    bytes they declare against ``max_bytes``; no array but the metadata is decompressed."""
    dtype, shape = _header(zf, "metadata")
    if dtype != np.uint8 or len(shape) != 1:
        raise _fail("metadata", f"must be UTF-8 JSON in a 1-D uint8 array, got {dtype} of shape {shape}")
    if shape[0] > (limit := min(MAX_METADATA_BYTES, max_bytes)):
        raise _fail("metadata", f"is {shape[0]} bytes, over the limit of {limit}")
    meta = _parse_meta(_read_array(zf, "metadata").tobytes())
    headers = {name: _header(zf, name) for name in _ARRAY_SPECS}
    rows = _check_layout(headers, meta.patch_size)
    total = shape[0] + sum(_nbytes(*header) for header in headers.values())
    if total > max_bytes:
        raise _fail("file", f"expands to {total} bytes, over the limit of {max_bytes}")
    if rows == 0:
        raise _fail("x", "the log contains no transitions")
    return meta, rows


def _read_array(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    with zf.open(f"{name}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def _parse_meta(raw: bytes) -> LogMeta:
    try:
        data = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail("metadata", f"is not UTF-8 JSON: {exc}") from exc
    except RecursionError:  # json.loads recurses once per nesting level
        raise _fail("metadata", "nests its JSON too deeply") from None
    if not isinstance(data, dict):
        raise _fail("metadata", "must be a JSON object")
    version = data.get("format_version")
    if version != LOG_FORMAT_VERSION:
        raise _fail(
            "metadata.format_version",
            f"version {version!r} is not supported (this reader reads {LOG_FORMAT_VERSION})",
        )
    try:
        return LogMeta.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        raise _fail(f"metadata.{where}", err["msg"]) from exc


def summarize(log: Log) -> dict[str, Any]:
    """Headline figures of a log (what ``vertiakd log info`` prints)."""
    speed = log.x[:, 7]
    ends: dict[str, int] = {}
    for reason in log.meta.episode_end.values():
        ends[reason] = ends.get(reason, 0) + 1
    return {
        "world_id": log.meta.world_id,
        "vehicle_id": log.meta.vehicle_id,
        "vehicle_config": None if log.meta.vehicle_config is None else log.meta.vehicle_config.label(),
        "transitions": len(log),
        "duration_s": round(log.duration, 2),
        "episodes": len(np.unique(log.episode)),
        "episode_end": ends,
        "patch": f"{log.meta.patch_size}x{log.meta.patch_size} @ {log.meta.patch_resolution:g} m/px",
        "speed_mps": _stats(speed),
        "roll_deg": _stats(np.degrees(log.x[:, 3])),
        "pitch_deg": _stats(np.degrees(log.x[:, 4])),
        "yaw_rate_rps": _stats(log.x[:, 6]),
        "elevation_relative_m": _stats(log.elev_patch.astype(np.float32)),
    }


def _stats(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {}
    return {
        "mean": round(float(a.mean()), 4),
        "std": round(float(a.std()), 4),
        "min": round(float(a.min()), 4),
        "max": round(float(a.max()), 4),
    }
