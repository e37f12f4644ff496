"""``POST /v1/priors`` end to end over real HTTP: the fleet server as deployed (``vertiakd serve``, its
own process, loopback) and httpx clients in this process, with a novel vehicle's one-minute log (600
transitions, recorded in the simulator) on the quick preset.

Figures: latency p50/p90/p99 with one client (targets: p50 <= 30 ms, p99 <= 100 ms), requests per
second with 1, 8 and 32 concurrent clients, the engine's own time (the server's
``vertiakd_prior_compute_seconds``, whose difference from the end-to-end mean is the share of HTTP,
upload, parsing and the registry), that share split by the server's ``vertiakd_prior_phase_seconds``,
and the same prior computed in this process.

The library is ``--bundle DIR`` (``python -m bench.server --bundle DIR``) or ``$VERTIAKD_BENCH_BUNDLE``,
by default the committed quick bundle (``bundles/quick``, what ``make demo`` serves), so ``make bench``
runs on a fresh clone.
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
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch
from prometheus_client.parser import text_string_to_metric_families

from client.sdk import FleetClient
from fleet_registry import open_registry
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
SEQUENTIAL = 100  # requests for the one-client latency figures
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


def _wait_ready(url: str, process: subprocess.Popen[bytes], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with status {process.returncode}")
        try:
            if httpx.get(f"{url}/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.25)
    raise RuntimeError(f"the server was not ready within {timeout_s:g} s")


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

    with tempfile.TemporaryDirectory(prefix="vertiakd-bench-") as tmp:
        registry_url = f"sqlite:///{tmp}/registry.db"
        with open_registry(registry_url, Path(tmp) / "artifacts") as registry:
            registry.publish_library(bundle_path, activate=True)
            _, key = registry.create_api_key("bench", ["vehicle"])
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        command = [str(Path(sys.executable).parent / "vertiakd"), "serve", "--port", str(port)]
        command += [
            "--registry-url",
            registry_url,
            "--artifacts",
            f"{tmp}/artifacts",
            "--log-level",
            "warning",
        ]
        server = subprocess.Popen(command, cwd=tmp)
        try:
            _wait_ready(url, server)
            with FleetClient(url, key, timeout=120) as fleet:
                for _ in range(WARMUP):
                    fleet.request_prior(data)
                server_before = _server_seconds(url)
                sequential = []
                for _ in range(SEQUENTIAL):
                    start = time.perf_counter()
                    fleet.request_prior(data)
                    sequential.append((time.perf_counter() - start) * 1e3)
                server_after = _server_seconds(url)
            throughput = {str(n): _throughput(url, key, data, n) for n in CONCURRENCY}
        finally:
            server.terminate()
            server.wait(timeout=30)

    phase_ms = {}
    for phase, after in server_after.items():
        total, count = after - server_before[phase]
        phase_ms[phase] = round(total / count * 1e3, 2)
    engine_ms = phase_ms["engine"]
    latency = _percentiles(sequential)
    return {
        "bundle_version": bundle.version,
        "preset": bundle.manifest.preset,
        "log": {
            "transitions": len(log),
            "upload_bytes": len(data),
            "vehicle": NOVEL_VEHICLE,
            "world": NOVEL_WORLD,
        },
        "latency_ms": latency,
        "server_engine_ms_mean": round(engine_ms, 1),
        "in_process_engine_ms": _percentiles(in_process),
        # Upload, parsing, auth, registry and HTTP: end to end minus the engine, over the same requests.
        "overhead_ms_mean": round(latency["mean"] - engine_ms, 1),
        # Where the server spent a request, as its metrics time it (upload: arrival to the handler, the
        # body and the multipart parse); the rest of the end-to-end mean is the client, the connection
        # and the response.
        "server_phase_ms_mean": phase_ms,
        "outside_the_server_phases_ms_mean": round(latency["mean"] - sum(phase_ms.values()), 1),
        "throughput": throughput,
        "targets_ms": {"p50": TARGET_P50_MS, "p99": TARGET_P99_MS},
        "meets_targets": latency["p50"] <= TARGET_P50_MS and latency["p99"] <= TARGET_P99_MS,
        "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }


if __name__ == "__main__":
    import json

    from bench.common import write

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help=f"bundle directory (default: ${BUNDLE_ENV} or {DEFAULT_BUNDLE})")
    figures = run(parser.parse_args().bundle)
    print(json.dumps(figures, indent=2))
    print(f"wrote {write('server', figures)}")
