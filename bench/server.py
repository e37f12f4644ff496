"""``POST /v1/priors`` end to end over real HTTP: the fleet server as deployed (``vertiakd serve``, its
own process, loopback) and httpx clients in this process, with a novel vehicle's one-minute log (600
transitions, recorded in the simulator) on the quick preset.

Figures: latency p50/p90/p99 with one client over 5 rounds of 100 requests, and each round's p50
(targets: p50 <= 30 ms, p99 <= 100 ms), requests per
second with 1, 8 and 32 concurrent clients, the engine's own time (the server's
``vertiakd_prior_compute_seconds``, whose difference from the end-to-end mean is the share of HTTP,
upload, parsing and the registry), that share split by the server's ``vertiakd_prior_phase_seconds``,
and the same prior computed in this process.

The library is ``--bundle DIR`` (``python -m bench.server --bundle DIR``) or ``$VERTIAKD_BENCH_BUNDLE``,
by default the committed quick bundle (``bundles/quick``, what ``make demo`` serves), so ``make bench``
runs on a fresh clone.

With ``$VERTIAKD_BENCH_BASELINE`` set to a checkout of another commit (``git worktree add /tmp/base
COMMIT``), a second server runs that tree's code on the same library, and the one-client requests
alternate between the two servers: the figures add the baseline's latency and phases and the median
of the paired per-request ratios, a comparison that holds on a machine whose speed drifts by 1.5x
within an hour. The throughput runs go to one server at a time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch
from prometheus_client.parser import text_string_to_metric_families

from bench.common import BASELINE_ENV, commit
from client.sdk import FleetClient
from server.settings import Settings
from sim.collect import CollectJob, record
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig, preset
from vertiakd.experiments.demo import COMMITTED_BUNDLE
from vertiakd.experiments.processes import free_port
from vertiakd.heap import retain_heap
from vertiakd.logs import Log, log_bytes
from vertiakd.prior import PriorEngine

BUNDLE_ENV = "VERTIAKD_BENCH_BUNDLE"
DEFAULT_BUNDLE = COMMITTED_BUNDLE
TRANSITIONS = 600  # one minute at 10 Hz
NOVEL_VEHICLE = "1.7,0.62,0.7"  # heavy, slippery, soft: no training vehicle has this configuration
NOVEL_WORLD = "7:mid"
WARMUP = 5
SEQUENTIAL = 100  # requests per round for the one-client latency figures
# This machine's speed moves by 1.3x between runs a minute apart (p50 25.7-34.3 ms in six runs of one
# round): rounds spread over half a minute, with idle gaps between them, and their p50s are reported.
ROUNDS, ROUND_GAP_S = 5, 3.0
CONCURRENCY = (1, 8, 32)
PER_CLIENT = 4  # requests each client sends in the throughput runs
TARGET_P50_MS, TARGET_P99_MS = 30.0, 100.0


def novel_log() -> Log:
    """A novel vehicle's one-minute drive (sinusoidal exploration) on a world outside the training set."""
    cfg = preset("quick")
    world = generate(WorldSpec.parse(NOVEL_WORLD))
    vehicle = VehicleConfig.parse(NOVEL_VEHICLE)
    job = CollectJob(vehicle, "bench-novel", world.spec, TRANSITIONS / 600, 0, cfg.collect.episode_seconds)
    log = record(VehicleSim(vehicle, world, cfg.patch), job, cfg.patch)
    return log.select(slice(0, TRANSITIONS))


