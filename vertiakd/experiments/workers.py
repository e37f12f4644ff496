"""Independent experiment jobs run here or in spawned worker processes (:func:`run_jobs`): the From
Scratch trainings of Table I and the baseline fits of Table II. A job is a picklable object with a
``name`` and a ``run(progress)``; what a worker unpickles must be defined at module level."""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Protocol, TypeVar

import torch
from rich.progress import Progress

from vertiakd.function_encoder import ProgressFn
from vertiakd.heap import retain_heap

REPORT_EVERY_S = 0.5  # s, at most one progress message a worker sends in this time, besides the last


class Job(Protocol):
    """What :func:`run_jobs` runs: ``run`` reports (steps done, total steps, last loss) to ``progress``."""

    @property
    def name(self) -> str: ...

    def run(self, progress: ProgressFn | None = None) -> Any: ...


J = TypeVar("J", bound=Job)


def _progress_sink(progress: Progress | None, name: str) -> ProgressFn | None:
    """A progress callback that shows the job ``name`` as its own task of ``progress`` (NaN loss: none)."""
    if progress is None:
        return None
    task = progress.add_task(name, total=None)

    def on_step(done: int, total: int, loss: float) -> None:
        shown = name if math.isnan(loss) else f"{name} loss {loss:.4f}"
        progress.update(task, completed=done, total=total, description=shown)

    return on_step


def _run_in_worker(job: Job, index: int, threads: int, queue: Any) -> Any:
    """A worker process's run of ``job`` on ``threads`` torch threads, its progress sent to ``queue`` as
    (index, steps done, total steps, loss), at most one per :data:`REPORT_EVERY_S` besides the last."""
    torch.set_num_threads(threads)
    retain_heap()
    last = -math.inf

    def on_step(done: int, total: int, loss: float) -> None:
        nonlocal last
        now = time.monotonic()
        if now - last >= REPORT_EVERY_S or done == total:
            last = now
            queue.put((index, done, total, loss))

    return job.run(on_step)


def run_jobs(jobs: Sequence[J], workers: int, progress: Progress | None = None) -> Iterator[tuple[J, Any]]:
    """Run every job, yielding each with its result as it completes.

    With ``workers`` > 1 the jobs run in that many spawned processes, the torch threads of this process
    shared out between them (at least one each): a training step gains little from a second thread, and
    two trainings side by side took 0.563 of the time of the same two one after the other (``python -m
    bench scratch``). A job's result does not depend on where it ran, given the same number of threads.
    With ``workers`` <= 1 (or a single job) they run here one after the other.
    """
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield job, job.run(_progress_sink(progress, job.name))
        return
    threads = max(1, torch.get_num_threads() // workers)
    sinks = [_progress_sink(progress, job.name) for job in jobs]
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()

        def drain() -> None:
            while not queue.empty():
                index, done, total, loss = queue.get()
                sink = sinks[index]
                if sink is not None:
                    sink(done, total, loss)

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            futures = {pool.submit(_run_in_worker, job, i, threads, queue): job for i, job in enumerate(jobs)}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                drain()
                for future in done:
                    yield futures[future], future.result()
            drain()
