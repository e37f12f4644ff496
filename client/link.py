"""The vehicle client's link to one vehicle: state and local map in, commands and resets out.

:class:`Link` is what the client (:mod:`client.vehicle_client`) asks of a link; :class:`VehicleLink` is
the Zenoh one, to a vehicle process or a real vehicle, and :class:`sim.inprocess.InProcessLink` steps a
simulated vehicle in the caller's thread (the evaluations):

    with VehicleLink("rover-1", "tcp/127.0.0.1:7447") as link:
        link.wait_for_vehicle(timeout=20)
        while True:
            states = link.states(timeout=0.5)        # every state since the last call, oldest first
            if not states:
                continue                             # stream stopped: nothing to answer
            link.command(u, states[-1].seq)          # answer the newest; the echo gives the latency

Messages, keys and the session configuration are :mod:`vertiakd.wire`'s. Zenoh delivers samples on
its own threads: the callbacks only decode and queue (a payload that does not decode is counted and
dropped, never raised into Zenoh), and the caller's thread does the work. On close every subscriber,
publisher and token is undeclared before the session closes, since a live Python-callback subscriber
can hang the interpreter at exit.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any, Protocol

import numpy as np
import zenoh

from vertiakd.wire import (
    ALIVE_ALL,
    DEFAULT_ENDPOINT,
    CommandMsg,
    LocalMapMsg,
    ResetReply,
    ResetRequest,
    StateMsg,
    alive_key,
    check_vehicle_id,
    cmd_key,
    map_key,
    reset_key,
    session_config,
    state_key,
    vehicle_id_from_key,
)

STALE_S = 0.5  # s of wall time without a state after which the stream counts as stopped
WAIT_S = 20.0  # s to wait for the vehicle (liveliness and a first state), and for a reset's first state
BRAKE = np.zeros(2, dtype=np.float32)  # [steer, speed]: centred, zero throttle (the ESC brakes)
_QUEUED = 1000  # states kept for a caller that falls behind (100 s at 10 Hz); older ones are dropped


class Link(Protocol):
    """One vehicle as the client sees it; every call is on the client's thread.

    ``states`` returns every state since the last call, oldest first, waiting up to ``timeout`` s for
    one (empty: the stream delivered nothing); ``stream_age`` is the wall time (s) since the newest state
    arrived; ``command`` answers a state (its seq, or None) with u (2,) = [steer, speed] in [-1, 1];
    ``reset`` puts the vehicle at (x m, y m, yaw rad), or its own start pose, in a new episode.
    """

    vehicle_id: str
    stale_s: float  # s of wall time without a state after which the stream counts as stopped
    # Whether the vehicle's clock runs while the client computes (a vehicle on Zenoh), so that a slow
    # plan costs control periods, or waits for it (a lockstep simulation).
    realtime: bool

    def wait_for_vehicle(self, timeout: float = 20.0) -> StateMsg: ...

    def states(self, timeout: float) -> list[StateMsg]: ...

    @property
    def local_map(self) -> LocalMapMsg | None: ...

    @property
    def stream_age(self) -> float: ...

    def command(self, u: np.ndarray, state_seq: int | None) -> CommandMsg: ...

    def reset(self, start: tuple[float, float, float] | None = None, timeout: float = 5.0) -> ResetReply: ...


class VehicleNotFound(TimeoutError):
    """The vehicle's liveliness token or first state did not arrive in time."""


