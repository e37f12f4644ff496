"""The Zenoh contract: message round trips, refusal of bad payloads (naming the field), key expressions."""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
import pytest
import torch

from vertiakd.wire import (
    ALIVE_ALL,
    WIRE_VERSION,
    CommandMsg,
    LocalMapMsg,
    ResetReply,
    ResetRequest,
    StateMsg,
    WireError,
    alive_key,
    check_vehicle_id,
    cmd_key,
    map_key,
    reset_key,
    session_config,
    state_key,
    vehicle_id_from_key,
)

PREFIX = struct.Struct("<3sBBI")


def make_state(**overrides: Any) -> StateMsg:
    fields: dict[str, Any] = dict(
        vehicle_id="car-1",
        seq=42,
        t=4.2,
        stamp=1_700_000_000.123456,
        episode=2,
        rolled_over=False,
        braking=True,
        command_latency=0.0031,
        pose=np.array([1.5, -2.0, 0.1, 0.05, -0.1, 3.0]),
        x=np.array([0, 0, 0, 0.05, -0.1, 0, 0.7, 2.5]),
        u=np.array([0.25, -0.5]),
    )
    return StateMsg(**{**fields, **overrides})


def make_map(h: int = 5, w: int = 7) -> LocalMapMsg:
    rng = np.random.default_rng(0)
    return LocalMapMsg(
        vehicle_id="car-1",
        seq=42,
        t=4.2,
        origin=(-3.2, 1.6),
        resolution=0.1,
        elevation=rng.normal(size=(h, w)).astype(np.float32),
        rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
    )


def split(payload: bytes) -> tuple[int, int, dict[str, Any], bytes]:
    _, version, kind, n = PREFIX.unpack_from(payload)
    return version, kind, json.loads(payload[PREFIX.size : PREFIX.size + n]), payload[PREFIX.size + n :]


def join(version: int, kind: int, header: dict[str, Any] | str, body: bytes) -> bytes:
    text = (header if isinstance(header, str) else json.dumps(header)).encode()
    return PREFIX.pack(b"VKD", version, kind, len(text)) + text + body


def with_header(payload: bytes, **changes: Any) -> bytes:
    version, kind, header, body = split(payload)
    header.update(changes)
    return join(version, kind, {k: v for k, v in header.items() if v is not _DROP}, body)


_DROP = object()


# --- Round trips ---------------------------------------------------------------------------------


def test_state_round_trip_keeps_every_field_and_dtype() -> None:
    msg = make_state()
    back = StateMsg.decode(msg.encode())
    for name in StateMsg.SCALARS:
        assert getattr(back, name) == getattr(msg, name), name
    for name in StateMsg.ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(msg, name))
    assert back.pose.dtype == np.float64 and back.x.dtype == np.float32 and back.u.dtype == np.float32
    assert back.stamp == 1_700_000_000.123456  # full double precision for latency measurement
    assert StateMsg.decode(make_state(command_latency=None).encode()).command_latency is None


def test_command_round_trip_with_and_without_echo() -> None:
    msg = CommandMsg(seq=7, stamp=123.5, state_seq=41, u=np.array([-1.0, 1.0]))
    back = CommandMsg.decode(msg.encode())
    assert (back.seq, back.stamp, back.state_seq) == (7, 123.5, 41)
    np.testing.assert_array_equal(back.u, [-1.0, 1.0])
    assert CommandMsg.decode(CommandMsg(0, 1.0, None, np.zeros(2)).encode()).state_seq is None


def test_local_map_round_trip_and_grid_map_axes() -> None:
    msg = make_map()
    back = LocalMapMsg.decode(msg.encode())
    assert back.origin == (-3.2, 1.6) and back.resolution == 0.1
    np.testing.assert_array_equal(back.elevation, msg.elevation)
    np.testing.assert_array_equal(back.rgb, msg.rgb)
    grid = back.grid_map()
    assert grid.shape == (5, 7)
    # GridMap convention: row i follows +y, column j follows +x.
    i, j = 3, 4
    x, y = -3.2 + j * 0.1, 1.6 + i * 0.1
    values = grid.sample(torch.tensor([x]), torch.tensor([y]))[0]
    np.testing.assert_allclose(values[0].item(), msg.elevation[i, j], atol=1e-5)
    np.testing.assert_allclose(values[1:].numpy(), msg.rgb[i, j], atol=1e-3)


