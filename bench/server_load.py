"""``POST /v1/priors`` under load, with and without clients sending the worst-case upload (issue 29,
acceptance: "16 clients sending 200 valid one-minute priors plus, at the same time, 3 clients sending the
worst-case upload: zero 5xx on the valid ones, server peak RSS reported, and the valid priors' p50 and
p99 beside the same run without the bad clients").

The server runs as deployed (``vertiakd keys create``, ``vertiakd serve``: its own process on loopback,
a SQLite registry in a temp folder, the library published and activated over the API, every setting as
shipped, ``OMP_NUM_THREADS=1`` in its environment); the clients are threads of this process, each with
its own connection, sending multipart bodies encoded once beforehand (so that the clients' CPU stays off
the 2 cores the server shares). A fresh server per phase, so each phase's peak RSS is its own:

* ``valid_only``: 16 clients send 200 valid one-minute priors in total (600 transitions at 10 Hz,
  recorded in the simulator by 4 novel vehicles on worlds outside the training set, each with its
  configuration), with a vehicle key;
* ``with_worst_case``: the same, while 3 more clients send the worst-case upload back to back, from
  before the first valid prior until the last one is answered.

The worst-case upload is the one on which the limits let the server do the most work and hold the
most memory: a log of ``MAX_TRANSITIONS`` rows (36,000, one hour at 10 Hz) in the library's patch size
(S = 32 for bundles/quick), so its arrays decompress to ``max_log_bytes`` (181 MiB, the most that
``read_log`` accepts), deflated into a body just under ``MAX_UPLOAD_BYTES`` (64 MiB, so the upload
spills to disk past ``UPLOAD_SPOOL_BYTES``): real simulator rows as far as the body allows, then rows
that stand still on one patch (they compress ~1000x). It comes in two forms, which each bad client
alternates: ``hour`` is valid, so after reading and checking every byte the engine computes a prior
over its 2,247 windows (201: the most CPU and memory a request can cost); ``hour_refused_late`` is the
same log with the last row's time going backwards, refused (422) only by the last check of
``read_log``, after its headers pass and every array is decompressed and checked (the most memory and
reading work an upload can cost without a prior). A log that declares more than the limits, or whose
headers disagree with its data, is refused from its npy headers before any array is decompressed
(tests/server), so it costs less than either.

Figures per phase: the valid priors' latency p50/p90/p99 (ms) and status counts (zero 5xx expected),
the bad uploads' status counts and latency by form, the server's RSS after warm-up (baseline), the
most sampled every 50 ms during the phase and its VmHWM (the process's peak since it started, warm-up
included), and the wall time. Run: ``python -m bench.server_load`` or ``python -m bench server_load``.
"""

from __future__ import annotations

import argparse
import os
import secrets
import tempfile
import threading
import time
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.common import commit
from bench.server import DEFAULT_BUNDLE, Served, _percentiles, served
from server.settings import Settings
from sim.collect import CollectJob, record
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig, preset
from vertiakd.logs import Log, log_bytes, max_log_bytes

VALID_CLIENTS, VALID_PRIORS, BAD_CLIENTS = 16, 200, 3
TRANSITIONS = 600  # one minute at 10 Hz
# Novel vehicles (no training vehicle has these configurations) on worlds outside the training set.
VEHICLES = (("1.7,0.62,0.7", "7:mid"), ("0.8,0.9,1.3", "13:low"), ("1.3,0.45,0.9", "21:mid"),
            ("1.1,0.75,1.6", "17:high"))  # fmt: skip
WARMUP_EACH = 3  # sequential priors per valid log before a phase, not counted
RSS_SAMPLE_S = 0.05
BODY_MARGIN = 4096  # bytes under MAX_UPLOAD_BYTES for the worst-case body
PHASES = ("valid_only", "with_worst_case")
BAD_HEAD_START_S = 1.5  # the worst-case bodies are on their way before the first valid prior


def one_minute_log(config: str, world: str, seed: int) -> Log:
    """A vehicle's one-minute drive (sinusoidal exploration), as ``vertiakd collect`` records it."""
    cfg = preset("quick")
    vehicle = VehicleConfig.parse(config)
    job = CollectJob(
        vehicle, f"load-{seed}", WorldSpec.parse(world), TRANSITIONS / 600, seed, cfg.collect.episode_seconds
    )
    log = record(VehicleSim(vehicle, generate(WorldSpec.parse(world)), cfg.patch), job, cfg.patch)
    return log.select(slice(0, TRANSITIONS))


