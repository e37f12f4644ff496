"""The worlds an experiment runs in by default: the bundle's training worlds, and an unseen one.

A bundle's provenance names its training worlds by id (``w<seed>-<difficulty>``, see
:attr:`sim.world_spec.WorldSpec.world_id`); a world it was not trained on is the next seed after them, at
``UNSEEN_DIFFICULTY``.
"""

from __future__ import annotations

import re

from sim.terrain import WorldSpec
from sim.vehicle import SIMULATOR
from vertiakd.bundle import Bundle

UNSEEN_DIFFICULTY = "mid"
_WORLD_ID = re.compile(r"^w(\d+)-(flat|low|mid|high)$")


def require_this_simulator(bundle: Bundle) -> str:
    """Refuse a bundle trained on another simulator's physics than the one that would drive the
    experiment's vehicles: its figures would measure the change of physics, not the method. Returns the
    simulator's name, for the report."""
    trained = bundle.manifest.provenance.get("simulator")
    if trained != SIMULATOR:
        raise ValueError(
            f"bundle {bundle.version[:12]} was trained on data of simulator {trained or 'unknown (older)'}, "
            f"this build simulates {SIMULATOR}: retrain it (vertiakd train) on data this simulator collects"
        )
    return SIMULATOR


def training_worlds(bundle: Bundle) -> list[WorldSpec]:
    """The bundle's training worlds from its provenance; refuses ids that are not ``w<seed>-<difficulty>``
    (a custom world spec: pass the worlds explicitly)."""
    specs = []
    for world_id in bundle.manifest.provenance.get("worlds", []):
        match = _WORLD_ID.match(world_id)
        if match is None:
            raise ValueError(f"training world {world_id!r} has a custom spec; name the worlds with --world")
        specs.append(WorldSpec.parse(f"{match.group(1)}:{match.group(2)}"))
    if not specs:
        raise ValueError("the bundle's provenance names no training worlds; name the worlds with --world")
    return specs


def unseen_world(bundle: Bundle) -> WorldSpec:
    """A world the bundle was not trained on: the next seed after its training worlds, at
    ``UNSEEN_DIFFICULTY``."""
    return WorldSpec.parse(f"{max(w.seed for w in training_worlds(bundle)) + 1}:{UNSEEN_DIFFICULTY}")


def default_worlds(bundle: Bundle) -> list[WorldSpec]:
    """The training worlds plus :func:`unseen_world`."""
    return [*training_worlds(bundle), unseen_world(bundle)]


def trained_on(bundle: Bundle) -> set[str]:
    """Ids of the worlds the bundle was trained on."""
    return set(bundle.manifest.provenance.get("worlds", []))
