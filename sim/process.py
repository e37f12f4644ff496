"""The simulated vehicle process: one :class:`sim.env.VehicleSim` driven over Zenoh in soft real time.

Every step (DT = 0.1 s simulated, DT / rate of wall time) the process

1. serves pending reset queries (polled here, between steps, so a reset never races a step);
2. applies the newest :class:`~vertiakd.wire.CommandMsg`, or brakes (``u = [0, 0]``: steering centred,
   zero throttle, at which the ESC brakes the wheels) while none has arrived for
   ``WATCHDOG_S`` of process time (wall seconds x rate), and resumes as soon as commands return;
3. steps the simulator and publishes a :class:`~vertiakd.wire.StateMsg`, and every ``map_every`` steps
   (default: every step, 10 Hz) a :class:`~vertiakd.wire.LocalMapMsg`.

The vehicle itself (stepping, resets, the messages) is a :class:`sim.node.VehicleNode`; this module
is its Zenoh transport and real-time loop. The local map is a world-aligned window of
``PatchConfig.local_map_size`` cells at ``PatchConfig.resolution`` m/cell (12.8 m square in both
presets, so MPPI sees 6.4 m ahead), snapped to multiples of that resolution from the world origin so
consecutive windows share cells (:class:`sim.node.LocalMapper`); outside the world the border cells are
repeated.

Commands arrive on a callback subscriber, which stamps them on arrival: for a command echoing a state
seq, ``arrival - publish stamp of that state`` (both on this process's clock) is the state -> command
latency, reported in the next StateMsg and in the :class:`ProcessReport`. The main loop sleeps in
``Event.wait`` (releasing the GIL) and the switch interval is lowered while it runs, so callbacks are
not held up by the default 5 ms GIL hand-over.

A liveliness token on ``alive_key(id)`` lives as long as the loop. SIGINT / SIGTERM (or ``stop``) end
the loop; the token, queryable, subscriber and publishers are undeclared before the session closes,
since a live Python-callback subscriber can hang the interpreter at exit.
"""

from __future__ import annotations

import math
import re
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from rich.console import Console
from rich.markup import escape

from sim.env import VehicleSim
from sim.node import VehicleNode
from sim.terrain import World, WorldSpec, generate
from vertiakd.config import DT, PatchConfig, VehicleConfig
from vertiakd.wire import (
    WATCHDOG_S,
    CommandMsg,
    ResetRequest,
    alive_key,
    check_vehicle_id,
    cmd_key,
    map_key,
    reset_key,
    session_config,
    state_key,
)

SWITCH_INTERVAL_S = 1e-4  # s, GIL switch interval while the loop runs (Python's default is 5e-3)
STATUS_EVERY_S = 10.0  # s of wall time between status lines
_PUBLISHED_KEPT = 64  # recent state stamps kept to match command echoes (6.4 s at 10 Hz)
_LATENCIES_KEPT = 100_000  # latency samples kept for the report


@dataclass(frozen=True)
class ProcessReport:
    """What one run of the vehicle process did."""

    vehicle_id: str
    steps: int  # simulated steps
    wall_s: float  # s
    commands: int  # valid commands received
    invalid_commands: int  # payloads refused by the decoder
    watchdog_stops: int  # times the watchdog started braking after commands had flowed
    resets: int  # successful reset queries
    overruns: int  # steps that started more than one period late
    command_latency: tuple[float, ...]  # s, state publish -> command arrival, per echoing command

    def latency_ms(self) -> dict[str, float] | None:
        """p50 / p99 / max of ``command_latency`` in ms, or None without echoing commands."""
        if not self.command_latency:
            return None
        ms = np.asarray(self.command_latency) * 1e3
        return {
            "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
        }


