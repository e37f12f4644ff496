"""``vertiakd fleet``: the topology of ``docker/compose.yaml`` on one machine, without Docker.

One command starts, on loopback, what compose starts in containers:

1. the registry: a database URL (PostgreSQL, e.g. ``postgresql+psycopg://postgres@127.0.0.1:5432/test``)
   or a fresh SQLite file in the run folder, migrated, with an admin and a vehicle key;
2. a Zenoh router (``vertiakd router``) that every vehicle and client connects to, multicast off;
3. the fleet server with several uvicorn workers on that registry, and the library published and
   activated through it;
4. N simulated vehicles (``vertiakd sim --connect ROUTER``), each with its client (``vertiakd drive``)
   running explore, prior, MPPI with RLS, as separate processes.

When every client has ended it checks that the registry holds a prior for each vehicle and writes
``fleet.json``: per vehicle, how its drive ended, where its prior came from, and how well its control
loop kept the vehicle's 10 Hz (commands per vehicle second, plans over the 0.1 s period, command latency).
Every process it starts is stopped when it ends, also on Ctrl-C and on errors; their logs are in the
run folder.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from client.sdk import FleetClient
from fleet_registry import open_registry, schema_revision
from sim.terrain import WorldSpec
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.experiments.processes import (
    VERTIAKD,
    child_process,
    config_arg,
    free_port,
    stop,
    wait_listening,
)

START_TIMEOUT_S = 90.0  # s for the router or the server (several workers importing torch) to listen
CLIENT_MARGIN_S = 180.0  # s a client may take beyond its exploration and time limit (imports, prior)
CONTROL_HZ = 10.0  # the vehicle's control rate (sim.vehicle DT = 0.1 s)


@dataclass(frozen=True)
class FleetSettings:
    out: Path
    vehicles: tuple[VehicleConfig, ...]  # one simulated vehicle and one client each
    worlds: tuple[str, ...]  # SEED:DIFFICULTY, vehicle i drives in worlds[i % len(worlds)]
    bundle: Path
    registry_url: str | None = None  # None: a fresh SQLite registry in out/registry
    workers: int = 2  # server processes
    path: str = "s-curve"
    path_length_m: float = 10.0  # m
    explore_s: float = 60.0  # s of exploration for each vehicle's prior
    time_limit_s: float = 60.0  # s of vehicle time to reach the goal
    samples: int = 64  # MPPI samples K at most per client (fewer when plans miss their deadline)
    horizon: int = 20  # MPPI horizon T, steps of 0.1 s
    env: dict[str, str] = field(default_factory=dict)  # extra environment of every process

    def __post_init__(self) -> None:
        """Refuse bad settings before any process starts, naming the field."""
        if not self.vehicles:
            raise ValueError("vehicles: at least one vehicle")
        if not self.worlds:
            raise ValueError("worlds: at least one world")
        for world in self.worlds:
            WorldSpec.parse(world)
        for name in ("workers", "samples", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("path_length_m", "explore_s", "time_limit_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        Bundle.open(self.bundle)  # a missing or corrupt library fails here, not in every client

    def vehicle_id(self, i: int) -> str:
        return f"vehicle-{i + 1}"

    def world(self, i: int) -> str:
        return self.worlds[i % len(self.worlds)]


def _registry(settings: FleetSettings, console: Console) -> tuple[str, Path, dict[str, str]]:
    """The registry's URL and artifact folder, migrated, and a new key per role; a SQLite registry starts
    fresh in the run folder."""
    registry_dir = settings.out / "registry"
    if settings.registry_url is None:
        shutil.rmtree(registry_dir, ignore_errors=True)
        registry_dir.mkdir(parents=True)
    url = settings.registry_url or f"sqlite:///{registry_dir / 'registry.db'}"
    artifacts = registry_dir / "artifacts"
    with open_registry(url, artifacts) as registry:  # migrates, as `vertiakd registry migrate` does
        revision = schema_revision(registry.engine)
        shown = registry.engine.url.render_as_string(hide_password=True)
        keys = {role: registry.create_api_key(f"fleet-{role}", [role])[1] for role in ("admin", "vehicle")}
    console.print(f"registry {shown} at schema revision {revision}; keys created: {', '.join(keys)}")
    return url, artifacts, keys


def run_fleet(settings: FleetSettings, console: Console) -> dict[str, Any]:
    """The topology (module docstring); returns the summary it writes to ``settings.out/fleet.json``."""
    out, began = settings.out, time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    env = os.environ | settings.env
    manifest = Bundle.open(settings.bundle).manifest
    with ExitStack() as stack:  # stopped in reverse order, also on errors and Ctrl-C
        url, artifacts, keys = _registry(settings, console)

        port = free_port()
        router = f"tcp/127.0.0.1:{port}"
        log = out / "router.log"
        proc = stack.enter_context(child_process([*VERTIAKD, "router", "--listen", router], log, env))
        wait_listening(proc, port, log, START_TIMEOUT_S)
        console.print(f"Zenoh router at {router} (pid {proc.pid})")

        port, log = free_port(), out / "server.log"
        command = [*VERTIAKD, "serve", "--port", str(port), "--workers", str(settings.workers)]
        command += ["--registry-url", url, "--artifacts", str(artifacts)]
        # The workers share the cores: one torch thread each unless the environment says otherwise.
        server_env = {"VERTIAKD_TORCH_THREADS": "1"} | env
        proc = stack.enter_context(child_process(command, log, server_env))
        wait_listening(proc, port, log, START_TIMEOUT_S)
        server = f"http://127.0.0.1:{port}"
        with FleetClient(server, keys["admin"]) as admin:
            published = admin.publish(settings.bundle, activate=True)
        console.print(
            f"fleet server at {server} with {settings.workers} workers (pid {proc.pid}); "
            f"library {published.library.version[:12]} published and active"
        )

        for i, config in enumerate(settings.vehicles):
            command = [*VERTIAKD, "sim", "--vehicle", config_arg(config), "--world", settings.world(i)]
            command += ["--id", settings.vehicle_id(i), "--connect", router, "--preset", manifest.preset]
            proc = stack.enter_context(child_process(command, out / f"{settings.vehicle_id(i)}.sim.log", env))
            console.print(
                f"{settings.vehicle_id(i)} {config.label()} in world {settings.world(i)} (pid {proc.pid})"
            )

        clients = _drive_all(settings, server, router, keys["vehicle"], env, stack, console)
        with FleetClient(server, keys["admin"]) as admin:
            held = {vid: len(admin.list_priors(vehicle_id=vid)) for vid in clients}
    console.print("clients, vehicles, fleet server and router stopped")

    rows = [_vehicle_row(settings, i, clients[settings.vehicle_id(i)], held) for i in range(len(clients))]
    rates = [r["commands_per_s"] for r in rows if r["commands_per_s"] is not None]
    summary = {
        "vehicles": rows,
        "all_priors_from_server": all(r["prior_source"] == "server" for r in rows),
        "registry_holds_every_prior": all(r["priors_in_registry"] >= 1 for r in rows),
        "goals": sum(r["end"] == "goal" for r in rows),
        "slowest_commands_per_s": min(rates) if rates else None,
        "settings": {
            "workers": settings.workers,
            "vehicles": len(settings.vehicles),
            "samples": settings.samples,
            "horizon": settings.horizon,
            "explore_s": settings.explore_s,
            "registry": "sqlite" if settings.registry_url is None else settings.registry_url.split(":")[0],
            "cores": os.cpu_count(),
        },
        "library_version": published.library.version,
        "wall_s": round(time.perf_counter() - began, 1),
    }
    (out / "fleet.json").write_text(json.dumps(summary, indent=1) + "\n")
    console.print(_table(rows))
    return summary


def _drive_all(
    settings: FleetSettings,
    server: str,
    router: str,
    key: str,
    env: dict[str, str],
    stack: ExitStack,
    console: Console,
) -> dict[str, dict[str, Any]]:
    """Start every client at once and wait for them all; per vehicle id: its exit status and summary."""
    started: dict[str, subprocess.Popen[bytes]] = {}
    client_env = env | {"VERTIAKD_API_KEY": key}
    for i, config in enumerate(settings.vehicles):
        vid = settings.vehicle_id(i)
        command = [*VERTIAKD, "drive", "--vehicle-id", vid, "--config", config_arg(config)]
        command += ["--path", settings.path, "--path-length", str(settings.path_length_m)]
        command += ["--zenoh", router, "--server", server, "--bundle", str(settings.bundle)]
        command += ["--out", str(settings.out / vid), "--cache", str(settings.out / f"cache-{vid}")]
        command += ["--explore-s", str(settings.explore_s), "--time-limit", str(settings.time_limit_s)]
        command += ["--samples", str(settings.samples), "--horizon", str(settings.horizon), "--threads", "1"]
        (settings.out / vid / "summary.json").unlink(missing_ok=True)  # none from an earlier run
        started[vid] = stack.enter_context(
            child_process(command, settings.out / f"{vid}.client.log", client_env)
        )
    pids = ", ".join(f"{vid} (pid {proc.pid})" for vid, proc in started.items())
    console.print(f"clients explore, ask for their priors and drive: {pids}")
    deadline = time.monotonic() + settings.explore_s + settings.time_limit_s + CLIENT_MARGIN_S
    results: dict[str, dict[str, Any]] = {}
    for vid, proc in started.items():
        try:
            code = proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            stop(proc)
            code = None
        path = settings.out / vid / "summary.json"
        results[vid] = {"exit": code, "summary": json.loads(path.read_text()) if path.is_file() else None}
    return results


def _vehicle_row(
    settings: FleetSettings, i: int, result: dict[str, Any], held: dict[str, int]
) -> dict[str, Any]:
    vid = settings.vehicle_id(i)
    s = result["summary"] or {}
    control = s.get("control") or {}
    steps, time_s = control.get("steps"), s.get("time_s")
    over = control.get("steps_over_dt")
    return {
        "vehicle_id": vid,
        "config": settings.vehicles[i].as_array().tolist(),
        "world": settings.world(i),
        "exit": result["exit"],
        "end": s.get("end", "no summary: see the client's log"),
        "prior_source": (s.get("prior") or {}).get("source"),
        "priors_in_registry": held[vid],
        # Commands the client sent per second of vehicle time: 10 when it answered every state.
        "commands_per_s": round(steps / time_s, 2) if steps and time_s else None,
        "plans_over_period": None if over is None else f"{over}/{control.get('plans')}",
        "command_latency_ms": control.get("command_latency_ms"),
        "samples_achieved": control.get("samples_achieved"),
    }


def _table(rows: list[dict[str, Any]]) -> Table:
    table = Table(title=f"{len(rows)} vehicles through one Zenoh router (target {CONTROL_HZ:g} Hz)")
    for column in (
        "vehicle",
        "world",
        "end",
        "prior",
        "in registry",
        "commands/s",
        "plans > 0.1 s",
        "latency p99",
    ):
        table.add_column(column)
    for r in rows:
        latency = (r["command_latency_ms"] or {}).get("p99")
        table.add_row(
            r["vehicle_id"],
            r["world"],
            r["end"],
            str(r["prior_source"]),
            str(r["priors_in_registry"]),
            str(r["commands_per_s"]),
            str(r["plans_over_period"]),
            "-" if latency is None else f"{latency:.1f} ms",
        )
    return table