def multipart(data: bytes, config: str) -> tuple[bytes, str]:
    """A ``POST /v1/priors`` body (``config`` and ``log`` fields) and its Content-Type, encoded once."""
    boundary = f"vertiakd-load-{secrets.token_hex(8)}"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="config"\r\n\r\n{config}\r\n'
        f'--{boundary}\r\nContent-Disposition: form-data; name="log"; filename="log.npz"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head + data + f"\r\n--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def _deflated_npz(log: Log, t: np.ndarray) -> bytes:
    """``log`` as an .npz with every member deflated (level 1), ``t`` in place of its times; members
    written as ``np.savez`` writes them, so only the compression differs from an upload's."""
    import io

    meta = np.frombuffer(log.meta.model_dump_json().encode(), dtype=np.uint8)
    members: dict[str, np.ndarray] = {"metadata": meta, **log.arrays(), "t": t}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in members.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def _hour_rows(logs: list[Log], rows: int, real: int) -> Log:
    """A log of ``rows`` transitions: the first ``real`` cycle through the rows of ``logs``; the rest
    repeat their last row's patches (standing still on one patch), states and controls still cycling."""
    from vertiakd.logs import make_log

    pool = {k: np.concatenate([getattr(lg, k) for lg in logs]) for k in logs[0].arrays()}
    period = len(pool["x"])
    index = np.arange(rows) % period
    arrays = {k: v[index] for k, v in pool.items()}
    for name in ("elev_patch", "rgb_patch"):
        arrays[name][real:] = arrays[name][real - 1]
    arrays["episode"] = np.zeros(rows, np.int32)
    arrays["t"] = (np.arange(rows) * 0.1).astype(np.float32)
    return make_log(logs[0].meta.model_copy(update={"vehicle_id": "worst-case"}), **arrays)


def worst_case_uploads(logs: list[Log], settings: Settings, patch: int) -> dict[str, bytes]:
    """The two forms of the worst-case upload (module docstring): log file bytes, each of which makes a
    multipart body of at most ``max_upload_bytes - BODY_MARGIN``."""
    rows, limit = settings.max_transitions, settings.max_upload_bytes - BODY_MARGIN - 512
    assert logs[0].meta.patch_size == patch
    # Bytes per real row when deflated, from the logs themselves; then shrink until it fits.
    sample = _deflated_npz(logs[0], logs[0].t)
    per_row = len(sample) / len(logs[0])
    real = min(rows, int(limit / per_row))
    while True:
        log = _hour_rows(logs, rows, real)
        data = _deflated_npz(log, log.t)
        if len(data) <= limit:
            break
        real = int(real * limit / len(data) * 0.995)
    late = log.t.copy()
    late[-1] = late[-2]  # time stands still at the very end: the last check of read_log refuses it
    refused = _deflated_npz(log, late)
    assert len(refused) <= limit
    return {"hour": data, "hour_refused_late": refused, "_real_rows": str(real).encode()}


# A vehicle key sends the priors (an admin one publishes); the server with torch on one thread, as
# shipped for a 2-core machine.
LOAD_KEYS = {"load-admin": ("admin",), "load-vehicles": ("vehicle",)}
SERVER_ENV = {"OMP_NUM_THREADS": "1"}


def _status_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process, KiB."""
    out = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                name, value = line.split(":", 1)
                out[name] = int(value.split()[0])
    return out


class RssSampler(threading.Thread):
    """The largest VmRSS of ``pid`` sampled every RSS_SAMPLE_S until stopped."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.peak_kib, self.samples = pid, 0, 0
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.is_set():
            self.peak_kib = max(self.peak_kib, _status_kib(self.pid)["VmRSS"])
            self.samples += 1
            self._stop_event.wait(RSS_SAMPLE_S)

    def stop(self) -> int:
        self._stop_event.set()
        self.join()
        return self.peak_kib


