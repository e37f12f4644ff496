"""Schemathesis against the fleet server's OpenAPI (issue 29): ``make fuzz``, or
``python -m bench.fuzz_api [--examples N] [--seed S]``.

A real server (uvicorn on a free loopback port) over a throwaway SQLite registry, with the committed
quick library (``bundles/quick``) published and active, one vehicle registered with its configuration
and one prior recorded for it, so that list and read routes answer bodies and ids to reuse. Schemathesis
(its CLI, in a subprocess) runs every phase (examples, coverage, fuzzing, stateful) once with an admin
key and once with a vehicle key, with the checks in ``CHECKS``. The summary goes to stdout and
``bench/results/fuzz.json``: cases per key and per operation (method and path template; the coverage
phase also sends undocumented methods, counted under their own method), the status codes seen, and
every failure. Exit status 1 on any failure, any 5xx, or fewer than ``MIN_CASES`` cases in total.

What the schema cannot describe (nothing is excluded from the checks for it, but the fuzzing cannot
get past it):

- the request bodies of ``POST /v1/priors`` (``log``: an npz log) and ``POST /v1/libraries``
  (``bundle``: a tar): the schema says "binary string", so every generated file is refused (422) and
  only the refusals, the form fields and auth are exercised there, never a computed prior or a publish;
- the body of ``GET /v1/libraries/{version}/bundle`` (``application/x-tar``) and of ``GET /metrics``
  (Prometheus text): no schema, so content type and status are checked, the body is not.

Schemathesis first probes whether the server takes control characters in headers: uvicorn logs
"Invalid HTTP request received" for those, which is its answer (400), not a failure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx

RESULTS = Path(__file__).parent / "results" / "fuzz.json"
REPO = Path(__file__).resolve().parents[1]
CHECKS = (
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_headers_conformance",
    "response_schema_conformance",
    # A 405 for an undocumented method carries Allow; an OPTIONS answer's Allow lists every documented
    # method of the path (Starlette's named only the first route's).
    "unsupported_method",
    "allow_header_conformance",
)
MIN_CASES = 2000
NOT_DESCRIBED = {
    "POST /v1/priors": "request field `log` is an npz file (schema: binary string): generated files are "
    "all refused with 422, so no prior is computed from a fuzzed request",
    "POST /v1/libraries": "request field `bundle` is a tar (schema: binary string): generated files are "
    "all refused with 422, so nothing is published from a fuzzed request",
    "GET /v1/libraries/{version}/bundle": "200 body is an application/x-tar archive: no schema, its "
    "content type and headers are checked, not its bytes",
    "GET /metrics": "200 body is Prometheus text: no schema, its content type is checked",
}


def _seeded_server(root: Path) -> tuple[Any, Any, dict[str, str], dict[str, str]]:
    """(server, registry, keys by role, seeded ids): the server is running."""
    from fleet_registry import open_registry
    from server.app import create_app
    from server.settings import Settings
    from tests.fleet_server_fixtures import LocalServer, make_test_log, post_prior
    from vertiakd.experiments.demo import COMMITTED_BUNDLE

    settings = Settings(
        registry_url=f"sqlite:///{root}/registry.db",
        artifact_dir=root / "artifacts",
        torch_threads=1,
        prior_slots=1,
        active_check_s=0.0,
        log_level="warning",
    )
    registry = open_registry(settings.registry_url, settings.artifact_dir)
    keys = {}
    for role in ("admin", "vehicle"):
        _id, keys[role] = registry.create_api_key(f"fuzz-{role}", [role])
    library = registry.publish_library(COMMITTED_BUNDLE, activate=True).library
    server = LocalServer(create_app(settings)).__enter__()

    with httpx.Client(base_url=server.url, headers={"X-API-Key": keys["vehicle"]}, timeout=60) as client:
        vehicle = {
            "id": "fuzz-rover",
            "name": "seeded",
            "configuration": {"mass_scale": 1.0, "tire_friction": 0.8, "spring_scale": 1.2},
        }
        client.post("/v1/vehicles", json=vehicle).raise_for_status()
        prior = post_prior(client, make_test_log(600, patch=32), vehicle_id=vehicle["id"])
        prior.raise_for_status()
    seeded = {"library": library.version, "vehicle": vehicle["id"], "prior": prior.json()["request_id"]}
    return server, registry, keys, seeded


def _run_schemathesis(url: str, key: str, examples: int, seed: int, report: Path) -> tuple[int, float]:
    command = [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "run",
        f"{url}/openapi.json",
        "--header",
        f"X-API-Key: {key}",
        "--checks",
        ",".join(CHECKS),
        "--max-examples",
        str(examples),
        "--seed",
        str(seed),
        "--workers",
        "1",
        "--generation-database",
        "none",
        "--no-color",
        "--report",
        "ndjson,json",
        "--report-dir",
        str(report),
    ]
    start = time.perf_counter()
    # In the report folder: schemathesis keeps a cache (.schemathesis/) in its working directory.
    done = subprocess.run(command, cwd=report, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    (report / "output.txt").write_text(done.stdout + done.stderr)
    return done.returncode, seconds


def _summarise(report: Path, documented: dict[str, set[str]]) -> dict[str, Any]:
    """Cases, statuses and failures per operation from schemathesis's NDJSON events. ``documented``:
    the methods of each path template in the OpenAPI, which the ``Allow`` of every 405 must list
    exactly (schemathesis's own checks pass an empty or partial one)."""
    cases: Counter[str] = Counter()
    statuses: dict[str, Counter[str]] = defaultdict(Counter)
    failures: list[dict[str, Any]] = []
    phases: Counter[str] = Counter()
    (ndjson,) = report.glob("ndjson-*.ndjson")
    for line in ndjson.read_text().splitlines():
        event = json.loads(line).get("ScenarioFinished")
        if event is None:
            continue
        recorder = event["recorder"]
        interactions = recorder.get("interactions", {})
        for case_id, case in recorder.get("cases", {}).items():
            value = case["value"]
            operation = f"{value['method']} {value['path']}"
            cases[operation] += 1
            phases[event["phase"]] += 1
            response = (interactions.get(case_id) or {}).get("response")
            status = str(response["status_code"]) if response else "no response"
            statuses[operation][status] += 1
            if status == "405":
                allow = ",".join(response["headers"].get("allow", []))
                listed = {m.strip().upper() for m in allow.split(",") if m.strip()} - {"HEAD", "OPTIONS"}
                if listed != documented[value["path"]]:
                    failures.append(
                        {
                            "operation": operation,
                            "phase": event["phase"],
                            "check": "allow_lists_every_documented_method",
                            "status": status,
                            "case": case_id,
                            "allow": allow,
                            "documented": sorted(documented[value["path"]]),
                        }
                    )
            for check in recorder.get("checks", {}).get(case_id, []):
                if check["status"] == "failure":
                    failures.append(
                        {
                            "operation": operation,
                            "phase": event["phase"],
                            "check": check["name"],
                            "status": status,
                            "case": case_id,
                            "request": (interactions.get(case_id) or {}).get("request", {}).get("uri"),
                        }
                    )
    (summary_path,) = report.glob("json-*.json")
    summary = json.loads(summary_path.read_text())
    server_errors = sum(n for s in statuses.values() for code, n in s.items() if code.startswith("5"))
    return {
        "cases": sum(cases.values()),
        "cases_by_phase": dict(phases),
        "server_errors": server_errors,
        "failures": failures,
        "failure_groups": summary["failures"],
        "errors": summary["errors"],
        "warnings": summary["warnings"],
        "operations": {
            op: {"cases": cases[op], "statuses": dict(sorted(statuses[op].items()))} for op in sorted(cases)
        },
    }


def run(examples: int = 100, seed: int = 0) -> dict[str, Any]:
    from schemathesis import SCHEMATHESIS_VERSION

    with tempfile.TemporaryDirectory(prefix="vertiakd-fuzz-") as tmp:
        root = Path(tmp)
        server, registry, keys, seeded = _seeded_server(root)
        try:
            paths = httpx.get(f"{server.url}/openapi.json").json()["paths"]
            documented = {path: {m.upper() for m in methods} for path, methods in paths.items()}
            by_key = {}
            for role in ("admin", "vehicle"):
                report = root / f"report-{role}"
                report.mkdir()
                code, seconds = _run_schemathesis(server.url, keys[role], examples, seed, report)
                summary = _summarise(report, documented)
                by_key[role] = {"exit_code": code, "seconds": round(seconds, 1), **summary}
                if code not in (0, 1):  # 1: failures found; anything else: schemathesis itself failed
                    sys.stderr.write((report / "output.txt").read_text())
        finally:
            server.__exit__()
            registry.close()
    total = sum(k["cases"] for k in by_key.values())
    ok = (
        total >= MIN_CASES
        and all(k["exit_code"] == 0 and not k["failures"] and not k["server_errors"] for k in by_key.values())
        and not any(k["errors"] for k in by_key.values())
    )
    return {
        "schemathesis": SCHEMATHESIS_VERSION,
        "max_examples_per_operation": examples,
        "seed": seed,
        "checks": list(CHECKS),
        "seeded": seeded,
        "not_described_by_schema": NOT_DESCRIBED,
        "excluded_checks": {},
        "cases_total": total,
        "cases_by_key": {role: k["cases"] for role, k in by_key.items()},
        "server_errors_total": sum(k["server_errors"] for k in by_key.values()),
        "failures_total": sum(len(k["failures"]) for k in by_key.values()),
        "ok": ok,
        "keys": by_key,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=100, help="schemathesis --max-examples per operation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    figures = run(args.examples, args.seed)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    payload = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "commit": commit.stdout.strip()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**payload, **figures}, indent=2) + "\n")
    print(f"schemathesis {figures['schemathesis']}, checks: {', '.join(figures['checks'])}")
    for role, k in figures["keys"].items():
        print(
            f"{role:>8} key: {k['cases']} cases in {k['seconds']} s {k['cases_by_phase']}, "
            f"{k['server_errors']} 5xx, {len(k['failures'])} failing cases, exit {k['exit_code']}"
        )
        for group in k["failure_groups"]:
            where = ", ".join(group["operations"])
            print(f"          {group['code']} {group['title']} x{group['count']}: {where}")
        for error in k["errors"]:
            print(f"          error: {error['title']} x{error['count']}")
    verdict = "ok" if figures["ok"] else "FAILED"
    print(f"   total: {figures['cases_total']} cases (at least {MIN_CASES}), {verdict}")
    for failure in [f for k in figures["keys"].values() for f in k["failures"]][:20]:
        print(f"   failure: {failure}")
    print(f"wrote {args.out}")
    raise SystemExit(0 if figures["ok"] else 1)


if __name__ == "__main__":
    main()
