"""Helpers for the processes the demo, the evaluations and the system tests start on loopback."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from vertiakd.config import VehicleConfig

STOP_TIMEOUT_S = 10.0  # s a child gets to exit after SIGTERM before it is killed
VEHICLE_START_TIMEOUT_S = 60.0  # s for `vertiakd sim` to listen (imports and world generation)
VERTIAKD = (sys.executable, "-m", "vertiakd.cli")  # the `vertiakd` command of this interpreter


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config_arg(vehicle: VehicleConfig) -> str:
    """``vehicle`` as the ``--vehicle`` / ``--config`` option of ``vertiakd sim`` and ``drive`` take it."""
    return ",".join(repr(float(v)) for v in vehicle.as_array())


def wait_listening(
    proc: subprocess.Popen[bytes], port: int, log: Path, timeout: float, host: str = "127.0.0.1"
) -> None:
    """Wait until ``proc`` accepts TCP connections on ``host:port`` (a Zenoh connector would otherwise
    retry with a back-off of seconds); raise with its output if it exits or the timeout passes."""
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited early with status {proc.returncode}:\n{log.read_text()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"process never listened on port {port}:\n{log.read_text()}")
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)


def stop(proc: subprocess.Popen[bytes], timeout: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM ``proc`` and wait for it; SIGKILL it after ``timeout`` s, or at once when the wait itself
    is interrupted (a second Ctrl-C), so that it never outlives the caller."""
    try:
        proc.terminate()
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass  # killed below
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@contextmanager
def child_process(
    command: Sequence[str], log: Path, env: Mapping[str, str] | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    """``command`` as a child process with stdout and stderr in ``log``, stopped (:func:`stop`) when the
    block exits, however it exits."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("wb") as out:
        proc = subprocess.Popen(list(command), stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        yield proc
    finally:
        stop(proc)


@contextmanager
def vehicle_process(
    vehicle: VehicleConfig,
    world: str,
    vehicle_id: str,
    log: Path,
    *,
    preset_name: str = "quick",
    timeout: float = VEHICLE_START_TIMEOUT_S,
) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """`vertiakd sim` for one vehicle in ``world`` (``SEED:DIFFICULTY``), listening on a free loopback
    port (multicast scouting is off in every session, :func:`vertiakd.wire.session_config`); yields the
    process and the Zenoh locator to connect to, once it listens. Stopped when the block exits."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    command = [*VERTIAKD, "sim", "--vehicle", config_arg(vehicle), "--world", world, "--id", vehicle_id]
    command += ["--listen", endpoint, "--preset", preset_name]
    with child_process(command, log) as proc:
        wait_listening(proc, port, log, timeout)
        yield proc, endpoint