class _Inbox:
    """Newest command and latency bookkeeping; written by Zenoh's callback thread, read by the loop."""

    def __init__(self, console: Console):
        self._lock = threading.Lock()
        self._console = console
        self._u: np.ndarray | None = None
        self._arrival = -math.inf  # s, time.monotonic() of the newest valid command
        self._published: dict[int, float] = {}  # state seq -> publish stamp (time.time(), s)
        self.latencies: deque[float] = deque(maxlen=_LATENCIES_KEPT)
        self.last_latency: float | None = None
        self.commands = 0
        self.invalid = 0

    def published(self, seq: int, stamp: float) -> None:
        with self._lock:
            self._published[seq] = stamp
            self._published.pop(seq - _PUBLISHED_KEPT, None)

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrival_wall, arrival = time.time(), time.monotonic()
        try:
            msg = CommandMsg.decode(sample.payload.to_bytes())
        except ValueError as exc:
            with self._lock:
                self.invalid += 1
                count = self.invalid
            if count == 1 or count % 100 == 0:  # say why, without flooding the log
                self._console.print(f"[yellow]refused command #{count}: {escape(str(exc))}[/yellow]")
            return
        with self._lock:
            self._u = msg.u
            self._arrival = arrival
            self.commands += 1
            stamp = self._published.get(msg.state_seq) if msg.state_seq is not None else None
            if stamp is not None:
                self.last_latency = arrival_wall - stamp
                self.latencies.append(self.last_latency)

    def newest(self) -> tuple[np.ndarray | None, float]:
        """The newest command's u (None before the first) and its age in s of wall time."""
        with self._lock:
            return self._u, time.monotonic() - self._arrival


class _Vehicle:
    """One vehicle node on an open session: the watchdog, Zenoh resets and publishing."""

    def __init__(
        self,
        session: zenoh.Session,
        node: VehicleNode,
        inbox: _Inbox,
        rate: float,
        map_every: int,
        console: Console,
    ):
        self.node, self.inbox, self.rate, self.map_every, self.console = node, inbox, rate, map_every, console
        self.watchdog_stops = 0
        vehicle_id = node.vehicle_id
        self.state_pub = session.declare_publisher(state_key(vehicle_id), express=True)
        self.map_pub = session.declare_publisher(map_key(vehicle_id))
        self.subscriber = session.declare_subscriber(cmd_key(vehicle_id), inbox.on_sample)
        self.queryable = session.declare_queryable(reset_key(vehicle_id))
        self.token = session.liveliness().declare_token(alive_key(vehicle_id))

    def close(self) -> None:
        for entity in (self.token, self.queryable, self.subscriber, self.map_pub, self.state_pub):
            entity.undeclare()

    def tick(self) -> None:
        """One period: serve resets, or apply the newest command (or brake) for one step; publish."""
        if self._serve_resets():
            self.publish()
            return
        u, age = self.inbox.newest()
        braking = u is None or age * self.rate > WATCHDOG_S
        if braking != self.node.braking:
            # The vehicle time and episode (StateMsg.t, .episode) place each event in a client's run.
            when = f"(t={self.node.sim.time:.2f} s, episode {self.node.episode})"
            if braking:
                self.watchdog_stops += 1
                stop = f"watchdog: no command for {WATCHDOG_S} s, braking"
                self.console.print(f"[yellow]{stop}[/yellow] {when}")
            else:
                self.console.print(f"commands flowing {when}")
        self.node.step(None if braking else u)
        self.publish()

    def publish(self) -> None:
        """StateMsg now, and the LocalMapMsg on every ``map_every``-th seq."""
        stamp = time.time()
        self.inbox.published(self.node.seq, stamp)
        self.state_pub.put(self.node.state(stamp, self.inbox.last_latency).encode())
        if self.node.seq % self.map_every == 0:
            self.map_pub.put(self.node.local_map().encode())

    def _serve_resets(self) -> bool:
        """Answer every pending reset query; True when the vehicle was reset."""
        served = False
        while (query := self.queryable.try_recv()) is not None:
            try:
                payload = query.payload
                request = ResetRequest.decode(payload.to_bytes()) if payload else ResetRequest()
            except ValueError as exc:
                reply = self.node.refusal(str(exc))
            else:
                reply = self.node.reset(request.start)
                served |= reply.ok
            query.reply(query.key_expr, reply.encode())
            query.drop()
        return served