def test_reset_request_and_reply_round_trip() -> None:
    assert ResetRequest.decode(ResetRequest().encode()).start is None
    assert ResetRequest.decode(ResetRequest(start=(1, 2.5, -0.5)).encode()).start == (1.0, 2.5, -0.5)
    reply = ResetReply(
        vehicle_id="v", ok=False, reason="start (99, 0) is off the map", episode=3, pose=np.ones(6)
    )
    back = ResetReply.decode(reply.encode())
    assert (back.ok, back.reason, back.episode) == (False, "start (99, 0) is off the map", 3)
    np.testing.assert_array_equal(back.pose, np.ones(6))


def test_state_payload_is_compact() -> None:
    assert len(make_state().encode()) < 400  # bytes; JSON header plus 80 bytes of arrays
    assert len(make_map(128, 128).encode()) < 128 * 128 * 7 + 400


# --- Refusals ------------------------------------------------------------------------------------


def refuse(cls: Any, payload: bytes, field: str, *words: str) -> None:
    with pytest.raises(WireError) as info:
        cls.decode(payload)
    assert info.value.field == field, str(info.value)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_refuses_framing_errors() -> None:
    good = make_state().encode()
    refuse(StateMsg, b"", "StateMsg", "shorter")
    refuse(StateMsg, good[:5], "StateMsg", "shorter")
    refuse(StateMsg, b"XYZ" + good[3:], "StateMsg.magic")
    refuse(StateMsg, good[:3] + bytes([WIRE_VERSION + 1]) + good[4:], "StateMsg.version", "version 2")
    refuse(CommandMsg, good, "CommandMsg.kind", "StateMsg")
    refuse(StateMsg, good[:20], "StateMsg.header", "truncated")
    refuse(StateMsg, good[:-3], "StateMsg.u", "truncated")
    refuse(StateMsg, good + b"\0", "StateMsg", "unexpected bytes")
    _, kind, _, body = split(good)
    refuse(StateMsg, join(WIRE_VERSION, kind, "{not json", body), "StateMsg.header", "JSON")
    refuse(StateMsg, join(WIRE_VERSION, kind, "[1, 2]", body), "StateMsg.header", "object")


def test_refuses_bad_header_fields_naming_them() -> None:
    good = make_state().encode()
    refuse(StateMsg, with_header(good, seq=_DROP), "StateMsg.seq", "missing")
    refuse(StateMsg, with_header(good, colour="red"), "StateMsg.colour", "unknown")
    refuse(StateMsg, with_header(good, seq="42"), "StateMsg.seq", "integer")
    refuse(StateMsg, with_header(good, seq=-1), "StateMsg.seq", ">= 0")
    refuse(StateMsg, with_header(good, braking=1), "StateMsg.braking", "boolean")
    refuse(StateMsg, with_header(good, t=float("nan")), "StateMsg.t", "finite")
    refuse(StateMsg, with_header(good, stamp=float("inf")), "StateMsg.stamp", "finite")
    refuse(StateMsg, with_header(good, vehicle_id="a/b"), "StateMsg.vehicle_id", "invalid")
    refuse(StateMsg, with_header(good, _shapes={"pose": [6]}), "StateMsg._shapes")
    refuse(LocalMapMsg, with_header(make_map().encode(), resolution=0), "LocalMapMsg.resolution", "positive")
    refuse(LocalMapMsg, with_header(make_map().encode(), origin=[1.0]), "LocalMapMsg.origin", "2 numbers")
    refuse(ResetRequest, with_header(ResetRequest().encode(), start=[0, 0]), "ResetRequest.start")


