"""Serving and the vehicle client load no training code and neither scikit-learn nor POT (the layer
contracts of ``make lint`` check the imports statically; this checks what an import really loads)."""

import subprocess
import sys

import pytest

TRAINING = (
    "sklearn",
    "ot",
    "vertiakd.pipeline",
    "vertiakd.checkpoints",
    "vertiakd.triplets",
    "vertiakd.experiments",
)


@pytest.mark.parametrize("module", ["client.vehicle_client", "server.app", "vertiakd.prior"])
def test_importing_a_served_part_loads_no_training_code(module):
    probe = f"import sys, {module}; print(' '.join(m for m in {TRAINING!r} if m in sys.modules))"
    loaded = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    ).stdout.split()
    assert loaded == [], f"importing {module} loaded {loaded}"
