import json
import shutil

import pytest

from sim.vehicle import SIMULATOR
from vertiakd.bundle import MANIFEST, Bundle
from vertiakd.experiments.worlds import require_this_simulator


def test_an_experiment_refuses_a_bundle_of_another_physics(tiny_library, tmp_path):
    _, bundle_dir = tiny_library
    bundle = Bundle.open(bundle_dir)
    assert bundle.manifest.provenance["simulator"] == SIMULATOR
    require_this_simulator(bundle)
    old = tmp_path / "old"
    shutil.copytree(bundle_dir, old)
    manifest = json.loads((old / MANIFEST).read_text())
    del manifest["provenance"]["simulator"]  # a bundle from before the physics had a version
    (old / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"simulator unknown \(older\).*retrain"):
        require_this_simulator(Bundle.open(old))