def test_refuses_bad_arrays_naming_them() -> None:
    good = make_state().encode()
    version, kind, header, body = split(good)
    nan_pose = np.frombuffer(body[:48], "<f8").copy()
    nan_pose[3] = np.nan
    refuse(StateMsg, join(version, kind, header, nan_pose.tobytes() + body[48:]), "StateMsg.pose", "NaN")
    shapes = {**header["_shapes"], "x": [7]}
    refuse(StateMsg, join(version, kind, {**header, "_shapes": shapes}, body[:-4]), "StateMsg.x", "(8,)")
    shapes = {**header["_shapes"], "x": [2, -4]}
    refuse(StateMsg, join(version, kind, {**header, "_shapes": shapes}, body), "StateMsg.x", "shape")
    # A huge declared shape must be refused as truncated, never allocated.
    shapes = {**header["_shapes"], "x": [10**12]}
    refuse(StateMsg, join(version, kind, {**header, "_shapes": shapes}, body), "StateMsg.x", "truncated")
    big_u = CommandMsg(0, 1.0, None, np.zeros(2)).encode()[:-8] + np.array([0.0, 1.5], "<f4").tobytes()
    refuse(CommandMsg, big_u, "CommandMsg.u", "[-1, 1]")
    m_version, m_kind, m_header, m_body = split(make_map(5, 7).encode())
    shapes = {"elevation": [5, 7], "rgb": [7, 5, 3]}
    refuse(
        LocalMapMsg, join(m_version, m_kind, {**m_header, "_shapes": shapes}, m_body), "LocalMapMsg.rgb", "H"
    )


def test_construction_runs_the_same_checks() -> None:
    with pytest.raises(WireError, match=r"StateMsg\.x: .*\(8,\)"):
        make_state(x=np.zeros(6))
    with pytest.raises(WireError, match=r"StateMsg\.pose: contains NaN"):
        make_state(pose=np.array([0, 0, 0, 0, 0, np.nan]))
    with pytest.raises(WireError, match=r"CommandMsg\.u: controls are normalised"):
        CommandMsg(0, 1.0, None, np.array([0.0, -1.01]))
    with pytest.raises(WireError, match=r"LocalMapMsg\.rgb: must be uint8"):
        LocalMapMsg("v", 0, 0.0, (0, 0), 0.1, np.zeros((2, 2)), np.zeros((2, 2, 3)))
    with pytest.raises(WireError, match=r"StateMsg\.command_latency: must be finite"):
        make_state(command_latency=float("nan"))


# --- Key expressions and session -----------------------------------------------------------------


def test_keys_are_per_vehicle_and_parse_back() -> None:
    keys = [f("rover_7.b-2") for f in (state_key, map_key, cmd_key, reset_key, alive_key)]
    assert keys[0] == "vertiakd/@v1/vehicle/rover_7.b-2/state"
    assert len(set(keys)) == 5
    assert all(vehicle_id_from_key(k) == "rover_7.b-2" for k in keys)
    with pytest.raises(ValueError, match="not a"):
        vehicle_id_from_key("vertiakd/@v2/vehicle/x/state")
    with pytest.raises(ValueError, match="not a"):
        vehicle_id_from_key("vertiakd/@v1/vehicle/x/steer")


@pytest.mark.parametrize("bad", ["", "..", ".hidden", "a/b", "a*", "a b", "car@1", "x" * 65, "é"])
def test_bad_vehicle_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="vehicle id"):
        check_vehicle_id(bad)
    with pytest.raises(ValueError, match="vehicle id"):
        state_key(bad)


def test_keys_are_valid_zenoh_key_expressions_under_a_verbatim_version() -> None:
    zenoh = pytest.importorskip("zenoh")
    assert zenoh.KeyExpr(ALIVE_ALL).intersects(zenoh.KeyExpr(alive_key("a")))
    assert not zenoh.KeyExpr(ALIVE_ALL).intersects(zenoh.KeyExpr(state_key("a")))
    # "@v1" is a verbatim chunk: a generic wildcard does not reach into another wire version.
    assert not zenoh.KeyExpr("vertiakd/**").intersects(zenoh.KeyExpr(state_key("a")))


def test_session_config_is_a_peer_without_multicast() -> None:
    pytest.importorskip("zenoh")
    default = session_config()
    assert json.loads(default.get_json("mode")) == "peer"
    assert json.loads(default.get_json("scouting/multicast/enabled")) is False
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(default.get_json("connect/endpoints")) == []
    routed = session_config("tcp/10.0.0.5:7447", listen="tcp/127.0.0.1:7450")
    assert json.loads(routed.get_json("connect/endpoints")) == ["tcp/10.0.0.5:7447"]
    assert json.loads(routed.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7450"]
    with pytest.raises(ValueError, match="endpoint '127.0.0.1:7447'"):
        session_config("127.0.0.1:7447")
