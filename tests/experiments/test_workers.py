"""`run_jobs`: every job once, its result beside it, the same results here and in worker processes."""

import math
from dataclasses import dataclass

import pytest
from rich.console import Console
from rich.progress import Progress

from vertiakd.experiments.workers import run_jobs


@dataclass(frozen=True)
class Power:
    """A picklable job: base ** exponent, one progress step per multiplication."""

    base: int
    exponent: int

    @property
    def name(self) -> str:
        return f"{self.base}^{self.exponent}"

    def run(self, progress=None):
        value = 1
        for step in range(1, self.exponent + 1):
            value *= self.base
            if progress is not None:
                progress(step, self.exponent, math.nan if step % 2 else float(value))
        return value


@dataclass(frozen=True)
class Fails:
    name: str = "fails"

    def run(self, progress=None):
        raise ValueError("this job fails")


JOBS = [Power(2, 10), Power(3, 20), Power(5, 3)]


@pytest.mark.parametrize("workers", [1, 2])
def test_every_job_runs_once_and_keeps_its_result(workers):
    with Progress(console=Console(quiet=True)) as progress:
        done = dict(run_jobs(JOBS, workers, progress))
        tasks = {t.description.split()[0]: t for t in progress.tasks}
    assert done == {Power(2, 10): 1024, Power(3, 20): 3**20, Power(5, 3): 125}
    # Each job's progress reached its end, shown as its own task.
    assert {name: (t.completed, t.total) for name, t in tasks.items()} == {
        "2^10": (10, 10),
        "3^20": (20, 20),
        "5^3": (3, 3),
    }


def test_a_failing_job_raises_its_error():
    with pytest.raises(ValueError, match="this job fails"):
        dict(run_jobs([Power(2, 2), Fails()], 2))
