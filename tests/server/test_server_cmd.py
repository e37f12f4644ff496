"""``vertiakd serve``, ``publish`` and ``prior`` as a user runs them: the CLI against a live server,
and ``serve`` as a real process."""

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from tests.fleet_server_fixtures import make_test_log
from vertiakd.api import PriorResponse
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.cli.server_cmd import OMP_SPINCOUNT
from vertiakd.logs import write_log

runner = CliRunner()


def test_publish_then_prior(make_fleet, tmp_path):
    fleet = make_fleet(active=False, socket=True)
    version = Bundle.open(fleet.bundles[0]).version
    server = ["--server", fleet.url]
    published = runner.invoke(
        app,
        ["publish", str(fleet.bundles[0]), *server, "--activate"],
        env={"VERTIAKD_API_KEY": fleet.keys["admin"]},
    )
    assert published.exit_code == 0, published.output
    assert f"published: library {version}" in published.output and "active: yes" in published.output
    # The key may come from a file instead (a container's secret).
    secret = tmp_path / "admin.key"
    secret.write_text(fleet.keys["admin"] + "\n")
    from_file = {"VERTIAKD_API_KEY": "", "VERTIAKD_API_KEY_FILE": str(secret)}
    again = runner.invoke(app, ["publish", str(fleet.bundles[0]), *server], env=from_file)
    assert again.exit_code == 0 and "already published" in again.output

    log = write_log(tmp_path / "novel.npz", make_test_log(128))
    vehicle = {"VERTIAKD_API_KEY": fleet.keys["vehicle"]}
    shown = runner.invoke(app, ["prior", str(log), *server, "--config", "1.2,0.7,1.1"], env=vehicle)
    assert shown.exit_code == 0, shown.output
    text = " ".join(shown.output.split())  # rich wraps at the terminal's width
    assert f"library {version[:12]}" in text
    assert "conditional on [1.2, 0.7, 1.1] (from the request)" in text
    assert "alpha_prior = [" in text and "retained" in text
    as_json = runner.invoke(
        app, ["prior", str(log), "--json"], env={**vehicle, "VERTIAKD_SERVER_URL": fleet.url}
    )
    body = PriorResponse.model_validate_json(as_json.output)
    # The OOD line says what the score is: the nearest descriptor's SWD over the fleet's threshold.
    nearest = min(d.swd for d in body.descriptors)
    assert body.ood_score == pytest.approx(nearest / body.ood_threshold, rel=1e-9)
    ood_line = r"OOD score ([\d.]+) = nearest-descriptor SWD ([\d.]+) / the fleet's threshold ([\d.]+)"
    line = re.search(ood_line, text)
    assert line is not None, text
    score, swd, threshold = map(float, line.groups())
    assert score == pytest.approx(swd / threshold, rel=0.01)
    assert body.library_version == version and not body.conditional
    assert fleet.registry.get_prior(body.request_id).requested_by == "test-vehicle"


@pytest.mark.slow
def test_cli_errors_are_one_line_and_an_exit_status(make_fleet, tmp_path):
    fleet = make_fleet(socket=True)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a log")
    vehicle = {"VERTIAKD_API_KEY": fleet.keys["vehicle"]}
    refused = runner.invoke(app, ["prior", str(bad), "--server", fleet.url], env=vehicle)
    assert refused.exit_code == 1 and "error: 422 invalid_log (log):" in refused.output
    forbidden = runner.invoke(app, ["publish", str(fleet.bundles[1]), "--server", fleet.url], env=vehicle)
    assert forbidden.exit_code == 1 and "403 forbidden" in forbidden.output
    no_key = runner.invoke(app, ["prior", str(bad), "--server", fleet.url], env={"VERTIAKD_API_KEY": ""})
    assert no_key.exit_code == 2 and "set VERTIAKD_API_KEY" in no_key.output
    missing = {"VERTIAKD_API_KEY": "", "VERTIAKD_API_KEY_FILE": str(tmp_path / "absent.key")}
    no_file = runner.invoke(app, ["prior", str(bad), "--server", fleet.url], env=missing)
    assert no_file.exit_code == 2 and "VERTIAKD_API_KEY_FILE: cannot read" in no_file.output
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{sock.getsockname()[1]}"  # bound, never listening
        unreachable = runner.invoke(app, ["prior", str(bad), "--server", closed], env=vehicle)
    assert unreachable.exit_code == 2 and "cannot reach the fleet server" in unreachable.output


