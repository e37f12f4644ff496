"""The prior slots: ``prior_slots`` threads that read uploaded logs and compute priors, the shortest log
first.

A first-come queue let one-minute priors wait behind every longer log queued before them: with one slot
on 2 cores, 3 clients sending hour-long logs (36,000 rows, about 10 s each on the engine) kept every
one-minute prior from 16 other clients queued past the 30 s request timeout, so valid priors answered
503 (``python -m bench.server_load``). Here the queue is ordered by the transitions the log's headers
declare, first come first among equals: a prior waits for at most the one computing on its slot and the
shorter or earlier ones. A long log waits while shorter ones keep coming, until its request times out
(503; skipped when its turn comes, see :class:`server.limits.Outcome`).
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")


class PriorSlots:
    """``slots`` worker threads (named ``prior_<i>``) taking work in order of its size, then arrival."""

    def __init__(self, slots: int):
        self._queue: list[tuple[int, int, Future[Any], Callable[[], Any]]] = []
        self._ready = threading.Condition()
        self._order = itertools.count()
        self._closed = False
        self._threads = [
            threading.Thread(target=self._work, name=f"prior_{i}", daemon=True) for i in range(slots)
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, fn: Callable[[], T], *, size: int) -> Future[T]:
        """Run ``fn`` on a slot once no smaller (or equal and earlier) work is waiting."""
        future: Future[T] = Future()
        with self._ready:
            if self._closed:
                raise RuntimeError("the prior slots are shut down")
            heapq.heappush(self._queue, (size, next(self._order), future, fn))
            self._ready.notify()
        return future

    def _work(self) -> None:
        while True:
            with self._ready:
                while not self._queue and not self._closed:
                    self._ready.wait()
                if not self._queue:
                    return
                _, _, future, fn = heapq.heappop(self._queue)
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = fn()
            except BaseException as exc:  # the caller's to handle, as an executor would
                future.set_exception(exc)
            else:
                future.set_result(result)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Take no more work; cancel what is queued if ``cancel_futures``; ``wait`` for the threads."""
        with self._ready:
            self._closed = True
            if cancel_futures:
                for _, _, future, _ in self._queue:
                    future.cancel()
                self._queue.clear()
            self._ready.notify_all()
        if wait:
            for thread in self._threads:
                thread.join()
