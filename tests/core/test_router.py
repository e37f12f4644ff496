"""``vertiakd router``: two peers that only know the router's locator reach each other through it."""

import json
import subprocess
import sys
import time

import pytest
import zenoh

from vertiakd.experiments.processes import free_port, stop
from vertiakd.wire import router_config, session_config


def test_router_config_refuses_what_is_not_a_locator():
    with pytest.raises(ValueError, match="at least one locator"):
        router_config([])
    with pytest.raises(ValueError, match="not a Zenoh locator"):
        router_config(["127.0.0.1:7447"])
    conf = json.loads(str(router_config(["tcp/127.0.0.1:7447"])))
    assert conf["mode"] == "router" and conf["scouting"]["multicast"]["enabled"] is False


@pytest.mark.system
def test_peers_that_know_only_the_router_reach_each_other(tmp_path):
    port = free_port()
    locator = f"tcp/127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "vertiakd.cli", "router", "--listen", locator, "--duration", "60"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stderr.readline()
        got: list[bytes] = []
        with zenoh.open(session_config(locator)) as a, zenoh.open(session_config(locator)) as b:
            b.declare_subscriber("vertiakd/test/router", lambda s: got.append(s.payload.to_bytes()))
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                a.put("vertiakd/test/router", b"through the router")
                time.sleep(0.2)
        assert got and got[0] == b"through the router"
    finally:
        stop(proc)
    assert proc.returncode == 0  # SIGTERM is a clean stop