def run_vehicle_process(
    vehicle: VehicleConfig,
    world: WorldSpec | World,
    vehicle_id: str,
    patch: PatchConfig,
    *,
    listen: str | None = None,
    connect: str | None = None,
    rate: float = 1.0,
    duration: float | None = None,
    map_every: int = 1,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    stop: threading.Event | None = None,
    console: Console | None = None,
) -> ProcessReport:
    """Run one simulated vehicle on Zenoh until ``stop`` is set, SIGINT/SIGTERM, or ``duration``.

    Args:
        vehicle: configuration c, inside the simulator's ranges (``SIM_RANGES``).
        world: the world (rebuilt from its spec, or given built).
        vehicle_id: the id in every key expression (:func:`vertiakd.wire.check_vehicle_id`).
        patch: gives the local map's size (``local_map_size``, cells) and resolution (m/cell).
        listen, connect: Zenoh locators (:func:`vertiakd.wire.session_config`; None: its defaults).
        rate: wall-clock speed-up; 1.0 is real time (10 steps per second), 5.0 runs 50.
        duration: simulated seconds to run (None: until stopped).
        map_every: publish a LocalMapMsg every this many steps.
        start: (x m, y m, yaw rad) start pose, also used by resets that do not name one.
        stop: set from another thread to end the loop; signals are handled only in the main thread.
    """
    check_vehicle_id(vehicle_id)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive speed-up factor, got {rate}")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be positive seconds, got {duration}")
    if map_every < 1:
        raise ValueError(f"map_every must be >= 1 step, got {map_every}")
    console = console or Console(stderr=True)
    stop = stop or threading.Event()
    built = world if isinstance(world, World) else generate(world)
    sim = VehicleSim(vehicle, built, patch)
    sim.reset(*start)
    max_steps = math.inf if duration is None else round(duration / DT)
    period = DT / rate  # s of wall time per step
    inbox = _Inbox(console)
    conf = session_config(connect, listen)

    previous_handlers: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous_handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    previous_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    overruns = 0
    began = time.monotonic()
    try:
        with zenoh.open(conf) as session:
            node = VehicleNode(sim, vehicle_id, patch, start, console)
            car = _Vehicle(session, node, inbox, rate, map_every, console)
            console.print(
                f"vehicle [bold]{vehicle_id}[/bold] {vehicle.label()} on {built.spec.world_id} at "
                f"{rate:g}x real time; listen {listen or 'loopback (ephemeral port)'}, "
                f"connect {connect or '-'}; map {patch.local_map_size} px at {patch.resolution} m/px"
            )
            try:
                car.publish()
                next_tick = last_status = time.monotonic()
                status_steps = node.steps
                while not stop.is_set() and node.steps < max_steps:
                    next_tick += period
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        if stop.wait(delay):
                            break
                    elif delay < -period:  # fell a step behind: start afresh rather than burst
                        overruns += 1
                        next_tick = time.monotonic()
                    car.tick()
                    now = time.monotonic()
                    if now - last_status >= STATUS_EVERY_S:
                        console.print(
                            f"t={now - began:.0f} s: {(node.steps - status_steps) / (now - last_status):.1f} "
                            f"steps/s, {inbox.commands} commands, braking={node.braking}, "
                            f"latency {_ms(inbox.last_latency)}"
                        )
                        last_status, status_steps = now, node.steps
            finally:
                car.close()
    finally:
        sys.setswitchinterval(previous_switch)
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
    return ProcessReport(
        vehicle_id=vehicle_id,
        steps=node.steps,
        wall_s=time.monotonic() - began,
        commands=inbox.commands,
        invalid_commands=inbox.invalid,
        watchdog_stops=car.watchdog_stops,
        resets=node.resets,
        overruns=overruns,
        command_latency=tuple(inbox.latencies),
    )


_EVENT = re.compile(r"(watchdog|commands flowing)\S* .*\(t=([0-9.]+) s, episode (\d+)\)")


def watchdog_events(text: str) -> list[tuple[str, float, int]]:
    """The watchdog's events in a vehicle process's output: ``(kind, t, episode)`` per line, ``kind``
    "stop" (it started braking) or "flowing" (commands came again), ``t`` the vehicle time (s)."""
    events = []
    for match in _EVENT.finditer(text):
        kind = "stop" if match[1] == "watchdog" else "flowing"
        events.append((kind, float(match[2]), int(match[3])))
    return events


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.1f} ms"
