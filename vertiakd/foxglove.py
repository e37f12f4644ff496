"""Logs out as MCAP in Foxglove's well-known schemas, so that a recorded run opens in Foxglove as it is.

Every message is JSON (``message_encoding="json"``) under a JSON Schema named as Foxglove expects
(``foxglove.PoseInFrame`` ...), which is what its panels recognise. Topics:

====================  ========================  ===============================================
topic                 schema                    what
====================  ========================  ===============================================
``/vehicle/pose``     ``foxglove.PoseInFrame``  world pose at each transition (frame ``world``)
``/tf``               ``foxglove.FrameTransform`` ``world`` -> ``base_link``, the same pose
``/vehicle/command``  ``vertiakd.Command``      u_t: steer, speed in [-1, 1]
``/vehicle/state``    ``vertiakd.State``        x_t and x_{t+1} by name (:mod:`vertiakd.logs`)
``/terrain/elevation`` ``foxglove.RawImage``    the elevation patch, ``32FC1`` m (frame ``base_link``)
``/terrain/semantic`` ``foxglove.RawImage``     the RGB semantic patch, ``rgb8``
``/path/executed``    ``foxglove.PosesInFrame`` every pose of the log, once at its start
``/path/reference``   ``foxglove.PosesInFrame`` a drive's reference path, once (drive logs)
``/mppi/planned``     ``foxglove.PosesInFrame`` each plan's MPPI-weighted mean rollout (drive logs)
====================  ========================  ===============================================

Image rows are the patch's rows (forward, :mod:`vertiakd.patches`), columns its columns (left). Times:
row ``i`` of episode ``e`` is at ``t_i`` plus the durations of the episodes before ``e``, so episodes
follow one another on one timeline (nanoseconds, from 0).

A drive's extras (:class:`DrivePlan`, ``plan.npz`` beside its ``run.npz``) come from ``vertiakd drive``.
"""

from __future__ import annotations

import base64
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vertiakd.frames import rpy_to_quat
from vertiakd.logs import Log, atomic_output

WORLD_FRAME, BODY_FRAME = "world", "base_link"
PLAN_FILE = "plan.npz"  # a drive's DrivePlan, beside its run.npz
MAX_PLAN_BYTES = 256 << 20  # a plan file's arrays; a 10-minute run at T=20 holds ~2 MB
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "yaw_rate", "speed")
NEXT_NAMES = ("dx", "dy", "dz", "roll_next", "pitch_next", "dyaw")

_NUMBER = {"type": "number"}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VECTOR = {"type": "object", "properties": {k: _NUMBER for k in "xyz"}}
_QUATERNION = {"type": "object", "properties": {k: _NUMBER for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VECTOR, "orientation": _QUATERNION}}
_STRING, _INTEGER = {"type": "string"}, {"type": "integer"}


def _schema(title: str, **properties: Any) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _schema("foxglove.PoseInFrame", timestamp=_TIME, frame_id=_STRING, pose=_POSE),
    "foxglove.PosesInFrame": _schema(
        "foxglove.PosesInFrame", timestamp=_TIME, frame_id=_STRING, poses={"type": "array", "items": _POSE}
    ),
    "foxglove.FrameTransform": _schema(
        "foxglove.FrameTransform",
        timestamp=_TIME,
        parent_frame_id=_STRING,
        child_frame_id=_STRING,
        translation=_VECTOR,
        rotation=_QUATERNION,
    ),
    "foxglove.RawImage": _schema(
        "foxglove.RawImage",
        timestamp=_TIME,
        frame_id=_STRING,
        width=_INTEGER,
        height=_INTEGER,
        encoding=_STRING,
        step=_INTEGER,
        data={"type": "string", "contentEncoding": "base64"},
    ),
    "vertiakd.Command": _schema("vertiakd.Command", timestamp=_TIME, steer=_NUMBER, speed=_NUMBER),
    "vertiakd.State": _schema(
        "vertiakd.State",
        timestamp=_TIME,
        episode=_INTEGER,
        **{k: _NUMBER for k in (*STATE_NAMES, *NEXT_NAMES)},
    ),
}
TOPICS = {
    "/vehicle/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/vehicle/command": "vertiakd.Command",
    "/vehicle/state": "vertiakd.State",
    "/terrain/elevation": "foxglove.RawImage",
    "/terrain/semantic": "foxglove.RawImage",
    "/path/executed": "foxglove.PosesInFrame",
    "/path/reference": "foxglove.PosesInFrame",
    "/mppi/planned": "foxglove.PosesInFrame",
}


