"""Request limits as one ASGI middleware: body sizes counted while the body streams in (a client that
sends no Content-Length, or a wrong one, is stopped at the limit all the same) and a timeout until the
response starts.

An over-limit body raises :class:`ApiProblem` 413 from ``receive``: FastAPI passes HTTP errors raised
while it parses a body through to the error handlers, so the client gets the usual JSON naming the
field. A timeout answers 408 while the body is still arriving (a slow client) and 503 after. A thread
cannot be interrupted, so a route with lasting effects asks the request's :class:`Outcome` (in
``request.state.outcome``) whether it may still commit them: work still queued when the timeout
answered is skipped, and work that finishes after it records nothing.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Mapping
from dataclasses import dataclass

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.errors import ApiProblem, problem_response


class Outcome:
    """Which comes first for one request: the route committing its effects, or the timeout's answer.
    Decided once, under a lock, so a client that got 503 never finds the effect recorded."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._decided: str | None = None

    def _decide(self, what: str) -> bool:
        with self._lock:
            self._decided = self._decided or what
            return self._decided == what

    def commit(self) -> bool:
        """For the route, just before its effects: False once the timeout has answered."""
        return self._decide("committed")

    def abandon(self) -> bool:
        """For the timeout: False once the route has committed (its response is then due)."""
        return self._decide("abandoned")

    @property
    def abandoned(self) -> bool:
        return self._decided == "abandoned"


@dataclass(frozen=True)
class BodyLimit:
    max_bytes: int
    field: str  # the request field a too-large body is blamed on
    setting: str  # the environment variable that raises it


class RequestLimits:
    def __init__(
        self,
        app: ASGIApp,
        *,
        default: BodyLimit,
        routes: Mapping[tuple[str, str], BodyLimit],
        timeout_s: float,
    ):
        self.app = app
        self.default = default
        self.routes = dict(routes)  # (method, path) -> limit
        self.timeout_s = timeout_s
        self._abandoned: set[asyncio.Task[None]] = set()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.routes.get((scope["method"], scope["path"]), self.default)
        declared, chunked = _body_headers(scope)
        received = 0
        body_done = not chunked and not declared  # HTTP/1.1: neither header means no body
        started = False
        timed_out = False

        def too_large(size: str) -> ApiProblem:
            return ApiProblem(
                413,
                "too_large",
                f"request body {size} exceeds the limit of {limit.max_bytes} bytes ({limit.setting})",
                field=limit.field,
            )

        async def limited_receive() -> Message:
            nonlocal received, body_done
            if declared is not None and declared > limit.max_bytes:
                raise too_large(f"of {declared} bytes (Content-Length)")
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                body_done = not message.get("more_body", False)
                if received > limit.max_bytes:
                    raise too_large("streamed so far")
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if timed_out:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        outcome = Outcome()
        scope.setdefault("state", {})["outcome"] = outcome
        task = asyncio.ensure_future(self.app(scope, limited_receive, guarded_send))
        try:
            done, _ = await asyncio.wait({task}, timeout=self.timeout_s)
            if not done and (started or not outcome.abandon()):
                # The response is under way (a long download is not a hung request), or the route has
                # committed its effects: the client gets the answer that matches them.
                await task
                return
        except asyncio.CancelledError:
            task.cancel()
            raise
        if done:
            try:
                task.result()
            except ApiProblem as exc:  # raised outside FastAPI's handlers, before any response
                if started:
                    raise
                await problem_response(exc.status_code, exc.error, str(exc.detail), exc.field)(
                    scope, receive, send
                )
            return
        timed_out = True
        task.cancel()
        self._abandoned.add(task)
        task.add_done_callback(self._forget)
        status, what = (503, "the server took") if body_done else (408, "the request body took")
        await problem_response(
            status, "timeout", f"{what} longer than {self.timeout_s:g} s (VERTIAKD_REQUEST_TIMEOUT_S)"
        )(scope, receive, send)

    def _forget(self, task: asyncio.Task[None]) -> None:
        self._abandoned.discard(task)
        if not task.cancelled():
            task.exception()  # retrieved: an abandoned request's error is not worth a warning


def _body_headers(scope: Scope) -> tuple[int | None, bool]:
    """(Content-Length if given and numeric, whether the body is chunked)."""
    length, chunked = None, False
    for name, value in scope["headers"]:
        if name == b"content-length" and value.isdigit():
            length = int(value)
        elif name == b"transfer-encoding":
            chunked = b"chunked" in value.lower()
    return length, chunked
