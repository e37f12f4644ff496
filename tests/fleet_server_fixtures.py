"""Fixtures for tests that talk to a live fleet server over HTTP (tests/server, tests/client): the app
in this process (:func:`in_process`) or, where the socket is the point, uvicorn on a free 127.0.0.1
port in a background thread (:class:`LocalServer`), over a SQLite registry under tmp_path with one API
key per role and, unless asked otherwise, an active library. Loaded by the root conftest.py."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio.from_thread
import httpx
import numpy as np
import pytest
import torch

from tests.tiny import tiny_preset

WINDOW = tiny_preset().encoder.window  # L of the test library: transitions per embedding window
PATCH = tiny_preset().patch.size  # px, patch side of the test library


def variant_library(bundle_dir: Path, dest: Path) -> Path:
    """The library at ``bundle_dir`` with negated coefficients: another real version to switch to."""
    from vertiakd.bundle import Bundle
    from vertiakd.library import TrainedModels

    models = TrainedModels.from_bundle(Bundle.open(bundle_dir))
    models.alphas = -models.alphas
    models.write(dest, provenance={"variant_of": models.version}, metrics={})
    return dest


def make_test_bundle(path: Path, seed: int = 0, *, descriptors: bool = True) -> Path:
    """A bundle that is no library (no models): the engine refuses to serve it."""
    from fleet_registry import DESCRIPTOR_DOCUMENT
    from vertiakd.bundle import BundleWriter

    writer = BundleWriter()
    writer.add_tensors("basis", {"weight": torch.randn(4, 3, generator=torch.Generator().manual_seed(seed))})
    if descriptors:
        writer.add_document(DESCRIPTOR_DOCUMENT, {"clusters": [{"descriptor": 0, "size": 10}]})
    writer.write(path, preset="quick", config_digest=f"digest-{seed}", metrics={"seed": seed})
    return path


def make_test_log(n: int = 600, *, seed: int = 0, episodes: int = 1, patch: int = PATCH) -> Any:
    """A valid log of a novel vehicle: ``n`` random transitions in ``episodes`` equal episodes."""
    from vertiakd.logs import LogMeta, make_log

    rng = np.random.default_rng(seed)
    x = np.zeros((n, 8), np.float32)
    x[:, 3:5] = rng.normal(0, 0.1, (n, 2))
    x[:, 6:8] = rng.normal(0, 1, (n, 2))
    episode = np.repeat(np.arange(episodes), -(-n // episodes))[:n].astype(np.int32)
    t = np.concatenate([np.arange(np.count_nonzero(episode == e)) for e in range(episodes)]) * 0.1
    meta = LogMeta(world_id="w9-mid", patch_size=patch, patch_resolution=0.1, vehicle_id="novel")
    return make_log(
        meta,
        x=x,
        u=rng.uniform(-1, 1, (n, 2)),
        x_next=rng.normal(0, 0.05, (n, 6)),
        pose=rng.normal(0, 3, (n, 6)),
        elev_patch=rng.normal(0, 0.1, (n, patch, patch)),
        rgb_patch=rng.integers(0, 256, (n, patch, patch, 3), dtype=np.uint8),
        episode=episode,
        t=t.astype(np.float32),
    )


class LocalServer:
    """``app`` under uvicorn on a free loopback port, in a daemon thread, until the context exits."""

    def __init__(self, app: Any):
        import uvicorn

        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._sock.getsockname()[1]}"
        self._server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._sock]}, daemon=True
        )

    def __enter__(self) -> LocalServer:
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start (see its log above)")
            time.sleep(0.01)
        return self

    def __exit__(self, *_exc: object) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=30)
        self._sock.close()


class InProcessTransport(httpx.BaseTransport):
    """A sync httpx transport that hands each request to the app in this process, from any thread:
    ``httpx.ASGITransport`` run on the event loop of an anyio blocking portal (whose ``call`` is
    thread-safe). :func:`in_process` makes one and runs the app's lifespan around it.

    Why: most server tests are about the app, not the socket, and uvicorn on a loopback port costs each
    test a server start and stop and each request a TCP round trip. Starlette's ``TestClient`` would do
    this, but starlette 1.11 deprecates it with httpx (it wants the httpx2 package). Tests that need the
    socket (a URL for the SDK, the CLI or another process; connections; a body chunked over the wire;
    concurrent load; timeouts) run :class:`LocalServer` instead (``make_fleet(socket=True)``)."""

    def __init__(self, portal: anyio.from_thread.BlockingPortal, app: Any, lifespan_state: dict[str, Any]):
        self._portal = portal
        self._app = app
        self._lifespan_state = lifespan_state
        # A real server answers an app's exception with 500; the ASGI transport would re-raise it.
        self._asgi = httpx.ASGITransport(self._with_state, raise_app_exceptions=False)

    async def _with_state(self, scope: Any, receive: Any, send: Any) -> None:
        # As a real server does, each request gets a copy of the state the lifespan yielded.
        await self._app({**scope, "state": dict(self._lifespan_state)}, receive, send)

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        return self._portal.call(self._handle, request)

    async def _handle(self, request: httpx.Request) -> httpx.Response:
        if not isinstance(request.stream, httpx.AsyncByteStream):  # a body from a sync iterator
            request = httpx.Request(
                request.method, request.url, headers=request.headers, stream=_AsyncBody(request.stream)
            )
        response = await self._asgi.handle_async_request(request)
        # The ASGI transport's body is async only: read it here, raw (the client decodes it).
        body = b"".join([chunk async for chunk in response.aiter_raw()])
        return httpx.Response(response.status_code, headers=response.headers, stream=httpx.ByteStream(body))


class _AsyncBody(httpx.AsyncByteStream):
    def __init__(self, stream: httpx.SyncByteStream):
        self._stream = stream

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for chunk in self._stream:
            yield chunk


@contextmanager
def in_process(app: Any) -> Iterator[InProcessTransport]:
    """A transport to ``app`` in this process, its lifespan started on entry and shut down on exit."""
    with anyio.from_thread.start_blocking_portal() as portal:
        with portal.wrap_async_context_manager(app.router.lifespan_context(app)) as state:
            yield InProcessTransport(portal, app, state or {})


@dataclass
class Fleet:
    """A running server and direct access to its registry (for set-up and for checking effects)."""

    base_url: str
    transport: httpx.BaseTransport | None  # to the app in process; None: over the socket at base_url
    registry: Any
    settings: Any
    keys: dict[str, str]  # role -> token: admin, operator, vehicle, both, revoked
    key_ids: dict[str, str]
    bundles: list[Path] = field(default_factory=list)  # the libraries; the first is active by default

    @property
    def url(self) -> str:
        """The server's address, for code under test that connects by itself (the SDK, the CLI, another
        process): only a fleet made with ``socket=True`` has one."""
        if self.transport is not None:
            raise RuntimeError("this fleet runs in process, with no address: use make_fleet(socket=True)")
        return self.base_url

    def client(self, role: str | None = "vehicle", headers: dict[str, str] | None = None) -> httpx.Client:
        """An HTTP client sending the key of ``role`` (none for None), and ``headers``."""
        sent = {} if role is None else {"X-API-Key": self.keys[role]}
        return httpx.Client(
            base_url=self.base_url,
            transport=self.transport,
            headers={**sent, **(headers or {})},
            timeout=30,
        )

    @property
    def active_version(self) -> str | None:
        active = self.registry.active_library()
        return None if active is None else active.version


@pytest.fixture(scope="session")
def libraries(tiny_library: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two real library bundles: the session's tiny library and a variant of it (another version)."""
    _data, bundle = tiny_library
    return [bundle, variant_library(bundle, tmp_path_factory.mktemp("variant") / "bundle")]


