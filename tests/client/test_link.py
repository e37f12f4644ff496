"""The client's Zenoh link against a scripted vehicle peer on loopback (no simulator): finding the vehicle,
every state in order, a stopped and resumed stream, commands echoing the state seq, resets, refused
payloads and a clean close."""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from client.link import VehicleLink, VehicleNotFound
from vertiakd.experiments.processes import free_port
from vertiakd.wire import (
    CommandMsg,
    LocalMapMsg,
    ResetReply,
    ResetRequest,
    StateMsg,
    alive_key,
    cmd_key,
    map_key,
    reset_key,
    session_config,
    state_key,
)

zenoh = pytest.importorskip("zenoh")

VEHICLE = "link-test-1"


class FakeVehicle:
    """A Zenoh peer playing the vehicle process: a token, states and maps on demand, commands recorded,
    resets answered."""

    def __init__(self, session: Any, vehicle_id: str = VEHICLE):
        self.vehicle_id = vehicle_id
        self.commands: queue.Queue[CommandMsg] = queue.Queue()
        self.resets: list[ResetRequest] = []
        self.seq = 0
        self.state_pub = session.declare_publisher(state_key(vehicle_id))
        self.map_pub = session.declare_publisher(map_key(vehicle_id))
        self.entities = [
            self.state_pub,
            self.map_pub,
            session.declare_subscriber(
                cmd_key(vehicle_id), lambda s: self.commands.put(CommandMsg.decode(s.payload.to_bytes()))
            ),
            session.declare_queryable(reset_key(vehicle_id), self.on_reset),
            session.liveliness().declare_token(alive_key(vehicle_id)),
        ]

    def on_reset(self, query: Any) -> None:
        request = ResetRequest.decode(query.payload.to_bytes())
        self.resets.append(request)
        x, y, yaw = request.start or (0.0, 0.0, 0.0)
        pose = np.array([x, y, 0.0, 0.0, 0.0, yaw])
        query.reply(query.key_expr, ResetReply(self.vehicle_id, True, "", len(self.resets), pose).encode())

    def publish(self, n: int = 1) -> list[int]:
        seqs = []
        for _ in range(n):
            self.seq += 1
            msg = StateMsg(
                self.vehicle_id, self.seq, self.seq * 0.1, time.time(), 0, False, False, None,
                np.zeros(6), np.zeros(8, np.float32), np.zeros(2, np.float32),
            )  # fmt: skip
            self.state_pub.put(msg.encode())
            seqs.append(self.seq)
        return seqs

    def publish_map(self) -> None:
        elevation = np.arange(16, dtype=np.float32).reshape(4, 4)
        rgb = np.full((4, 4, 3), 7, np.uint8)
        self.map_pub.put(
            LocalMapMsg(self.vehicle_id, self.seq, 0.0, (1.0, 2.0), 0.1, elevation, rgb).encode()
        )

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.undeclare()


@pytest.fixture
def vehicle() -> Iterator[tuple[FakeVehicle, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=endpoint)) as session:
        fake = FakeVehicle(session)
        try:
            yield fake, endpoint
        finally:
            fake.close()


def until(condition: Any, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


def read(link: VehicleLink, n: int) -> list[int]:
    """Seqs of the next ``n`` states the link hands out, over as many calls as it takes."""
    seqs: list[int] = []
    until(lambda: (seqs.extend(s.seq for s in link.states(timeout=0.05)), len(seqs) >= n)[1])
    return seqs


def test_finds_the_vehicle_and_reads_every_state_in_order(vehicle: tuple[FakeVehicle, str]) -> None:
    fake, endpoint = vehicle
    with VehicleLink(VEHICLE, endpoint) as link:
        fake.publish()
        until(lambda: link.alive)
        first = None
        deadline = time.monotonic() + 10
        while first is None:  # the subscription may not have reached the vehicle for its first states
            try:
                first = link.wait_for_vehicle(timeout=0.2)
            except VehicleNotFound:
                assert time.monotonic() < deadline
                fake.publish()
        assert first.vehicle_id == VEHICLE
        link.states(timeout=0)
        sent = fake.publish(5)
        assert read(link, 5) == sent
        assert link.states(timeout=0.05) == []
        fake.publish_map()
        until(lambda: link.local_map is not None)
        assert link.local_map is not None and link.local_map.origin == (1.0, 2.0)


@pytest.mark.slow
def test_a_missing_vehicle_is_named_with_those_alive(vehicle: tuple[FakeVehicle, str]) -> None:
    _, endpoint = vehicle
    with VehicleLink("nobody-here", endpoint) as link:
        with pytest.raises(VehicleNotFound, match=rf"'nobody-here' not found .*alive there: {VEHICLE}"):
            link.wait_for_vehicle(timeout=1.0)


@pytest.mark.slow
def test_a_stopped_stream_is_detected_and_resumes(vehicle: tuple[FakeVehicle, str]) -> None:
    fake, endpoint = vehicle
    with VehicleLink(VEHICLE, endpoint, stale_s=0.2) as link:
        assert link.stopped, "no state yet"
        until(lambda: (fake.publish(), link.stream_age < 0.05)[1])
        assert not link.stopped
        time.sleep(0.1)  # states still in flight from the loop above arrive, then are drained
        link.states(timeout=0)
        time.sleep(0.3)
        assert link.stopped and link.states(timeout=0.1) == []
        sent = fake.publish(2)
        assert read(link, 2) == sent and not link.stopped


def test_commands_echo_the_state_and_resets_are_answered(vehicle: tuple[FakeVehicle, str]) -> None:
    fake, endpoint = vehicle
    with VehicleLink(VEHICLE, endpoint) as link:
        until(lambda: link.alive)
        got = None
        deadline = time.monotonic() + 10
        while got is None:  # until the vehicle's subscriber has matched the link's publisher
            link.command(np.array([0.5, -0.25]), state_seq=41)
            try:
                got = fake.commands.get(timeout=0.1)
            except queue.Empty:
                assert time.monotonic() < deadline
        assert got.state_seq == 41 and np.allclose(got.u, [0.5, -0.25])
        later = link.command(np.array([0.0, 1.0]), state_seq=None)
        assert fake.commands.get(timeout=2).seq == later.seq > got.seq
        with pytest.raises(ValueError, match="normalised"):
            link.command(np.array([2.0, 0.0]), state_seq=1)
        reply = link.reset((1.0, -2.0, 0.5))
        assert reply.ok and reply.episode == 1 and np.allclose(reply.pose[[0, 1, 5]], [1.0, -2.0, 0.5])
        assert fake.resets[-1].start == (1.0, -2.0, 0.5)


def test_refused_payloads_are_counted_and_close_is_clean(vehicle: tuple[FakeVehicle, str]) -> None:
    fake, endpoint = vehicle
    link = VehicleLink(VEHICLE, endpoint).open()
    until(lambda: link.alive)
    until(lambda: (fake.state_pub.put(b"not a message"), link.invalid > 0)[1])
    assert link.states(timeout=0) == []
    link.close()
    link.close()
    with pytest.raises(RuntimeError, match="closed"):
        link.command(np.zeros(2), None)
    with pytest.raises(RuntimeError, match="closed"):
        link.reset()


def test_a_reset_without_a_vehicle_times_out() -> None:
    with VehicleLink(VEHICLE, f"tcp/127.0.0.1:{free_port()}") as link:
        with pytest.raises(TimeoutError, match="did not answer the reset"):
            link.reset(timeout=0.3)