def _wait_for(url: str, probe: str, process: subprocess.Popen[bytes], timeout_s: float = 120.0) -> None:
    """Until ``probe`` (``/healthz``: the process answers; ``/readyz``: a library is loaded) answers 200."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with status {process.returncode}")
        try:
            if httpx.get(f"{url}{probe}").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.25)
    raise RuntimeError(f"the server did not answer {probe} with 200 within {timeout_s:g} s")


@dataclass
class Served:
    url: str
    keys: dict[str, str]  # name -> the key created under it
    process: subprocess.Popen[bytes]


BENCH_KEYS = {"bench": ("admin", "vehicle")}


@contextmanager
def served(
    bundle_path: Path,
    tmp: Path,
    tree: Path | None = None,
    keys: dict[str, tuple[str, ...]] = BENCH_KEYS,
    env: dict[str, str] | None = None,
    registry_url: str | None = None,
    workers: int = 1,
) -> Iterator[Served]:
    """A fleet server deployed as a user would (`vertiakd keys create`, `vertiakd serve`, a publish over
    the API) from ``tree``'s code (None: this checkout), on a free loopback port over its own SQLite
    registry under ``tmp`` (or ``registry_url``), with ``workers`` processes and ``bundle_path`` active.
    ``keys``: name -> scopes of each key to create (the first with the admin scope publishes); ``env``:
    variables added to the server's environment."""
    if tree is None:
        command, base = [str(Path(sys.executable).parent / "vertiakd")], dict(os.environ)
    else:  # -P: the current folder must not shadow the other tree's packages
        command = [sys.executable, "-P", "-c", "from vertiakd.cli import main; main()"]
        base = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    environment = {**base, **(env or {})}
    db = registry_url or f"sqlite:///{tmp}/registry.db"
    registry = ["--registry-url", db, "--artifacts", f"{tmp}/artifacts"]

    def create(name: str, scopes: tuple[str, ...]) -> str:
        flags = [arg for scope in scopes for arg in ("--scope", scope)]
        created = subprocess.run(
            [*command, "keys", "create", "--name", name, *flags, *registry],
            env=environment, cwd=tmp, capture_output=True, text=True, check=True,
        )  # fmt: skip
        return created.stdout.strip().splitlines()[-1]  # printed once, on its last line

    made = {name: create(name, scopes) for name, scopes in keys.items()}
    admin = made[next(name for name, scopes in keys.items() if "admin" in scopes)]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [
            *command,
            "serve",
            "--port",
            str(port),
            "--workers",
            str(workers),
            *registry,
            "--log-level",
            "warning",
        ],
        env=environment,
        cwd=tmp,
    )
    try:
        _wait_for(url, "/healthz", server)
        with FleetClient(url, admin, timeout=120) as fleet:
            fleet.publish(bundle_path, activate=True)
        _wait_for(url, "/readyz", server)
        yield Served(url, made, server)
    finally:
        server.terminate()
        server.wait(timeout=60)


def _percentiles(ms: list[float]) -> dict[str, float]:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {
        "p50": round(float(p50), 1),
        "p90": round(float(p90), 1),
        "p99": round(float(p99), 1),
        "mean": round(statistics.fmean(ms), 1),
        "n": len(ms),
    }


def _throughput(url: str, key: str, data: bytes, clients: int) -> dict[str, float]:
    """Requests per second with ``clients`` threads, each with its own connection, sending PER_CLIENT."""
    errors: list[str] = []
    latencies: list[float] = []
    barrier = threading.Barrier(clients + 1)

    def client() -> None:
        with FleetClient(url, key, timeout=120) as fleet:
            barrier.wait()
            for _ in range(PER_CLIENT):
                start = time.perf_counter()
                try:
                    fleet.request_prior(data)
                except Exception as exc:  # counted, not raised: the figure is how many succeed
                    errors.append(repr(exc))
                latencies.append((time.perf_counter() - start) * 1e3)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for thread in threads:
        thread.start()
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - start
    done = clients * PER_CLIENT - len(errors)
    return {
        "requests": clients * PER_CLIENT,
        "errors": len(errors),
        "requests_per_s": round(done / wall, 2),
        "latency_p50_ms": round(float(np.percentile(latencies, 50)), 1),
    }


def _server_seconds(url: str) -> dict[str, np.ndarray]:
    """Per phase of a prior request (``engine`` and the phases of ``vertiakd_prior_phase_seconds``),
    [sum, count] of the server's histograms."""
    totals: dict[str, np.ndarray] = {}
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics").text):
        for s in family.samples:
            if s.name.startswith("vertiakd_prior_compute_seconds_"):
                phase = "engine"
            elif s.name.startswith("vertiakd_prior_phase_seconds_"):
                phase = s.labels["phase"]
            else:
                continue
            for i, suffix in enumerate(("_sum", "_count")):
                if s.name.endswith(suffix):
                    totals.setdefault(phase, np.zeros(2))[i] = s.value
    return totals