@pytest.fixture
def make_fleet(tmp_path: Path, libraries: list[Path]) -> Iterator[Callable[..., Fleet]]:
    """``make_fleet(active=True, library=None, socket=False, **settings)``: a live server, in process
    unless ``socket`` (then uvicorn on loopback, with a ``url``); ``library`` (default: the first of
    ``libraries``) is published and active unless not ``active``."""
    from fleet_registry import open_registry
    from server.app import create_app
    from server.settings import Settings

    numbers = itertools.count()
    stack = ExitStack()  # each server stops before its registry closes, the last made first

    def make(
        *, active: bool = True, library: Path | None = None, socket: bool = False, **overrides: Any
    ) -> Fleet:
        root = tmp_path / f"fleet{next(numbers)}"
        values: dict[str, Any] = dict(
            registry_url=f"sqlite:///{root}/registry.db",
            artifact_dir=root / "artifacts",
            max_transitions=4000,
            active_check_s=0.0,
        )
        values.update(overrides)
        settings = Settings(**values)
        registry = stack.enter_context(open_registry(settings.registry_url, settings.artifact_dir))
        keys, ids = {}, {}
        for role, scopes in {
            "admin": ["admin"],
            "operator": ["operator"],
            "vehicle": ["vehicle"],
            "both": ["admin", "vehicle"],
            "revoked": ["admin", "vehicle"],
        }.items():
            ids[role], keys[role] = registry.create_api_key(f"test-{role}", scopes)
        registry.revoke_api_key(ids["revoked"])
        if active:
            registry.publish_library(library or libraries[0], activate=True)
        app = create_app(settings)
        if socket:
            url, transport = stack.enter_context(LocalServer(app)).url, None
        else:
            url, transport = "http://testserver", stack.enter_context(in_process(app))
        return Fleet(url, transport, registry, settings, keys, ids, libraries)

    with stack:
        yield make


