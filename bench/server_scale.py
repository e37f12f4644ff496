"""Several server workers on one PostgreSQL registry under many clients, and a worker killed under load.

The server runs as deployed (``bench.server.served``: ``vertiakd keys create``, ``vertiakd serve
--workers 2``, the library published over the API) on a fresh schema of the test PostgreSQL
(``VERTIAKD_TEST_PG_URL``, default 127.0.0.1:5432; SQLite when it does not answer, said in the figures).
``CLIENTS`` threads, each with its own connection, send valid one-minute priors back to back for
``DURATION_S`` (the logs of ``bench.server_load``: 4 novel vehicles on worlds outside the training set).

* ``steady``: as above. Expected: zero errors; throughput and latency p50/p99.
* ``worker_killed``: the same, and ``KILL_AT_S`` in, one worker gets SIGKILL. Requests that worker was
  serving fail (no response); the other worker keeps answering, and uvicorn's supervisor starts a new
  one. Every prior the server acknowledged (201 with a request id) must be in the registry afterwards.

Run: ``python -m bench server_scale`` (about 3 minutes).
"""

from __future__ import annotations

import os
import signal
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from bench.server import DEFAULT_BUNDLE, _percentiles, served
from bench.server_load import VEHICLES, multipart, one_minute_log
from client.sdk import ApiError, FleetClient
from tests.pg import pg_schema, pg_unreachable
from vertiakd.logs import log_bytes

CLIENTS = 64
DURATION_S = 60.0
WORKERS = 2
KILL_AT_S = 20.0  # s into the worker_killed phase
KEYS = {"scale-admin": ("admin",), "scale-vehicles": ("vehicle",)}
SERVER_ENV = {"VERTIAKD_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1"}  # two workers share the 2 cores


@contextmanager
def _registry(tmp: Path) -> Iterator[str]:
    """A fresh PostgreSQL schema's URL, or a SQLite file's when PostgreSQL does not answer."""
    if pg_unreachable() is None:
        with pg_schema() as url:
            yield url
    else:
        yield f"sqlite:///{tmp}/registry.db"


def _workers(supervisor: int) -> list[int]:
    """The pids of the uvicorn supervisor's live worker processes (spawned children; not its
    multiprocessing resource tracker, and not a killed worker that is not yet reaped)."""
    with open(f"/proc/{supervisor}/task/{supervisor}/children") as fh:
        children = [int(pid) for pid in fh.read().split()]
    workers = []
    for pid in children:
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"spawn_main" in cmdline and state != "Z":
            workers.append(pid)
    return workers


def _phase(
    url: str, key: str, bodies: list[tuple[bytes, str]], supervisor: int, kill: bool
) -> dict[str, Any]:
    statuses: Counter[str] = Counter()
    latency_ms: list[float] = []
    acknowledged: list[str] = []
    errors: list[str] = []
    lock = threading.Lock()
    start = time.monotonic()
    end = start + DURATION_S

    def client(i: int) -> None:
        with httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=120) as http:
            n = i
            while time.monotonic() < end:
                content, content_type = bodies[n % len(bodies)]
                n += 1
                sent = time.perf_counter()
                try:
                    r = http.post("/v1/priors", content=content, headers={"Content-Type": content_type})
                except httpx.TransportError as exc:
                    with lock:
                        statuses["no_response"] += 1
                        errors.append(f"{time.monotonic() - start:.1f} s: {exc!r}"[:200])
                    continue
                with lock:
                    statuses[str(r.status_code)] += 1
                    latency_ms.append((time.perf_counter() - sent) * 1e3)
                    if r.status_code == 201:
                        acknowledged.append(r.json()["request_id"])
                    elif len(errors) < 20:
                        errors.append(f"{r.status_code}: {r.text[:200]}")

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    for thread in threads:
        thread.start()
    killed: dict[str, Any] = {}
    if kill:
        time.sleep(KILL_AT_S)
        before = _workers(supervisor)
        os.kill(before[0], signal.SIGKILL)
        killed = {"pid": before[0], "at_s": KILL_AT_S, "workers_before": before}
    for thread in threads:
        thread.join()
    wall = time.monotonic() - start
    if kill:
        time.sleep(2.0)  # the supervisor reaps the killed worker and starts another
        killed["workers_after"] = _workers(supervisor)
        killed["replaced"] = (
            before[0] not in killed["workers_after"] and len(killed["workers_after"]) == WORKERS
        )
    return {
        "statuses": dict(sorted(statuses.items())),
        "acknowledged": acknowledged,
        "errors": errors[:20],
        "priors_per_s": round(statuses["201"] / wall, 2),
        "latency_ms": _percentiles(latency_ms) if latency_ms else None,
        "wall_s": round(wall, 1),
        **({"killed": killed} if kill else {}),
    }


def _missing(url: str, key: str, request_ids: list[str]) -> int:
    """How many of the acknowledged priors the registry does not hold (each looked up by id)."""
    missing = 0
    with FleetClient(url, key) as admin:
        for request_id in request_ids:
            try:
                admin.get_prior(request_id)
            except ApiError as exc:
                if exc.status != 404:
                    raise
                missing += 1
    return missing


def run() -> dict[str, Any]:
    began = time.perf_counter()
    logs = [one_minute_log(config, world, seed) for seed, (config, world) in enumerate(VEHICLES)]
    bodies = [multipart(log_bytes(log), config) for log, (config, _) in zip(logs, VEHICLES, strict=True)]
    phases: dict[str, Any] = {}
    backend = "postgresql" if pg_unreachable() is None else "sqlite"
    for name in ("steady", "worker_killed"):
        with (
            tempfile.TemporaryDirectory(prefix="vertiakd-scale-") as tmp,
            _registry(Path(tmp)) as registry_url,
            served(
                DEFAULT_BUNDLE,
                Path(tmp),
                keys=KEYS,
                env=SERVER_ENV,
                registry_url=registry_url,
                workers=WORKERS,
            ) as srv,
        ):
            figures = _phase(
                srv.url, srv.keys["scale-vehicles"], bodies, srv.process.pid, name == "worker_killed"
            )
            acknowledged = figures.pop("acknowledged")
            figures["acknowledged"] = len(acknowledged)
            figures["acknowledged_missing_from_registry"] = _missing(
                srv.url, srv.keys["scale-admin"], acknowledged
            )
            phases[name] = figures
    steady = phases["steady"]
    return {
        "registry": backend,
        "workers": WORKERS,
        "clients": CLIENTS,
        "duration_s": DURATION_S,
        "cores": os.cpu_count(),
        "phases": phases,
        "steady_zero_errors": set(steady["statuses"]) == {"201"},
        "killed_no_acknowledged_prior_lost": phases["worker_killed"]["acknowledged_missing_from_registry"]
        == 0,
        "load_average_1m_after": round(os.getloadavg()[0], 2),
        "wall_s": round(time.perf_counter() - began, 1),
    }
