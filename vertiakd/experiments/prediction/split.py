"""A novel vehicle's collected episodes by role: adaptation, From Scratch training, held-out evaluation
(:func:`split_episodes`). Cutting trajectories out of the logs by global row is
:func:`vertiakd.experiments.common.trajectory_logs`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vertiakd.logs import Log

ROLES = ("adaptation", "scratch", "evaluation", "unused")


@dataclass(frozen=True)
class EpisodeRef:
    log: int  # index of the log (one per world)
    episode: int  # episode id inside that log
    world: str
    rows: int  # transitions of the episode


@dataclass(frozen=True)
class Split:
    """A novel vehicle's data by role. Starts are global rows: rows of the logs concatenated in order (as
    :meth:`vertiakd.training_data.Rows.build` stacks them)."""

    adapt_starts: np.ndarray  # (n,) adaptation trajectories of L rows, one per episode; any prefix is a set
    scratch_starts: np.ndarray  # (S,) From Scratch trajectories of `horizon` rows
    eval_starts: np.ndarray  # (E,) held-out windows of `horizon` rows
    row_episode: np.ndarray  # (N,) global episode index of every row
    roles: dict[str, list[EpisodeRef]]  # role -> its whole episodes
    shortfalls: list[str] = field(default_factory=list)


def split_episodes(
    logs: Sequence[Log],
    *,
    window: int,
    horizon: int,
    adaptation: int,
    scratch: int,
    heldout: int,
    seed: int,
) -> Split:
    """Assign whole episodes to roles, so that no held-out window shares an episode with the data a model
    adapted or trained on.

    Episodes long enough for one trajectory (``max(window, horizon)`` rows) are shuffled per log (world)
    and interleaved across worlds, so every role samples every world. The first ``adaptation`` episodes
    give one adaptation trajectory of ``window`` rows each, at a random offset: a few trajectories of the
    new vehicle are then as spread over worlds and episodes as the held-out windows they are scored on.
    Every later episode goes to whichever of the From Scratch set and the held-out set is the less filled,
    cut into non-overlapping trajectories of ``horizon`` rows, until both are full.
    """
    need = max(window, horizon)
    rng = np.random.default_rng(seed)
    offsets = np.cumsum([0, *(len(log) for log in logs)])
    local_episode = [np.unique(log.episode, return_inverse=True)[1].astype(np.int64) for log in logs]
    base = np.cumsum([0, *(int(e.max(initial=-1)) + 1 for e in local_episode)])
    row_episode = np.concatenate([e + b for e, b in zip(local_episode, base, strict=False)])

    per_log: list[list[tuple[int, slice]]] = []
    for i, log in enumerate(logs):
        eps = [(i, s) for s in log.episode_slices() if s.stop - s.start >= need]
        per_log.append([eps[j] for j in rng.permutation(len(eps))])
    queue = [p[k] for k in range(max(map(len, per_log), default=0)) for p in per_log if k < len(p)]
    if len(queue) <= adaptation:
        raise ValueError(
            f"the collected data hold {len(queue)} episodes of at least {need} steps; {adaptation} "
            "adaptation trajectories need as many, and more for the other roles: collect more minutes"
        )

    def ref(i: int, s: slice) -> EpisodeRef:
        log = logs[i]
        return EpisodeRef(i, int(log.episode[s.start]), log.meta.world_id, s.stop - s.start)

    roles: dict[str, list[EpisodeRef]] = {r: [] for r in ROLES}
    adapt_starts = []
    for i, s in queue[:adaptation]:
        offset = window * int(rng.integers((s.stop - s.start) // window))
        adapt_starts.append(offsets[i] + s.start + offset)
        roles["adaptation"].append(ref(i, s))

    sets: dict[str, list[int]] = {"scratch": [], "evaluation": []}
    target = {"scratch": scratch, "evaluation": heldout}
    for i, s in queue[adaptation:]:
        fill = {r: len(sets[r]) / target[r] for r in sets}
        role = min(fill, key=fill.__getitem__)
        if fill[role] >= 1:
            roles["unused"].append(ref(i, s))
            continue
        sets[role] += (offsets[i] + np.arange(s.start, s.stop - horizon + 1, horizon)).tolist()
        roles[role].append(ref(i, s))
    shortfalls = [
        f"{role}: {len(sets[role])} of {target[role]} trajectories of {horizon} steps"
        for role in sets
        if len(sets[role]) < target[role]
    ]
    if not sets["scratch"] or not sets["evaluation"]:
        raise ValueError(f"no data left for {' and '.join(shortfalls)}: collect more minutes")
    return Split(
        adapt_starts=np.array(adapt_starts, dtype=np.int64),
        scratch_starts=np.array(sets["scratch"][:scratch], dtype=np.int64),
        eval_starts=np.array(sets["evaluation"][:heldout], dtype=np.int64),
        row_episode=row_episode,
        roles=roles,
        shortfalls=shortfalls,
    )