@pytest.fixture
def fleet(make_fleet: Callable[..., Fleet]) -> Fleet:
    """A live server in process with an active library."""
    return make_fleet()


def raw_log_bytes(log: Any, **replace: np.ndarray) -> bytes:
    """A log file's bytes with some arrays replaced, bypassing validation (for malformed uploads)."""
    import io

    payload: dict[str, Any] = {**log.arrays(), **replace}
    payload["metadata"] = np.frombuffer(log.meta.model_dump_json().encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **payload)
    return buf.getvalue()


def with_members(data: bytes, **members: bytes) -> bytes:
    """A log file's bytes with npy members (``x=`` for ``x.npy``) replaced or added as given, unchecked."""
    import io
    import zipfile

    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        contents = {info.filename: zf.read(info) for info in zf.infolist()}
    contents.update({f"{name}.npy": member for name, member in members.items()})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, member in contents.items():
            zf.writestr(name, member)
    return buf.getvalue()


def npy_header(descr: str, shape: tuple[int, ...]) -> bytes:
    """An npy file that is its header alone: it declares an array of ``descr`` and ``shape``, holds none."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def post_prior(client: httpx.Client, log: Any, **fields: str) -> httpx.Response:
    """POST /v1/priors with a Log (or raw bytes) as the ``log`` file and ``fields`` as form fields."""
    from vertiakd.logs import log_bytes

    data = log if isinstance(log, bytes) else log_bytes(log)
    return client.post("/v1/priors", files={"log": ("run.npz", data)}, data=fields)


def chunked_upload(client: httpx.Client, path: str, field: str, chunks: Iterator[bytes]) -> httpx.Response:
    """A multipart upload sent with chunked transfer encoding: no Content-Length for the server to check."""
    boundary = "vertiakd-test-boundary"

    def body() -> Iterator[bytes]:
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{field}"; filename="f"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        yield from chunks
        yield f"\r\n--{boundary}--\r\n".encode()

    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    return client.post(path, content=body(), headers=headers)


def assert_error(response: httpx.Response, status: int, error: str, field: str | None) -> dict[str, Any]:
    """The response is the JSON error of that status, code and field; returns its body."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "field", "detail"}, body
    assert (body["error"], body["field"]) == (error, field), body
    assert body["detail"]
    return body


def list_in_manifest(bundle_dir: Path, name: str, data: bytes) -> None:
    """Make the bundle's manifest list ``name`` as a file of ``data`` too (with the version to match),
    the way a hand-made manifest can name any path."""
    path = bundle_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    table = "\n".join(f"{n}:{manifest['files'][n]['sha256']}" for n in sorted(manifest["files"]))
    manifest["version"] = hashlib.sha256(table.encode()).hexdigest()
    path.write_text(json.dumps(manifest))


STALLED_WRITER_BYTES = 700_000  # what the writer of ``stalled_writer`` has written when it stalls
_STALLED_WRITER = """
import os, sys, time
from fleet_registry.scratch import locked_temp_dir
from fleet_registry.store import ArtifactStore

def stall(_fd):
    print("written", flush=True)
    time.sleep(600)

os.fsync = stall  # the blob is written; the rename would come after the fsync
with locked_temp_dir(sys.argv[2]) as folder:
    (folder / "bundle.tar").write_bytes(b"part of an upload")
    ArtifactStore(sys.argv[1]).put(b"partial" * 100_000)
"""


@contextmanager
def stalled_writer(artifact_dir: Path, temp_dir: Path, folder_prefix: str) -> Iterator[None]:
    """A process that has a temp folder ``folder_prefix*`` in ``temp_dir`` and has written a blob's temp
    file in ``artifact_dir``, as a publish does, and stalls before the rename; SIGKILLed as the context
    exits."""
    writer = subprocess.Popen(
        [sys.executable, "-c", _STALLED_WRITER, str(artifact_dir), folder_prefix],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).parents[1],
        env={**os.environ, "TMPDIR": str(temp_dir)},
    )
    try:
        assert writer.stdout is not None and writer.stdout.readline() == "written\n"
        yield
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait(timeout=30)