@dataclass
class Tally:
    """Status codes (``"transport"``: no response) and latencies (ms) of answered requests."""

    statuses: Counter[str] = field(default_factory=Counter)
    latency_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def send(self, http: httpx.Client, body: tuple[bytes, str]) -> None:
        content, content_type = body
        start = time.perf_counter()
        try:
            response = http.post("/v1/priors", content=content, headers={"Content-Type": content_type})
        except httpx.TransportError as exc:
            with self.lock:
                self.statuses["transport"] += 1
                self.errors.append(repr(exc))
            return
        ms = (time.perf_counter() - start) * 1e3
        with self.lock:
            self.statuses[str(response.status_code)] += 1
            self.latency_ms.append(ms)
            if response.status_code >= 500 and len(self.errors) < 10:
                self.errors.append(f"{response.status_code}: {response.text[:300]}")

    def figures(self) -> dict[str, Any]:
        out: dict[str, Any] = {"statuses": dict(sorted(self.statuses.items()))}
        if self.latency_ms:
            out["latency_ms"] = _percentiles(self.latency_ms)
        if self.errors:
            out["errors"] = self.errors[:10]
        return out


def _client(url: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=180)


def run_phase(
    server: Served, valid: list[tuple[bytes, str]], bad: dict[str, tuple[bytes, str]] | None
) -> dict[str, Any]:
    """One phase on a warmed-up server: VALID_PRIORS valid priors from VALID_CLIENTS clients, with
    BAD_CLIENTS clients sending ``bad`` (form -> body) back to back meanwhile if given."""
    with _client(server.url, server.keys["load-vehicles"]) as http:
        for body in valid:
            for _ in range(WARMUP_EACH):
                assert (
                    http.post("/v1/priors", content=body[0], headers={"Content-Type": body[1]}).status_code
                    == 201
                )
    pid = server.process.pid
    baseline_kib = _status_kib(pid)["VmRSS"]
    sampler = RssSampler(pid)
    sampler.start()
    tally = Tally()
    bad_tallies = {form: Tally() for form in bad or {}}
    jobs = iter(range(VALID_PRIORS))
    jobs_lock = threading.Lock()
    stop_bad = threading.Event()

    def valid_client() -> None:
        with _client(server.url, server.keys["load-vehicles"]) as http:
            while True:
                with jobs_lock:
                    job = next(jobs, None)
                if job is None:
                    return
                tally.send(http, valid[job % len(valid)])

    def bad_client(i: int) -> None:
        assert bad is not None
        forms = list(bad)
        with _client(server.url, server.keys["load-vehicles"]) as http:
            n = i
            while n == i or not stop_bad.is_set():  # at least one each
                form = forms[n % len(forms)]
                bad_tallies[form].send(http, bad[form])
                n += 1

    start = time.perf_counter()
    bad_threads = [threading.Thread(target=bad_client, args=(i,)) for i in range(BAD_CLIENTS if bad else 0)]
    for thread in bad_threads:
        thread.start()
    if bad:
        time.sleep(BAD_HEAD_START_S)
    valid_start = time.perf_counter()
    valid_threads = [threading.Thread(target=valid_client) for _ in range(VALID_CLIENTS)]
    for thread in valid_threads:
        thread.start()
    for thread in valid_threads:
        thread.join()
    valid_wall = time.perf_counter() - valid_start
    stop_bad.set()
    for thread in bad_threads:
        thread.join()
    wall = time.perf_counter() - start
    peak_kib = sampler.stop()
    hwm = _status_kib(pid)["VmHWM"]
    valid_figures = tally.figures()
    five_xx = sum(n for code, n in tally.statuses.items() if code == "transport" or code.startswith("5"))
    out: dict[str, Any] = {
        "valid": valid_figures,
        "valid_5xx_or_no_response": five_xx,
        "zero_5xx_on_valid": five_xx == 0,
        "valid_requests_per_s": round(VALID_PRIORS / valid_wall, 2),
        "rss_mib": {
            "baseline_after_warmup": round(baseline_kib / 1024, 1),
            "peak_sampled": round(peak_kib / 1024, 1),
            "vmhwm": round(hwm / 1024, 1),
            "samples": sampler.samples,
        },
        "valid_wall_s": round(valid_wall, 1),
        "wall_s": round(wall, 1),
    }
    if bad:
        out["worst_case"] = {form: t.figures() for form, t in bad_tallies.items()}
    return out


