"""The vehicle client's adaptation drive: about one minute of the paper's sinusoidal exploration (or
another of :data:`vertiakd.exploration.EXPLORATIONS`, e.g. a skid-steered vehicle's), answering every
state of the vehicle with the exploration command and recording the transitions as the log that the
fleet server turns into a prior (:func:`explore`)."""

from __future__ import annotations

import time

import numpy as np
from rich.console import Console

from client.adapt import TransitionRecorder
from client.link import BRAKE, WAIT_S, Link
from vertiakd.config import DT, PatchConfig, VehicleConfig
from vertiakd.exploration import SinusoidalExploration, steer_home
from vertiakd.logs import PLATFORM_KEY, Log, LogMeta

EXPLORE_S = 60.0  # s of vehicle time driven for the prior (the paper's one minute)
EXPLORE_RADIUS_M = 8.0  # exploration stays in a square of this half side around its start
EXPLORE_MARGIN_M = 2.0  # the guard steers back this close to that square's edge


def explore(
    link: Link,
    patch: PatchConfig,
    duration_s: float = EXPLORE_S,
    *,
    seed: int = 0,
    world_id: str = "unknown",
    vehicle_config: VehicleConfig | None = None,
    console: Console | None = None,
    exploration: type[SinusoidalExploration] = SinusoidalExploration,
    platform: str | None = None,
) -> Log:
    """Drive ``duration_s`` of recorded transitions of ``exploration``'s signals; returns them as a log,
    which names ``platform`` (the vehicle's kind, :attr:`vertiakd.logs.LogMeta.platform`) when given.

    A fresh exploration signal starts with every vehicle episode; the guard of
    :func:`vertiakd.exploration.steer_home` keeps the vehicle near where it started. A rollover resets
    the vehicle to that start.
    """
    console = console or Console(stderr=True)
    recorder = TransitionRecorder(patch)
    rng = np.random.default_rng(seed)
    target = round(duration_s / DT)
    first = link.wait_for_vehicle(WAIT_S)
    home = first.pose[:2].copy()
    episode, t0, signal = first.episode, first.t, exploration.sample(rng)
    console.print(f"exploring for {duration_s:g} s of vehicle time (sinusoidal commands, seed {seed})")
    lost_since: float | None = None
    while len(recorder) < target:
        states = link.states(timeout=link.stale_s)
        if not states:
            lost_since = lost_since or time.monotonic()
            if time.monotonic() - lost_since > WAIT_S:
                raise TimeoutError(f"vehicle {link.vehicle_id!r} stopped streaming during exploration")
            continue
        lost_since = None
        for state in states:
            recorder.push(state, link.local_map)
        newest = states[-1]
        if newest.rolled_over:
            console.print("[yellow]rolled over while exploring: resetting to the start[/yellow]")
            link.reset((float(home[0]), float(home[1]), float(newest.pose[5])))
            continue
        if newest.episode != episode:
            episode, t0, signal = newest.episode, newest.t, exploration.sample(rng)
        relative = newest.pose.copy()
        relative[:2] -= home
        u = steer_home(relative, EXPLORE_RADIUS_M, EXPLORE_MARGIN_M, signal.command(newest.t - t0))
        link.command(np.clip(u, -1.0, 1.0), newest.seq)
    link.command(BRAKE, None)
    meta = LogMeta(
        world_id=world_id,
        patch_size=patch.size,
        patch_resolution=patch.resolution,
        vehicle_config=vehicle_config,
        vehicle_id=link.vehicle_id,
        source="client-exploration",
        extra={"seed": seed} | ({PLATFORM_KEY: platform} if platform is not None else {}),
    )
    return recorder.log(meta)