class PlanFormatError(ValueError):
    """A drive plan file that is not one; the message names the field at fault."""


@dataclass(frozen=True)
class DrivePlan:
    """What a drive adds to its log: the reference path and MPPI's plans.

    ``reference`` (W, 2) m, the path's waypoints in the world frame; ``planned_t`` (P,) s, vehicle time
    of the state each plan started from; ``planned_xy`` (P, T, 2) m, the world (x, y) of the plan's
    MPPI-weighted mean rollout after each of its T steps.
    """

    reference: np.ndarray
    planned_t: np.ndarray
    planned_xy: np.ndarray

    def __post_init__(self) -> None:
        shapes = (self.reference.shape, self.planned_t.shape, self.planned_xy.shape)
        r, t, xy = (np.asarray(a) for a in (self.reference, self.planned_t, self.planned_xy))
        if r.ndim != 2 or r.shape[1] != 2 or len(r) < 2:
            raise PlanFormatError(f"reference: must be (W >= 2, 2) waypoints, got {shapes[0]}")
        if t.ndim != 1 or xy.ndim != 3 or xy.shape[0] != len(t) or xy.shape[2] != 2:
            raise PlanFormatError(
                f"planned_t (P,) and planned_xy (P, T, 2) disagree: {shapes[1]}, {shapes[2]}"
            )
        for name, a in (("reference", r), ("planned_t", t), ("planned_xy", xy)):
            if not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
                raise PlanFormatError(f"{name}: must be finite floats, got {a.dtype}")

    def save(self, path: str | os.PathLike[str]) -> Path:
        with atomic_output(path) as fh:
            np.savez(fh, reference=self.reference, planned_t=self.planned_t, planned_xy=self.planned_xy)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DrivePlan:
        """Read ``path``, refusing pickles, missing fields and more than :data:`MAX_PLAN_BYTES`."""
        try:
            with np.load(Path(path), allow_pickle=False) as npz:
                missing = {"reference", "planned_t", "planned_xy"} - set(npz.files)
                if missing:
                    raise PlanFormatError(f"{path}: not a drive plan, missing {sorted(missing)}")
                declared = sum(
                    npz.zip.getinfo(f"{k}.npy").file_size for k in ("reference", "planned_t", "planned_xy")
                )
                if declared > MAX_PLAN_BYTES:
                    raise PlanFormatError(f"{path}: {declared} bytes of arrays, more than {MAX_PLAN_BYTES}")
                return cls(npz["reference"], npz["planned_t"], npz["planned_xy"])
        except (OSError, ValueError, KeyError) as exc:
            if isinstance(exc, PlanFormatError):
                raise
            raise PlanFormatError(f"{path}: not a drive plan file: {exc}") from exc


def timeline_s(log: Log) -> np.ndarray:
    """(N,) s of each row on one timeline: episodes follow one another (module docstring)."""
    t = np.asarray(log.t, dtype=np.float64)
    out = np.empty_like(t)
    offset = 0.0
    for rows in log.episode_slices():
        out[rows] = offset + t[rows] - t[rows.start]
        offset = out[rows.stop - 1] + log.meta.dt
    return out


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(p: np.ndarray) -> dict[str, Any]:
    w, x, y, z = (float(v) for v in rpy_to_quat(np.asarray(p[3:6], dtype=np.float64)))
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": x, "y": y, "z": z, "w": w},
    }


