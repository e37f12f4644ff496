"""server.heap: freed memory stays in the heap for the next request, and the server applies it by setting."""

import platform
import subprocess
import sys
import textwrap

import pytest

from server.heap import MAX_MMAP_THRESHOLD, retain_heap

# Allocates, touches and frees an 8 MB array 10 times and prints the page faults it took, before and
# after retain_heap(). The environment fixes glibc's mmap threshold at 128 KiB (no dynamic threshold),
# the state the server was in: every such array is mapped afresh and faults in page by page.
_SCRIPT = textwrap.dedent(
    """
    import resource
    import numpy as np
    from server.heap import retain_heap

    def faults():
        start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(10):
            a = np.ones(1 << 20)
            del a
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
    assert before >= 10 * 200  # the scenario is real: fresh pages every time (2048 per array)
    assert after <= before / 50


@pytest.mark.parametrize(
    "kwargs", [{"mmap_threshold": 0}, {"mmap_threshold": MAX_MMAP_THRESHOLD + 1}, {"trim_threshold": 0}]
)
def test_thresholds_out_of_range_are_refused(kwargs):
    with pytest.raises(ValueError, match="threshold"):
        retain_heap(**kwargs)


@pytest.mark.parametrize("setting", [True, False])
def test_the_server_retains_the_heap_when_its_setting_says_so(make_fleet, monkeypatch, setting):
    calls = []
    monkeypatch.setattr("server.app.retain_heap", lambda: calls.append(1) or True)
    make_fleet(retain_heap=setting)
    assert calls == ([1] if setting else [])