@pytest.mark.slow
def test_serve_runs_the_server(tmp_path):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    vertiakd = Path(sys.executable).parent / "vertiakd"  # the installed console script
    command = [
        str(vertiakd), "serve", "--port", str(port),
        "--registry-url", f"sqlite:///{tmp_path}/registry.db", "--artifacts", str(tmp_path / "artifacts"),
    ]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"} | {"PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(command, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                ready = httpx.get(f"http://127.0.0.1:{port}/readyz")
                break
            except httpx.TransportError:
                assert process.poll() is None, process.stderr.read()
                assert time.monotonic() < deadline, "the server did not start within 60 s"
                time.sleep(0.2)
        assert ready.status_code == 503 and "no library is active" in ready.json()["reason"]
        assert httpx.get(f"http://127.0.0.1:{port}/healthz").json()["status"] == "ok"
        assert (tmp_path / "registry.db").is_file()  # the registry it was told to open
    finally:
        process.terminate()
        _, err = process.communicate(timeout=30)
    assert "Uvicorn running" in err or "Application startup complete" in err
    assert f"GOMP_SPINCOUNT={OMP_SPINCOUNT}" in err  # the server process got serve's default


def test_the_cli_loads_torch_only_in_a_command():
    # `vertiakd serve` sets GOMP_SPINCOUNT before torch loads: importing the CLI must not load it.
    code = "import sys, vertiakd.cli; assert 'torch' not in sys.modules, 'vertiakd.cli loaded torch'"
    subprocess.run([sys.executable, "-c", code], check=True)


def _serve(tmp_path: Path, port: int, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    vertiakd = Path(sys.executable).parent / "vertiakd"
    command = [
        str(vertiakd), "serve", "--port", str(port), *args,
        "--registry-url", f"sqlite:///{tmp_path}/registry.db", "--artifacts", str(tmp_path / "artifacts"),
    ]  # fmt: skip
    return subprocess.Popen(command, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_metrics_sum_the_requests_of_every_worker(tmp_path):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    shared = tmp_path / "metrics"
    shared.mkdir()
    env = dict(os.environ) | {"PROMETHEUS_MULTIPROC_DIR": str(shared)}
    process = _serve(tmp_path, port, "--workers", "2", env=env)
    base = f"http://127.0.0.1:{port}"
    healthz = r'vertiakd_http_requests_total\{method="GET",route="/healthz",status="200"\}'
    line = re.compile(rf"^{healthz} (\S+)$", re.M)
    try:
        deadline = time.monotonic() + 90
        # Both workers have built their app (each writes its metric files under its pid) before counting.
        while len({f.stem.rsplit("_", 1)[-1] for f in shared.glob("*.db")}) < 2 or not _answers(base):
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline, "two workers did not start within 90 s"
            time.sleep(0.2)
        counted = sum(float(m) for m in line.findall(httpx.get(f"{base}/metrics").text))
        requests = 40
        for _ in range(requests):  # a new connection each: the kernel hands them to either worker
            assert httpx.get(f"{base}/healthz").status_code == 200
        # Every scrape, whichever worker answers it, counts the requests both workers served.
        for _ in range(6):
            text = httpx.get(f"{base}/metrics").text
            assert [float(m) for m in line.findall(text)] == [counted + requests]
    finally:
        process.terminate()
        process.communicate(timeout=30)


def _answers(base: str) -> bool:
    try:
        return httpx.get(f"{base}/healthz").status_code == 200
    except httpx.TransportError:
        return False


def test_metrics_refuse_a_shared_folder_set_after_prometheus_was_imported(monkeypatch, tmp_path):
    from server.metrics import MULTIPROC_ENV, Metrics

    monkeypatch.setenv(MULTIPROC_ENV, str(tmp_path))
    with pytest.raises(RuntimeError, match="after prometheus_client was imported"):
        Metrics()