def run(bundle_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    bundle_path = Path(bundle_dir or os.environ.get(BUNDLE_ENV) or DEFAULT_BUNDLE)
    if not bundle_path.is_dir():
        raise SystemExit(
            f"no bundle at {bundle_path}: train one (`vertiakd train`) or pass --bundle DIR / ${BUNDLE_ENV}"
        )
    bundle = Bundle.open(bundle_path)
    load_before = os.getloadavg()[0]  # other work on the machine inflates every figure: say how much
    log = novel_log()
    data = log_bytes(log)

    # As the server computes each prior: its threads, its heap setting.
    settings = Settings()
    torch.set_num_threads(settings.torch_threads)
    if settings.retain_heap:
        retain_heap()
    engine = PriorEngine.from_bundle(bundle)
    engine.prior(log)
    in_process = []
    for _ in range(20):
        start = time.perf_counter()
        engine.prior(log)
        in_process.append((time.perf_counter() - start) * 1e3)

    baseline = os.environ.get(BASELINE_ENV)
    trees: dict[str, Path | None] = {"this tree": None} | ({"baseline": Path(baseline)} if baseline else {})
    with ExitStack() as stack:
        urls = {}
        for name, tree in trees.items():
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="vertiakd-bench-")))
            srv = stack.enter_context(served(bundle_path, tmp, tree))
            urls[name] = (srv.url, srv.keys["bench"])
        clients = {
            name: stack.enter_context(FleetClient(url, key, timeout=120)) for name, (url, key) in urls.items()
        }
        for fleet in clients.values():
            for _ in range(WARMUP):
                fleet.request_prior(data)
        server_before = {name: _server_seconds(url) for name, (url, _) in urls.items()}
        times: dict[str, list[float]] = {name: [] for name in clients}
        round_p50: dict[str, list[float]] = {name: [] for name in clients}
        order = list(clients.items())
        for round_ in range(ROUNDS):
            if round_:
                time.sleep(ROUND_GAP_S)
            for _ in range(SEQUENTIAL):
                # Alternating, and which tree goes first too: both see the same moments of the machine.
                order.reverse()
                for name, fleet in order:
                    start = time.perf_counter()
                    fleet.request_prior(data)
                    times[name].append((time.perf_counter() - start) * 1e3)
            for name in clients:
                round_p50[name].append(round(statistics.median(times[name][-SEQUENTIAL:]), 1))
        server_after = {name: _server_seconds(url) for name, (url, _) in urls.items()}
        throughput = {
            name: {str(n): _throughput(url, key, data, n) for n in CONCURRENCY}
            for name, (url, key) in urls.items()
        }

    def phases(name: str) -> dict[str, float]:
        out = {}
        for phase, after in server_after[name].items():
            total, count = after - server_before[name][phase]
            out[phase] = round(total / count * 1e3, 2)
        return out

    phase_ms = phases("this tree")
    engine_ms = phase_ms["engine"]
    sequential = times["this tree"]
    latency = _percentiles(sequential)
    figures: dict[str, Any] = {
        "bundle_version": bundle.version,
        "commit": commit(Path(__file__).resolve().parents[1]),
        "preset": bundle.manifest.preset,
        "log": {
            "transitions": len(log),
            "upload_bytes": len(data),
            "vehicle": NOVEL_VEHICLE,
            "world": NOVEL_WORLD,
        },
        "latency_ms": latency,
        "rounds": {"requests_each": SEQUENTIAL, "gap_s": ROUND_GAP_S, "p50_ms": round_p50["this tree"]},
        "server_engine_ms_mean": round(engine_ms, 1),
        "in_process_engine_ms": _percentiles(in_process),
        # Upload, parsing, auth, registry and HTTP: end to end minus the engine, over the same requests.
        "overhead_ms_mean": round(latency["mean"] - engine_ms, 1),
        # Where the server spent a request, as its metrics time it (upload: arrival to the handler, the
        # body and the multipart parse); the rest of the end-to-end mean is the client, the connection
        # and the response.
        "server_phase_ms_mean": phase_ms,
        "outside_the_server_phases_ms_mean": round(latency["mean"] - sum(phase_ms.values()), 1),
        "throughput": throughput["this tree"],
        "targets_ms": {"p50": TARGET_P50_MS, "p99": TARGET_P99_MS},
        "meets_targets": latency["p50"] <= TARGET_P50_MS and latency["p99"] <= TARGET_P99_MS,
        "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }
    if baseline:
        base = times["baseline"]
        ratios = np.array(sequential) / np.array(base)
        figures["baseline"] = {
            "commit": commit(Path(baseline)),
            "latency_ms": _percentiles(base),
            "round_p50_ms": round_p50["baseline"],
            "server_phase_ms_mean": phases("baseline"),
            "throughput": throughput["baseline"],
        }
        # Pair i: the two trees' i-th requests, sent back to back.
        figures["paired_ratio_this_to_baseline"] = {
            "median": round(float(np.median(ratios)), 3),
            "this_tree_faster_in": f"{int((ratios < 1).sum())} of {len(ratios)} pairs",
        }
    return figures


if __name__ == "__main__":
    import json

    from bench.common import write

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help=f"bundle directory (default: ${BUNDLE_ENV} or {DEFAULT_BUNDLE})")
    figures = run(parser.parse_args().bundle)
    print(json.dumps(figures, indent=2))
    print(f"wrote {write('server', figures)}")
