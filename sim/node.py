"""One simulated vehicle as its client sees it, without a transport: the home of what a vehicle does.

A :class:`VehicleNode` holds a :class:`sim.env.VehicleSim`, its :class:`LocalMapper` and the counters of
the wire contract (``seq``, ``episode``), and builds the messages of :mod:`vertiakd.wire`. Two transports
drive it: the Zenoh vehicle process (:mod:`sim.process`, soft real time) and the in-process link
(:mod:`sim.inprocess`, lockstep with the caller). Each tick is one step (or one reset) and one state:

* :meth:`VehicleNode.step` applies a command, or brakes (``None``: the watchdog's decision, which
  belongs to the transport since it is measured on its clock), for one 0.1 s step;
* :meth:`VehicleNode.reset` serves a reset request (a refused one changes nothing);
* :meth:`VehicleNode.state` and :meth:`VehicleNode.local_map` are what the vehicle publishes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from rich.console import Console
from rich.markup import escape

from sim.env import SimulationError, VehicleSim
from vertiakd.config import CONTROL_DIM, PatchConfig
from vertiakd.patches import GridMap
from vertiakd.wire import LocalMapMsg, ResetReply, StateMsg, check_vehicle_id

BRAKE = np.zeros(CONTROL_DIM, dtype=np.float32)  # [steer, speed]: centred, stop


class LocalMapper:
    """World-aligned windows of ``size`` x ``size`` cells at ``resolution`` m/cell around the vehicle.

    The world raster is resampled once onto a lattice of that resolution anchored at the grid origin;
    every window is then a slice of it (about 1 ms for 512 x 512, against 60 ms for resampling each
    step), snapped to that lattice. Axes follow :class:`~vertiakd.patches.GridMap` (rows +y, columns +x);
    cells off the world repeat the border.
    """

    def __init__(self, grid: GridMap, resolution: float, size: int):
        if size < 1 or resolution <= 0:
            raise ValueError(f"local map needs size >= 1 and resolution > 0, got {size} and {resolution}")
        self.resolution, self.size, self.origin = resolution, size, grid.origin
        x0, x1, y0, y1 = grid.extent
        nx, ny = (math.floor((hi - lo) / resolution + 1e-6) + 1 for lo, hi in ((x0, x1), (y0, y1)))
        wy, wx = torch.meshgrid(
            y0 + torch.arange(ny, dtype=torch.float64) * resolution,
            x0 + torch.arange(nx, dtype=torch.float64) * resolution,
            indexing="ij",
        )
        values = grid.sample(wx, wy).numpy()  # (ny, nx, 4)
        self._elevation = np.ascontiguousarray(values[..., 0], dtype=np.float32)
        self._rgb = np.clip(np.rint(values[..., 1:4]), 0, 255).astype(np.uint8)

    def window(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """Around (x, y) m, which falls in cell (size // 2, size // 2): elevation (size, size) float32 m
        (absolute), rgb (size, size, 3) uint8, and the origin (m) of cell (0, 0)."""
        gx, gy = self.origin
        j0 = round((x - gx) / self.resolution) - self.size // 2
        i0 = round((y - gy) / self.resolution) - self.size // 2
        rows = np.clip(np.arange(i0, i0 + self.size), 0, self._elevation.shape[0] - 1)[:, None]
        cols = np.clip(np.arange(j0, j0 + self.size), 0, self._elevation.shape[1] - 1)[None, :]
        origin = (gx + j0 * self.resolution, gy + i0 * self.resolution)
        return self._elevation[rows, cols], self._rgb[rows, cols], origin


class VehicleNode:
    """A simulated vehicle's state machine: steps, resets and the messages it publishes.

    Args:
        sim: the physics, already reset to its start.
        vehicle_id: the id in every message (:func:`vertiakd.wire.check_vehicle_id`).
        patch: gives the local map's size (``local_map_size``, cells) and resolution (m/cell).
        start: (x m, y m, yaw rad), where resets without a pose and diverged physics put the vehicle.
    """

    def __init__(
        self,
        sim: VehicleSim,
        vehicle_id: str,
        patch: PatchConfig,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        console: Console | None = None,
    ):
        self.sim, self.vehicle_id, self.patch = sim, check_vehicle_id(vehicle_id), patch
        self.start, self.console = start, console or Console(stderr=True)
        self.mapper = LocalMapper(sim.world.grid_map(), patch.resolution, patch.local_map_size)
        self.seq = 0  # seq of the newest state
        self.episode = 0
        self.braking = True
        self.applied = BRAKE  # (2,) u applied during the step that led to the newest state
        self.steps = 0
        self.resets = 0

    def step(self, u: np.ndarray | None) -> None:
        """One tick: hold ``u`` (2,) [steer, speed] for one step, or brake when None. Diverged physics
        put the vehicle back at its start, in a new episode."""
        self.seq += 1
        self.braking = u is None
        self.applied = BRAKE if u is None else np.asarray(u, dtype=np.float32)
        try:
            self.sim.step(self.applied)
        except SimulationError as exc:
            self.console.print(f"[red]{escape(str(exc))}; resetting to the start pose[/red]")
            self.sim.reset(*self.start)
            self.episode += 1
        self.steps += 1

    def reset(self, start: tuple[float, float, float] | None) -> ResetReply:
        """One tick: reset to ``start`` (x m, y m, yaw rad; None: the node's start) in a new episode, or
        refuse (a start pose off the map) with the reason, changing nothing."""
        try:
            self.sim.reset(*(start or self.start))
        except ValueError as exc:
            return self.refusal(str(exc))
        self.seq += 1
        self.episode += 1
        self.resets += 1
        where = np.round(self.sim.pose()[[0, 1, 5]], 2).tolist()
        self.console.print(f"reset to (x, y, yaw) {where}, episode {self.episode}")
        return ResetReply(self.vehicle_id, True, "", self.episode, self.sim.pose())

    def refusal(self, reason: str) -> ResetReply:
        """The reply to a reset request that was not served."""
        return ResetReply(self.vehicle_id, False, reason, self.episode, self.sim.pose())

    def state(self, stamp: float, command_latency: float | None) -> StateMsg:
        """The newest state; ``stamp`` (s, wall clock) and the latency (s) are the transport's."""
        return StateMsg(
            vehicle_id=self.vehicle_id,
            seq=self.seq,
            t=self.sim.time,
            stamp=stamp,
            episode=self.episode,
            rolled_over=self.sim.rolled_over,
            braking=self.braking,
            command_latency=command_latency,
            pose=self.sim.pose(),
            x=self.sim.state(),
            u=self.applied,
        )

    def local_map(self) -> LocalMapMsg:
        """The local map around the vehicle now, stamped with the newest state's seq."""
        pose = self.sim.pose()
        elevation, rgb, origin = self.mapper.window(pose[0], pose[1])
        return LocalMapMsg(
            self.vehicle_id, self.seq, self.sim.time, origin, self.patch.resolution, elevation, rgb
        )
