"""vertiakd.heap: freed memory stays in the heap for the next round of allocations."""

import platform
import subprocess
import sys
import textwrap

import pytest

from vertiakd.heap import MAX_MMAP_THRESHOLD, retain_heap

# Allocates, zero-fills and frees 8 MB 10 times and prints the page faults it took, before and after
# retain_heap(). The environment fixes glibc's mmap threshold at 128 KiB (no dynamic threshold), the
# state the server was in: every block is mapped afresh and faults in page by page (2048 pages). A
# bytearray, not a numpy array: numpy asks for transparent huge pages on large arrays, which would make
# the count depend on the kernel's settings.
_SCRIPT = textwrap.dedent(
    """
    import resource
    from vertiakd.heap import retain_heap

    def faults():
        start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(10):
            block = bytearray(8 << 20)
            del block
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start

    faults()
    before = faults()
    assert retain_heap()
    faults()
    print(before, faults())
    """
)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt thresholds are glibc's")
def test_retained_heap_serves_repeated_large_allocations_without_page_faults():
    env = {"MALLOC_MMAP_THRESHOLD_": "131072", "PATH": ""}
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, check=True)
    before, after = map(int, out.stdout.split())
    assert before >= 10 * 2000  # the scenario is real: fresh pages every time
    assert after <= before / 50


@pytest.mark.parametrize(
    "kwargs", [{"mmap_threshold": 0}, {"mmap_threshold": MAX_MMAP_THRESHOLD + 1}, {"trim_threshold": 0}]
)
def test_thresholds_out_of_range_are_refused(kwargs):
    with pytest.raises(ValueError, match="threshold"):
        retain_heap(**kwargs)
