"""Data collection: sinusoidal exploration recorded at 10 Hz into the log format, for one vehicle or a fleet.
Each platform explores as its steering suits (:func:`vertiakd.exploration.exploration_for`).

Each (vehicle, world) job runs in its own process with its own seed, derived from the base seed, the
vehicle id and the world id (the world id alone with ``shared_commands``), so the same seeds give
identical logs whatever the worker count or order.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.env import VehicleSim
from sim.terrain import World, WorldSpec, generate
from sim.vehicle import DEFAULT_PLATFORM, SIMULATOR, platform
from vertiakd.config import (
    CONFIG_FIELDS,
    CONFIG_RANGES,
    DT,
    MAX_SPEED_MPS,
    PatchConfig,
    StuckRule,
    VehicleConfig,
    preset,
)
from vertiakd.dataset import (
    DatasetManifest,
    LogEntry,
    VehicleEntry,
    WorldEntry,
    log_filename,
    write_manifest,
)
from vertiakd.exploration import exploration_for, steer_home
from vertiakd.frames import relative_motion, wrap_angle
from vertiakd.logs import PLATFORM_KEY, Log, LogMeta, write_log
from vertiakd.recording import Transition, transitions_log

EDGE_MARGIN_M = 3.0  # the exploration guard steers home this close to the map edge
START_RADIUS_M = 4.0  # start poses are drawn within this radius of the map centre
STUCK = StuckRule()  # an episode that gets stuck ends
MIN_EPISODE_STEPS = 2  # a shorter episode (a start that rolled at once) is discarded, unless it is the last


@dataclass(frozen=True)
class CollectJob:
    """One vehicle driving one world for ``minutes`` of simulated time."""

    vehicle: VehicleConfig
    vehicle_id: str
    world: WorldSpec
    minutes: float
    seed: int
    episode_seconds: float
    platform: str = DEFAULT_PLATFORM  # sim.vehicle.PLATFORMS


def job_seed(base_seed: int, vehicle_id: str, world_id: str) -> int:
    """Deterministic per-job seed (independent of job order and worker count)."""
    seq = np.random.SeedSequence([base_seed, zlib.crc32(f"{vehicle_id}/{world_id}".encode())])
    return int(seq.generate_state(1, np.uint32)[0])


def sample_fleet(n: int, seed: int) -> list[VehicleConfig]:
    """``n`` training configurations, Latin hypercube sampled over the training ranges (spreads the fleet)."""
    if n < 1:
        raise ValueError(f"a fleet needs at least one vehicle, got {n}")
    rng = np.random.default_rng(seed)
    columns = []
    for name in CONFIG_FIELDS:
        lo, hi = CONFIG_RANGES[name]
        # Stay off stratum edges so rounding to 3 decimals keeps one vehicle per stratum.
        strata = (rng.permutation(n) + rng.uniform(0.05, 0.95, size=n)) / n
        columns.append(lo + strata * (hi - lo))
    return [VehicleConfig.from_array(np.round(row, 3)) for row in np.column_stack(columns)]


def record(
    sim: VehicleSim,
    job: CollectJob,
    patch: PatchConfig,
    on_step: Callable[[int], None] | None = None,
) -> Log:
    """Drive episodes of the platform's exploration until ``job.minutes`` of transitions are recorded.

    An episode ends at ``job.episode_seconds``, on rollover, when stuck or when it leaves the map; the
    reason is kept in the log metadata. Transitions that end rolled over are not recorded.
    """
    rng = np.random.default_rng(job.seed)
    exploration = exploration_for(sim.params.steering)
    pivots = sim.params.pivots
    world = sim.world
    half = world.spec.size_m / 2
    target = round(job.minutes * 60 / DT)
    stuck_steps = round(STUCK.window_s / DT)
    rows: list[Transition] = []
    ends: dict[str, str] = {}
    episode = 0
    while len(rows) < target:
        r, a = START_RADIUS_M * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        sim.reset(x=r * math.cos(a), y=r * math.sin(a), yaw=float(rng.uniform(-math.pi, math.pi)))
        signal = exploration.sample(rng)
        ep_rows: list[Transition] = []
        planar: list[np.ndarray] = []
        turns: list[float] = []  # rad, |yaw change| of each step
        commanded: list[float] = []
        reason = "time_limit"
        for k in range(round(job.episode_seconds / DT)):
            if len(rows) + len(ep_rows) >= target:
                reason = "collection_complete"
                break
            t = k * DT
            pose = sim.pose()
            u = steer_home(pose, half, EDGE_MARGIN_M, signal.command(t))
            x = sim.state()
            elev, rgb = sim.patches()
            sim.step(u)
            if sim.rolled_over:
                reason = "rollover"
                break
            pose_next = sim.pose()
            ep_rows.append(Transition(x, u, relative_motion(pose, pose_next), pose, elev, rgb, episode, t))
            planar.append(pose_next[:2])
            turns.append(abs(float(wrap_angle(pose_next[5] - pose[5]))))
            commanded.append(float(u[1]) * MAX_SPEED_MPS)
            if not world.contains(pose_next[0], pose_next[1], margin=0.5):
                reason = "off_map"
                break
            if len(planar) > stuck_steps:
                moved = float(np.linalg.norm(planar[-1] - planar[-1 - stuck_steps]))
                # Only a skid-steered vehicle makes progress by turning on the spot; a car's rule (and so
                # its logs) stays as it was.
                turned = float(np.sum(turns[-stuck_steps:])) if pivots else 0.0
                if STUCK.is_stuck(moved, float(np.mean(commanded[-stuck_steps:])), turned):
                    reason = "stuck"
                    break
        n = len(ep_rows)
        # The last episode is kept however short: dropping it would leave the same few rows to collect,
        # and every later episode would stop at that count and be dropped too (a loop without end).
        if n >= MIN_EPISODE_STEPS or reason == "collection_complete":
            rows.extend(ep_rows)
            ends[str(episode)] = reason
            episode += 1
            if on_step is not None:
                on_step(n)
    meta = LogMeta(
        world_id=world.spec.world_id,
        patch_size=patch.size,
        patch_resolution=patch.resolution,
        vehicle_config=job.vehicle,
        vehicle_id=job.vehicle_id,
        source="sim",
        simulator=SIMULATOR,
        episode_end=ends,
        # Named only when it is not the fleet's four-wheeler, so that those logs stay as they were.
        extra={"seed": job.seed, "world_spec": world.spec.model_dump(mode="json")}
        | ({PLATFORM_KEY: job.platform} if job.platform != DEFAULT_PLATFORM else {}),
    )
    return transitions_log(meta, rows)


def run_job(job: CollectJob, patch: PatchConfig, out: Path, progress: Any = None) -> LogEntry:
    """Collect one job into ``out/logs`` (worker-process entry point)."""
    start = time.perf_counter()
    world = generate(job.world)
    sim = VehicleSim(job.vehicle, world, patch, platform(job.platform))
    report = (
        (lambda n: progress.put((job.vehicle_id, job.world.world_id, n))) if progress is not None else None
    )
    log = record(sim, job, patch, on_step=report)
    rel = log_filename(job.vehicle_id, job.world.world_id)
    write_log(out / rel, log)
    ends: dict[str, int] = {}
    for reason in log.meta.episode_end.values():
        ends[reason] = ends.get(reason, 0) + 1
    return LogEntry(
        file=rel,
        vehicle_id=job.vehicle_id,
        world_id=job.world.world_id,
        transitions=len(log),
        episodes=len(log.meta.episode_end),
        seed=job.seed,
        episode_end=ends,
        wall_s=round(time.perf_counter() - start, 2),
    )


def save_world(world: World, out: Path) -> WorldEntry:
    (out / "worlds").mkdir(parents=True, exist_ok=True)
    spec_file = f"worlds/{world.spec.world_id}.json"
    map_file = f"worlds/{world.spec.world_id}.map.npz"
    world.spec.save(out / spec_file)
    world.grid_map().save(out / map_file)
    return WorldEntry(world_id=world.spec.world_id, spec_file=spec_file, map_file=map_file)


def collect(
    vehicles: Sequence[tuple[str, VehicleConfig]],
    worlds: Sequence[WorldSpec],
    out: str | Path,
    *,
    preset_name: str = "quick",
    minutes: float | None = None,
    seed: int = 0,
    workers: int = 2,
    show_progress: bool = True,
    episode_seconds: float | None = None,
    shared_commands: bool = False,
    platforms: Mapping[str, str] | None = None,
) -> DatasetManifest:
    """Collect every vehicle on every world in parallel processes and write a dataset to ``out``.

    ``platforms`` maps a vehicle id to its platform (:data:`sim.vehicle.PLATFORMS`; default the
    four-wheeler); a log names a platform other than the four-wheeler in its ``extra``.

    ``minutes`` and ``episode_seconds`` default to the preset's ``collect`` values. With
    ``shared_commands`` every vehicle draws the same start poses and exploration signals on a world, so
    that its logs differ by the vehicle alone (until the edge guard answers a different pose).
    """
    cfg = preset(preset_name)
    if not vehicles or not worlds:
        raise ValueError("collect needs at least one vehicle and one world")
    ids = [v for v, _ in vehicles]
    if len(set(ids)) != len(ids):
        raise ValueError(f"vehicle ids must be unique, got {ids}")
    platforms = dict(platforms or {})
    if unknown := set(platforms) - set(ids):
        raise ValueError(f"platforms given for vehicles not collected: {sorted(unknown)}")
    for vid, config in vehicles:
        try:
            config.require_simulable()
            platform(platforms.get(vid, DEFAULT_PLATFORM))
        except ValueError as exc:
            raise ValueError(f"vehicle {vid} {config.label()}: {exc}") from None
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    world_entries = [save_world(generate(spec), root) for spec in worlds]
    mins = cfg.collect.minutes if minutes is None else minutes
    if mins <= 0:
        raise ValueError(f"minutes must be positive, got {mins}")
    episode = cfg.collect.episode_seconds if episode_seconds is None else episode_seconds
    jobs = [
        CollectJob(
            config,
            vid,
            spec,
            mins,
            job_seed(seed, "" if shared_commands else vid, spec.world_id),
            episode,
            platforms.get(vid, DEFAULT_PLATFORM),
        )
        for vid, config in vehicles
        for spec in worlds
    ]
    entries = _run_jobs(jobs, cfg.patch, root, workers, show_progress)
    order = {(j.vehicle_id, j.world.world_id): i for i, j in enumerate(jobs)}
    entries.sort(key=lambda e: order[(e.vehicle_id, e.world_id)])
    manifest = DatasetManifest(
        preset=cfg.name,
        seed=seed,
        patch_size=cfg.patch.size,
        patch_resolution=cfg.patch.resolution,
        simulator=SIMULATOR,
        vehicles=[VehicleEntry(vehicle_id=v, config=c) for v, c in vehicles],
        worlds=world_entries,
        logs=entries,
    )
    write_manifest(root, manifest)
    return manifest


def _run_jobs(
    jobs: list[CollectJob], patch: PatchConfig, root: Path, workers: int, show_progress: bool
) -> list[LogEntry]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    total = sum(round(j.minutes * 60 / DT) for j in jobs)
    columns = (TextColumn("collect"), BarColumn(), MofNCompleteColumn(), TextColumn("transitions"))
    with Progress(*columns, TimeRemainingColumn(), disable=not show_progress) as bar:
        task = bar.add_task("collect", total=total)
        if workers <= 1:
            return [run_job(j, patch, root, _Inline(bar, task)) for j in jobs]
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager:
            queue = manager.Queue()
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = [pool.submit(run_job, j, patch, root, queue) for j in jobs]
                pending = set(futures)
                results = []
                while pending:
                    while not queue.empty():
                        bar.advance(task, queue.get()[2])
                    done = [f for f in pending if f.done()]
                    for f in as_completed(done) if done else ():
                        results.append(f.result())
                        pending.discard(f)
                    time.sleep(0.1)
                while not queue.empty():
                    bar.advance(task, queue.get()[2])
            return results


class _Inline:
    """Progress sink for in-process collection, shaped like the worker queue."""

    def __init__(self, bar: Any, task: Any):
        self._bar, self._task = bar, task

    def put(self, item: tuple[str, str, int]) -> None:
        self._bar.advance(self._task, item[2])
