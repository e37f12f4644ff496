"""``vertiakd serve --workers 2`` on one registry (SQLite, and PostgreSQL where it answers): an activation
made through one worker is what every worker serves within the settings' ``active_check_s``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from client.sdk import FleetClient
from fleet_registry import open_registry
from tests.pg import registry_url
from vertiakd.experiments.demo import COMMITTED_BUNDLE
from vertiakd.experiments.processes import free_port, stop, wait_listening

ACTIVE_CHECK_S = 1.0  # s, the servers' setting in this test
MARGIN_S = 2.0  # s beyond it for the load of the new library on a busy machine (measured lag: under 1 s)


@pytest.mark.system
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_every_worker_serves_an_activation_within_the_check_period(backend, tmp_path, tiny_library):
    with registry_url(backend, tmp_path) as url:
        artifacts = tmp_path / "artifacts"
        with open_registry(url, artifacts) as registry:
            _, key = registry.create_api_key("admin", ["admin"])
        port, log = free_port(), tmp_path / "server.log"
        command = [str(Path(sys.executable).with_name("vertiakd")), "serve", "--port", str(port)]
        command += ["--workers", "2", "--registry-url", url, "--artifacts", str(artifacts)]
        env = os.environ | {"VERTIAKD_ACTIVE_CHECK_S": str(ACTIVE_CHECK_S), "VERTIAKD_TORCH_THREADS": "1"}
        with log.open("wb") as out:
            proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env)
        try:
            wait_listening(proc, port, log, 90)
            base = f"http://127.0.0.1:{port}"
            with FleetClient(base, key) as admin:
                first = admin.publish(tiny_library[1], activate=True).library.version
                second = admin.publish(COMMITTED_BUNDLE).library.version
                _wait_all_serve(base, first, 30.0)  # both workers loaded the first library
                admin.set_active(second)
            switched = time.monotonic()
            lag = _wait_all_serve(base, second, ACTIVE_CHECK_S + MARGIN_S) - switched
            print(f"{backend}: every worker served the new library {lag:.2f} s after the activation")
            assert lag <= ACTIVE_CHECK_S + MARGIN_S
        finally:
            stop(proc)
        assert "Traceback" not in log.read_text(), log.read_text()


def _wait_all_serve(base: str, version: str, within_s: float) -> float:
    """Poll /readyz on fresh connections (the kernel hands them to either worker) until 30 answers in a
    row name ``version``; returns when the first of those came; fails after ``within_s`` s plus the run."""
    deadline, streak, since = time.monotonic() + within_s, 0, 0.0
    while streak < 30:
        answer = httpx.get(f"{base}/readyz").json()
        if answer.get("library_version") == version:
            since, streak = (time.monotonic() if streak == 0 else since), streak + 1
        else:
            streak = 0
            assert time.monotonic() < deadline, f"a worker still served {answer} after {within_s} s"
        time.sleep(0.02)
    return since