def _planar_pose(x: float, y: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _image(ns: int, pixels: np.ndarray, encoding: str) -> dict[str, Any]:
    height, width = pixels.shape[:2]
    data = np.ascontiguousarray(pixels)
    return {
        "timestamp": _stamp(ns),
        "frame_id": BODY_FRAME,
        "width": width,
        "height": height,
        "encoding": encoding,
        "step": data.nbytes // height,
        "data": base64.b64encode(data.tobytes()).decode("ascii"),
    }


def messages(log: Log, plan: DrivePlan | None = None) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log time ns, message) of the export, in time order."""
    times = np.round(timeline_s(log) * 1e9).astype(np.int64)
    start = int(times[0])
    yield (
        "/path/executed",
        start,
        {
            "timestamp": _stamp(start),
            "frame_id": WORLD_FRAME,
            "poses": [_pose(p) for p in log.pose],
        },
    )
    if plan is not None:
        yield (
            "/path/reference",
            start,
            {
                "timestamp": _stamp(start),
                "frame_id": WORLD_FRAME,
                "poses": [_planar_pose(float(x), float(y)) for x, y in plan.reference],
            },
        )
    plans = _plans_by_row(log, plan) if plan is not None else {}
    for i, ns in enumerate(times.tolist()):
        stamp, placed = _stamp(ns), _pose(log.pose[i])
        yield "/vehicle/pose", ns, {"timestamp": stamp, "frame_id": WORLD_FRAME, "pose": placed}
        yield (
            "/tf",
            ns,
            {
                "timestamp": stamp,
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": BODY_FRAME,
                "translation": placed["position"],
                "rotation": placed["orientation"],
            },
        )
        yield (
            "/vehicle/command",
            ns,
            {"timestamp": stamp, "steer": float(log.u[i, 0]), "speed": float(log.u[i, 1])},
        )
        state = dict(zip(STATE_NAMES, map(float, log.x[i]), strict=True))
        state |= dict(zip(NEXT_NAMES, map(float, log.x_next[i]), strict=True))
        yield "/vehicle/state", ns, {"timestamp": stamp, "episode": int(log.episode[i]), **state}
        yield "/terrain/elevation", ns, _image(ns, log.elev_patch[i].astype("<f4"), "32FC1")
        yield "/terrain/semantic", ns, _image(ns, log.rgb_patch[i], "rgb8")
        for xy in plans.get(i, []):
            yield (
                "/mppi/planned",
                ns,
                {
                    "timestamp": stamp,
                    "frame_id": WORLD_FRAME,
                    "poses": [_planar_pose(float(x), float(y)) for x, y in xy],
                },
            )


def _plans_by_row(log: Log, plan: DrivePlan) -> dict[int, list[np.ndarray]]:
    """Each plan at the row of its start state: the nearest vehicle time in the log's last episode (a
    drive plans on the episode it runs); plans outside the log's times are left out."""
    rows = list(log.episode_slices())[-1]
    t = np.asarray(log.t[rows], dtype=np.float64)
    out: dict[int, list[np.ndarray]] = {}
    for when, xy in zip(plan.planned_t, plan.planned_xy, strict=True):
        if not t[0] - log.meta.dt <= when <= t[-1] + log.meta.dt:
            continue
        out.setdefault(rows.start + int(np.abs(t - when).argmin()), []).append(xy)
    return out


@dataclass(frozen=True)
class Exported:
    path: Path
    messages: dict[str, int]  # per topic
    duration_s: float


def export_mcap(log: Log, out: str | os.PathLike[str], plan: DrivePlan | None = None) -> Exported:
    """Write ``log`` (and a drive's ``plan``) to ``out`` as MCAP (module docstring); the file appears
    whole or not at all (:func:`vertiakd.logs.atomic_output`)."""
    from mcap.writer import CompressionType, Writer

    counts = dict.fromkeys(TOPICS, 0)
    with atomic_output(out) as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="", library="vertiakd")
        schema_ids: dict[str, int] = {}
        channels: dict[str, int] = {}  # registered at their first message: no empty channels
        last = 0
        for topic, ns, message in messages(log, plan):
            if topic not in channels:
                name = TOPICS[topic]
                if name not in schema_ids:
                    schema_ids[name] = writer.register_schema(
                        name, "jsonschema", json.dumps(SCHEMAS[name]).encode()
                    )
                channels[topic] = writer.register_channel(topic, "json", schema_ids[name])
            writer.add_message(
                channels[topic],
                log_time=ns,
                publish_time=ns,
                data=json.dumps(message).encode(),
                sequence=counts[topic],
            )
            counts[topic] += 1
            last = max(last, ns)
        writer.finish()
    return Exported(Path(out), {k: v for k, v in counts.items() if v}, math.floor(last / 1e6) / 1e3)
