"""A simulated vehicle in the client's own process: a :class:`client.link.Link` in lockstep.

The Zenoh vehicle process ticks on its own clock and the client answers each state within the period
or the vehicle applies the older command. Here the vehicle ticks when the client waits for a state:
every ``states(timeout > 0)`` call is one tick of its :class:`sim.node.VehicleNode` (a pending reset's
state, or one 0.1 s step with the newest command), so a run is deterministic and as fast as the client
computes. The control loop stays the real one: the client plans once per simulated step on the state
of that step, as it must in real time; what lockstep removes is the penalty of a plan that takes longer
than the period, so the client reports its step times (``steps_over_dt`` in the navigation summary) and
every state carries, as ``command_latency``, the wall time from publishing a state to the command that
answered it (the newest such), as the process measures it. The watchdog counts simulated steps: a
command is held for ``WATCHDOG_S`` of vehicle time, then the vehicle brakes until the next one.
"""

from __future__ import annotations

import time

import numpy as np
from rich.console import Console

from sim.env import VehicleSim
from sim.node import VehicleNode
from sim.terrain import World
from sim.vehicle import VehicleParams
from vertiakd.config import DT, PatchConfig, VehicleConfig
from vertiakd.wire import WATCHDOG_S, CommandMsg, LocalMapMsg, ResetReply, StateMsg

STALE_S = 0.5  # s, the Zenoh link's; a lockstep vehicle never goes stale
HELD_STEPS = round(WATCHDOG_S / DT)  # steps a command is applied for without a newer one


class InProcessLink:
    """A :class:`~sim.node.VehicleNode` stepped by the client's calls (see the module docstring)."""

    def __init__(self, node: VehicleNode):
        self.node = node
        self.vehicle_id = node.vehicle_id
        self.stale_s = STALE_S
        self.realtime = False  # the vehicle waits for the client's plan (module docstring)
        self.sent = 0  # commands received (also the next command's seq)
        self._u: np.ndarray | None = None  # newest command
        self._since_command = 0  # steps since it came
        self._latency: float | None = None  # s, wall time from the newest state to its answer
        self._newest = self._publish()
        self._queued = [self._newest]

    @classmethod
    def simulate(
        cls,
        vehicle: VehicleConfig,
        world: World,
        vehicle_id: str,
        patch: PatchConfig,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        console: Console | None = None,
        params: VehicleParams | None = None,
    ) -> InProcessLink:
        """A fresh simulated vehicle of configuration ``vehicle`` (on the platform ``params``, default the
        four-wheeler) at ``start`` (x m, y m, yaw rad) on ``world``, also the pose of resets without one."""
        sim = VehicleSim(vehicle, world, patch, params)
        sim.reset(*start)
        return cls(VehicleNode(sim, vehicle_id, patch, start, console))

    def _publish(self) -> StateMsg:
        self._map = self.node.local_map()
        self._newest = self.node.state(time.time(), self._latency)
        return self._newest

    def wait_for_vehicle(self, timeout: float = 20.0) -> StateMsg:
        """The newest state (the vehicle is always there)."""
        return self._newest

    def states(self, timeout: float) -> list[StateMsg]:
        """The states not yet returned; when there are none and ``timeout`` > 0, one tick's state."""
        if not self._queued and timeout > 0:
            braking = self._u is None or self._since_command >= HELD_STEPS
            self.node.step(None if braking else self._u)
            self._since_command += 1
            self._queued.append(self._publish())
        out, self._queued = self._queued, []
        return out

    @property
    def local_map(self) -> LocalMapMsg | None:
        """The map published with the newest state."""
        return self._map

    @property
    def stream_age(self) -> float:
        return 0.0

    def command(self, u: np.ndarray, state_seq: int | None) -> CommandMsg:
        """Take ``u`` (2,) = [steer, speed] in [-1, 1] for the next step; returns the command."""
        now = time.time()
        msg = CommandMsg(self.sent, now, state_seq, np.asarray(u, dtype=np.float32))
        self._u, self._since_command = msg.u, 0
        if state_seq == self._newest.seq:
            self._latency = now - self._newest.stamp
        self.sent += 1
        return msg

    def reset(self, start: tuple[float, float, float] | None = None, timeout: float = 5.0) -> ResetReply:
        """Reset now to ``start`` (None: the start pose); the reset's state is the next one returned."""
        reply = self.node.reset(start)
        if reply.ok:
            self._queued.append(self._publish())
        return reply