class VehicleLink:
    """A Zenoh session bound to one vehicle id (see the module docstring); a :class:`Link`.

    Args:
        vehicle_id: the vehicle's id (:func:`vertiakd.wire.check_vehicle_id`).
        endpoint: locator of the vehicle process (peer to peer) or of a router.
        stale_s: s of wall time without a state after which :attr:`stopped` is True.
    """

    def __init__(self, vehicle_id: str, endpoint: str = DEFAULT_ENDPOINT, *, stale_s: float = STALE_S):
        self.vehicle_id = check_vehicle_id(vehicle_id)
        self.endpoint = endpoint
        self.stale_s = stale_s
        self.realtime = True
        self._config = session_config(endpoint)
        self._cond = threading.Condition()
        self._states: deque[StateMsg] = deque(maxlen=_QUEUED)
        self._map: LocalMapMsg | None = None
        self._last_arrival = -math.inf  # s, time.monotonic() of the newest state
        self._alive = False
        self.sent = 0  # commands published (also the next command's seq)
        self.invalid = 0  # payloads that did not decode
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._entities: list[Any] = []

    # --- life cycle -------------------------------------------------------------------------------

    def open(self) -> VehicleLink:
        if self._session is not None:
            return self
        session = zenoh.open(self._config)
        self._session = session
        try:
            self._publisher = session.declare_publisher(cmd_key(self.vehicle_id), express=True)
            self._entities.append(self._publisher)
            self._entities += [
                session.declare_subscriber(state_key(self.vehicle_id), self._on_state),
                session.declare_subscriber(map_key(self.vehicle_id), self._on_map),
                session.liveliness().declare_subscriber(
                    alive_key(self.vehicle_id), self._on_alive, history=True
                ),
            ]
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Undeclare everything, then close the session; safe to call twice."""
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities, self._publisher = [], None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> VehicleLink:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- Zenoh callbacks (Zenoh's threads) ---------------------------------------------------------

    def _on_state(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic()
        try:
            msg = StateMsg.decode(sample.payload.to_bytes())
        except ValueError:
            self._refused()
            return
        with self._cond:
            self._states.append(msg)
            self._last_arrival = arrival
            self._cond.notify_all()

    def _on_map(self, sample: zenoh.Sample) -> None:
        try:
            msg = LocalMapMsg.decode(sample.payload.to_bytes())
        except ValueError:
            self._refused()
            return
        with self._cond:
            self._map = msg

    def _refused(self) -> None:
        with self._cond:
            self.invalid += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self._alive = sample.kind == zenoh.SampleKind.PUT
            self._cond.notify_all()

    # --- the caller's side ---------------------------------------------------------------------------

    def _require(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the link is closed: use it as a context manager or call open()")
        return self._session

    def wait_for_vehicle(self, timeout: float = 20.0) -> StateMsg:
        """Block until the vehicle's liveliness token and a first state arrive; return that state.

        Raises:
            VehicleNotFound: not within ``timeout`` s; the message lists the vehicles that are alive.
        """
        self._require()
        deadline = time.monotonic() + timeout
        with self._cond:
            while not (self._alive and self._states):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            if self._alive and self._states:
                return self._states[-1]
            seen = "its liveliness token" if self._alive else "neither its liveliness token nor a state"
        others = ", ".join(self.alive_vehicles()) or "none"
        raise VehicleNotFound(
            f"vehicle {self.vehicle_id!r} not found via {self.endpoint} within {timeout:g} s (got {seen}); "
            f"vehicles alive there: {others}"
        )

    def alive_vehicles(self, timeout: float = 1.0) -> list[str]:
        """Ids of every vehicle whose liveliness token this session can see."""
        replies = self._require().liveliness().get(ALIVE_ALL, timeout=timeout)
        return sorted({vehicle_id_from_key(str(r.ok.key_expr)) for r in replies if r.ok is not None})

    def states(self, timeout: float) -> list[StateMsg]:
        """Every state received since the last call, oldest first; waits up to ``timeout`` s for one.

        An empty list means the stream delivered nothing in that time.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._states:
                left = deadline - time.monotonic()
                if left <= 0:
                    return []
                self._cond.wait(left)
            out = list(self._states)
            self._states.clear()
            return out

    @property
    def local_map(self) -> LocalMapMsg | None:
        """The newest local map (None before the first)."""
        with self._cond:
            return self._map

    @property
    def stream_age(self) -> float:
        """s of wall time since the newest state arrived (inf before the first)."""
        with self._cond:
            return time.monotonic() - self._last_arrival

    @property
    def stopped(self) -> bool:
        """Whether no state arrived for more than ``stale_s``."""
        return self.stream_age > self.stale_s

    @property
    def alive(self) -> bool:
        """Whether the vehicle's liveliness token is present."""
        with self._cond:
            return self._alive

    def command(self, u: np.ndarray, state_seq: int | None) -> CommandMsg:
        """Publish ``u`` (2,) = [steer, speed] in [-1, 1] answering state ``state_seq``; returns it."""
        if self._publisher is None:
            raise RuntimeError("the link is closed: use it as a context manager or call open()")
        msg = CommandMsg(self.sent, time.time(), state_seq, np.asarray(u, dtype=np.float32))
        self._publisher.put(msg.encode())
        self.sent += 1
        return msg

    def reset(self, start: tuple[float, float, float] | None = None, timeout: float = 5.0) -> ResetReply:
        """Ask the vehicle to reset to ``start`` (x m, y m, yaw rad; None: its own start pose).

        Raises:
            TimeoutError: no reply within ``timeout`` s.
        """
        request = ResetRequest(start=start)
        replies = self._require().get(reset_key(self.vehicle_id), payload=request.encode(), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return ResetReply.decode(reply.ok.payload.to_bytes())
        raise TimeoutError(f"vehicle {self.vehicle_id!r} did not answer the reset within {timeout:g} s")