def run(bundle_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    began = time.perf_counter()
    bundle_path = Path(bundle_dir or DEFAULT_BUNDLE)
    bundle = Bundle.open(bundle_path)
    patch = preset(bundle.manifest.preset).patch.size
    settings = Settings()  # as shipped, as the server reads them (it sees the same environment)
    load_before = os.getloadavg()[0]
    logs = [one_minute_log(config, world, seed) for seed, (config, world) in enumerate(VEHICLES)]
    valid = [multipart(log_bytes(log), config) for log, (config, _) in zip(logs, VEHICLES, strict=True)]
    uploads = worst_case_uploads(logs, settings, patch)
    real_rows = int(uploads.pop("_real_rows"))
    bad = {form: multipart(data, VEHICLES[0][0]) for form, data in uploads.items()}
    assert all(len(body) <= settings.max_upload_bytes for body, _ in bad.values())

    phases: dict[str, Any] = {}
    for phase in PHASES:
        with (
            tempfile.TemporaryDirectory(prefix="vertiakd-load-") as tmp,
            served(bundle_path, Path(tmp), keys=LOAD_KEYS, env=SERVER_ENV) as srv,
        ):
            phases[phase] = run_phase(srv, valid, bad if phase == "with_worst_case" else None)

    a, b = (phases[p]["valid"].get("latency_ms", {}) for p in PHASES)
    return {
        "bundle_version": bundle.version,
        "commit": commit(Path(__file__).resolve().parents[1]),
        "settings_as_shipped": {
            "torch_threads": settings.torch_threads,
            "prior_slots": settings.prior_slots,
            "max_transitions": settings.max_transitions,
            "max_upload_bytes": settings.max_upload_bytes,
            "upload_spool_bytes": settings.upload_spool_bytes,
            "request_timeout_s": settings.request_timeout_s,
            "server_env": SERVER_ENV,
        },
        "clients": {"valid": VALID_CLIENTS, "valid_priors": VALID_PRIORS, "worst_case": BAD_CLIENTS},
        "valid_log": {
            "transitions": TRANSITIONS,
            "upload_bytes": [len(log_bytes(log)) for log in logs],
            "vehicles": [f"{c} on {w}" for c, w in VEHICLES],
        },
        "worst_case_upload": {
            "transitions": settings.max_transitions,
            "patch_size": patch,
            "real_rows": real_rows,
            "body_bytes": {form: len(body) for form, (body, _) in bad.items()},
            "decompressed_bytes": max_log_bytes(settings.max_transitions, patch) - (1 << 20),
            "forms": {
                "hour": "valid: read, checked, prior over every window (201)",
                "hour_refused_late": "last row's t goes backwards: 422 after every array is read",
            },
        },
        "phases": phases,
        "valid_p50_p99_ms": {p: [x.get("p50"), x.get("p99")] for p, x in zip(PHASES, (a, b), strict=True)},
        "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        "wall_s": round(time.perf_counter() - began, 1),
    }


def table(figures: dict[str, Any]) -> None:
    """The phases side by side (rich)."""
    from rich.console import Console
    from rich.table import Table

    out = Table(
        title="POST /v1/priors: 16 clients x 200 valid one-minute priors, without / with 3 worst-case clients"
    )
    out.add_column("")
    for phase in PHASES:
        out.add_column(phase, justify="right")
    rows: dict[str, list[str]] = {}
    for phase in PHASES:
        f = figures["phases"][phase]
        lat = f["valid"].get("latency_ms", {})
        bad = f.get("worst_case", {})
        cells = {
            "valid p50 / p99 ms": f"{lat.get('p50')} / {lat.get('p99')}",
            "valid statuses": ", ".join(f"{k}: {v}" for k, v in f["valid"]["statuses"].items()),
            "valid 5xx": str(f["valid_5xx_or_no_response"]),
            "valid priors/s": str(f["valid_requests_per_s"]),
            "worst-case statuses": "; ".join(
                f"{form} " + ", ".join(f"{k}: {v}" for k, v in t["statuses"].items())
                for form, t in bad.items()
            )
            or "-",
            "RSS baseline / peak / VmHWM MiB": "{baseline_after_warmup} / {peak_sampled} / {vmhwm}".format(
                **f["rss_mib"]
            ),
            "wall s": str(f["wall_s"]),
        }
        for name, cell in cells.items():
            rows.setdefault(name, []).append(cell)
    for name, cells in rows.items():
        out.add_row(name, *cells)
    Console().print(out)


if __name__ == "__main__":
    import json

    from bench.common import write

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help=f"bundle directory (default: {DEFAULT_BUNDLE})")
    figures = run(parser.parse_args().bundle)
    print(json.dumps(figures, indent=2))
    table(figures)
    print(f"wrote {write('server_load', figures)}")
