"""Does a 10 Hz model see the vehicle configuration? Is a model of vehicle A worse on B's data than B's own?

Every vehicle drives the same start poses and exploration signals on each world
(:func:`sim.collect.collect` with ``shared_commands``), so its logs differ from the others' by the
vehicle alone. The episodes are split by id into fitting and scoring halves, the same ids for every
vehicle (:func:`vertiakd.experiments.history.episode_halves`), so no model has fitted the commands of
another vehicle's scoring episodes. One ridge model per vehicle, on degree-2 polynomial features of
history's regressors (x_t, u_t and ``lags`` previous steps, :func:`vertiakd.experiments.history.features`)
and of the terrain under the vehicle (:func:`terrain_regressors`), is scored on every vehicle's scoring
half: E[i, j], the mean planar position error (m) of model i on
vehicle j's data one step ahead (every scoring transition) and at the end of 16-step open-loop rollouts
with j's recorded controls (:func:`vertiakd.experiments.history.linear_rollout`). Each model clips its
regressors to the range it was fitted on: unclipped, degree-2 rollouts left their data and diverged in
some windows, even on their own vehicle's, where degree 1 stayed finite with similar errors. The ratio
R[i, j] = E[i, j] / E[j, j] says how much worse than j's own model i's model is on j's data.

The terrain regressors are what a function encoder reads from its terrain patch. Without them a model
cannot tell a mud patch or a bump from the vehicle: on simulator 2 its own 16-step error was about twice
as large and the ratios lay within 1.0-1.2 even where the trajectories themselves differ forty times
more than a twin's. That trajectory difference is measured without any model, too (:func:`separation`):
under the same commands, the mean absolute difference of yaw rate and speed over the first
``SEPARATION_STEPS`` of every episode, the simulator's answer to whether the vehicles differ at all.

A twin 0.1% heavier than each novel vehicle is the noise floor: its dynamics are the same to the
model's resolution but its trajectories are not (the simulator diverges within seconds,
``vertiakd study divergence``), so its ratio is what two fits of one vehicle differ by. The targets:
for each novel vehicle, the model of the nearest training vehicle (normalised configuration distance,
:meth:`vertiakd.config.VehicleConfig.distance`) has at least 1.3x the vehicle's own 16-step error, and
the twin's at most 1.05x.
"""

from __future__ import annotations

import itertools
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.collect import collect
from sim.study import NOMINAL
from sim.surface import WheelSurface
from sim.terrain import WorldSpec, generate
from sim.vehicle import SIMULATOR, VehicleParams, default_config, platform, wheel_offsets
from vertiakd.config import CONFIG_FIELDS, DT, VehicleConfig
from vertiakd.experiments.common import nearest_training_vehicle
from vertiakd.experiments.history import (
    COMPONENTS,
    LinearModel,
    PoseRegressors,
    episode_halves,
    features,
    fit_ridge,
    increments,
    linear_rollout,
    polynomial,
    r_squared,
    rollout_starts,
    usable_rows,
)
from vertiakd.logs import Log, read_log

PAPER_NOVEL = tuple(VehicleConfig.parse(v) for v in ("0.6,0.75,1.2", "1.6,0.8,1.6", "0.6,0.7,0.8"))
TWIN_MASS = 1.001  # the twin's mass_scale over its vehicle's
DEGREE = 2  # of the polynomial features
HORIZON = 16  # steps of the open-loop rollouts
WINDOW_STRIDE = 4  # steps between rollout starts: overlapping windows average the ratio over more starts
NEAREST_TARGET = 1.3  # the nearest training vehicle's model at least this times the own 16-step error
TWIN_TARGET = 1.05  # the twin's model at most this times the own 16-step error
STEPS = ("1", str(HORIZON))  # keys of the error and ratio matrices
AHEAD_M = 0.45  # m ahead of the vehicle centre where the relief regressor looks (a step at 4.5 m/s)
SEPARATION_STEPS = 20  # first steps of every episode compared under the same commands (2 s)
# Separation bins (rad/s of yaw rate) of the pairs' table: the twins sit near 1e-3, the quick fleet's
# closest pair near 0.04.
SEPARATION_BINS = (0.0, 0.05, 0.1, 0.2, float("inf"))


def terrain_regressors(surface: WheelSurface, params: VehicleParams | None = None) -> PoseRegressors:
    """The terrain at a pose as 7 regressors: the surface friction multiplier under each wheel, blurred
    as the simulator blurs it, and the relief: the resting height ``AHEAD_M`` ahead of the centre over
    the wheels' mean, the front-minus-rear and the left-minus-right differences of the wheels' (m).
    ``surface``: the world's :class:`sim.surface.WheelSurface` for the vehicle's wheels."""
    # Vehicle-frame (x, y) of the wheels (sim.vehicle.WHEELS order) and of the point ahead.
    points = np.vstack([wheel_offsets(params or default_config()), (AHEAD_M, 0.0)])

    def regressors(pose: np.ndarray) -> np.ndarray:
        c, s = np.cos(pose[:, 5:6]), np.sin(pose[:, 5:6])
        x = pose[:, :1] + c * points[:, 0] - s * points[:, 1]
        y = pose[:, 1:2] + s * points[:, 0] + c * points[:, 1]
        q = surface.query(np.stack([x.ravel(), y.ravel()], axis=1)).reshape(len(pose), len(points), 4)
        z, friction = q[:, :, 0], q[:, :4, 3]
        wheels = z[:, :4].mean(axis=1)
        front_rear = (z[:, 0] + z[:, 1] - z[:, 2] - z[:, 3]) / 2
        left_right = (z[:, 0] + z[:, 2] - z[:, 1] - z[:, 3]) / 2
        return np.column_stack([friction, z[:, 4] - wheels, front_rear, left_right])

    return regressors


def world_terrains(worlds: Sequence[WorldSpec]) -> list[PoseRegressors]:
    """:func:`terrain_regressors` of each world, read as the nominal vehicle's wheels (every platform
    rolls on wheels of its radius) read the terrain."""
    params = default_config()
    return [
        terrain_regressors(generate(w).wheel_surface(params.wheel_radius, params.friction_blur_m), params)
        for w in worlds
    ]


@dataclass(frozen=True)
class StudyVehicle:
    vehicle_id: str  # names its logs
    config: VehicleConfig
    role: str  # "training", "novel" or "twin"
    twin_of: str | None = None  # the vehicle_id of a twin's vehicle


def study_vehicles(
    vehicles: Sequence[VehicleConfig], novel: Sequence[VehicleConfig] | None = None
) -> list[StudyVehicle]:
    """``vehicles``, then the ``novel`` ones not among them, then a twin of each novel vehicle (None:
    every vehicle is novel). ValueError for no vehicles, a configuration given twice, or novel vehicles
    with no other vehicle to compare with."""
    if not vehicles and not novel:
        raise ValueError("no vehicles to compare: name at least one training vehicle")
    for name, configs in (("vehicle", vehicles), ("novel vehicle", novel or ())):
        labels = [c.label() for c in configs]
        if twice := sorted({v for v in labels if labels.count(v) > 1}):
            raise ValueError(f"{name} {', '.join(twice)} given twice")
    marked = list(vehicles) if novel is None else list(novel)
    configs = list(vehicles) + [c for c in marked if c not in vehicles]
    if novel is not None and len(configs) == len(marked):
        raise ValueError(
            "the novel vehicles need a training vehicle to compare with: name one that is not novel"
        )
    if len(configs) < 2:
        raise ValueError(f"vehicle {configs[0].label()} has none to compare with: name at least two")
    roster = [
        StudyVehicle(f"veh-{i}", c, "novel" if c in marked else "training") for i, c in enumerate(configs)
    ]
    twins = [
        StudyVehicle(
            f"{v.vehicle_id}-twin",
            v.config.model_copy(update={"mass_scale": v.config.mass_scale * TWIN_MASS}),
            "twin",
            v.vehicle_id,
        )
        for v in roster
        if v.role == "novel"
    ]
    return roster + twins


@dataclass(frozen=True)
class _Half:
    """One vehicle's transitions of one half of the episodes, over every world."""

    F: np.ndarray  # (n, K) history's regressors
    y: np.ndarray  # (n, 6) increments (m, rad)
    windows: list[tuple[Log, np.ndarray, PoseRegressors]]  # per world: the log, rollout starts, terrain


def _halves(
    logs: Sequence[Log],
    episodes: Sequence[np.ndarray],
    terrains: Sequence[PoseRegressors],
    lags: int,
    seed: int,
) -> tuple[_Half, _Half]:
    """The (fitting, scoring) halves of one vehicle's logs (one per world; ``episodes``: the ids split in
    each world, the same for every vehicle; ``terrains``: each world's :func:`terrain_regressors`)."""
    parts: tuple[list[Any], list[Any]] = ([], [])
    for log, ids, terrain in zip(logs, episodes, terrains, strict=True):
        rows = usable_rows(log, lags)
        for part, mask in zip(parts, episode_halves(log, rows, seed, ids), strict=True):
            part.append((log, rows[mask], terrain))
    fit, score = (
        _Half(
            np.concatenate([features(log, rows, lags, terrain) for log, rows, terrain in part]),
            np.concatenate([increments(log, rows) for log, rows, _ in part]),
            [
                (log, rollout_starts(log, rows, HORIZON, lags, WINDOW_STRIDE), terrain)
                for log, rows, terrain in part
            ],
        )
        for part in parts
    )
    return fit, score


def _errors(model: LinearModel, data: _Half, lags: int) -> dict[str, Any]:
    """Model on one vehicle's scoring half: one-step R^2 per component and MSE, and the mean planar
    position error (m) after 1 and ``HORIZON`` steps."""
    predicted = model.predict(data.F)
    one_step = np.hypot(*(predicted - data.y)[:, :2].T)  # = the rollouts' first step (yaw-only frames)
    end = np.concatenate(
        [
            linear_rollout(model, log, s, HORIZON, lags, terrain)[:, -1, :2]
            for log, s, terrain in data.windows
            if len(s)
        ]
    )
    return {
        "r2": r_squared(data.y, predicted),
        "mse": float(np.square(predicted - data.y).mean()),
        STEPS[0]: float(one_step.mean()),
        STEPS[1]: float(np.hypot(*end.T).mean()),
    }


def separation(a: Sequence[Log], b: Sequence[Log], steps: int = SEPARATION_STEPS) -> dict[str, float]:
    """Without a model: the mean absolute difference of yaw rate (rad/s) and speed (m/s) between two
    vehicles' logs (one per world, in the same order, driven with the same commands) over the first
    ``steps`` of every pair of k-th episodes whose commands agree there (the edge guard, or an episode
    dropped for rolling over at once, can part them); NaN when no pair agrees."""
    differences = []
    for log_a, log_b in zip(a, b, strict=True):
        for ea, eb in zip(log_a.episode_slices(), log_b.episode_slices(), strict=False):
            n = min(steps, ea.stop - ea.start, eb.stop - eb.start)
            ra, rb = slice(ea.start, ea.start + n), slice(eb.start, eb.start + n)
            if np.array_equal(log_a.u[ra], log_b.u[rb]):
                differences.append(np.abs(log_a.x[ra, 6:8].astype(np.float64) - log_b.x[rb, 6:8]))
    if not differences:
        return {"yaw_rate": float("nan"), "speed": float("nan"), "episodes": 0}
    mean = np.concatenate(differences).mean(axis=0)
    return {"yaw_rate": float(mean[0]), "speed": float(mean[1]), "episodes": len(differences)}


def _separations(logs: Sequence[Sequence[Log]]) -> dict[str, np.ndarray]:
    """:func:`separation` of every pair of vehicles, as symmetric matrices (zero diagonal)."""
    n = len(logs)
    out = {k: np.zeros((n, n)) for k in ("yaw_rate", "speed", "episodes")}
    for i in range(n):
        for j in range(i + 1, n):
            for k, value in separation(logs[i], logs[j]).items():
                out[k][i, j] = out[k][j, i] = value
    return out


def _listed(matrix: np.ndarray, digits: int) -> list[list[float | None]]:
    """``matrix`` rounded, as JSON lists; NaN (a separation no episode pair measures) as None, since
    JSON has no NaN."""
    return [[None if np.isnan(v) else float(v) for v in row] for row in np.round(matrix, digits)]


def heterogeneity_study(
    vehicles: Sequence[VehicleConfig],
    worlds: Sequence[WorldSpec],
    minutes: float,
    seed: int,
    *,
    novel: Sequence[VehicleConfig] | None = None,
    lags: int = 1,
    episode_seconds: float = 20.0,
    workers: int = 1,
    show_progress: bool = False,
    preset_name: str = "quick",
) -> dict[str, Any]:
    """The study's JSON document (:func:`study_vehicles` for ``vehicles`` and ``novel``; ``minutes`` of
    simulated driving per vehicle and world in episodes of at most ``episode_seconds``). Matrices are
    [model][data] over ``doc["vehicles"]``. ValueError for inputs the study cannot use, naming them."""
    start = time.perf_counter()
    roster = study_vehicles(vehicles, novel)
    ids = [w.world_id for w in worlds]
    if twice := sorted({w for w in ids if ids.count(w) > 1}):
        raise ValueError(f"world {', '.join(twice)} given twice")
    if lags < 0:
        raise ValueError(f"lags must be >= 0, got {lags}")
    if round(episode_seconds / DT) < HORIZON + lags:
        raise ValueError(
            f"episodes of {episode_seconds:g} s hold no window of {lags} + {HORIZON} steps of {DT:g} s"
        )
    logs = collect_logs(roster, worlds, minutes, seed, episode_seconds, workers, show_progress, preset_name)
    collected = time.perf_counter()
    doc: dict[str, Any] = {
        "simulator": SIMULATOR,
        "vehicles": [
            {"id": v.vehicle_id, "config": v.config.label(), "role": v.role, "twin_of": v.twin_of}
            for v in roster
        ],
        "worlds": ids,
        "minutes": minutes,
        "episode_seconds": episode_seconds,
        "seed": seed,
        **cross_errors(
            roster,
            [[logs[v.vehicle_id, w] for w in ids] for v in roster],
            world_terrains(worlds),
            lags,
            seed,
        ),
    }
    doc["all_pass"] = all(t[k]["pass"] for t in doc["targets"] for k in ("nearest_ratio", "twin_ratio"))
    now = time.perf_counter()
    doc["wall_s"] = {
        "collect": round(collected - start, 1),
        "models": round(now - collected, 1),
        "total": round(now - start, 1),
    }
    return doc


def platform_study(
    names: Sequence[str],
    worlds: Sequence[WorldSpec],
    minutes: float,
    seed: int,
    *,
    lags: int = 1,
    episode_seconds: float = 20.0,
    workers: int = 1,
    show_progress: bool = False,
    preset_name: str = "quick",
) -> dict[str, Any]:
    """The heterogeneity of physically different platforms (:data:`sim.vehicle.PLATFORMS`, issue 35):
    one vehicle per platform at the nominal configuration, all driving the same commands, and the same
    matrices as :func:`heterogeneity_study`. ``own_best[p]``: the smallest ratio of another platform's
    model on p's data at ``HORIZON`` steps (above 1: p's own model is the best on its data)."""
    start = time.perf_counter()
    if len(names) < 2 or len(set(names)) != len(names):
        raise ValueError(f"name at least two different platforms, got {list(names)}")
    for name in names:
        platform(name)
    roster = [StudyVehicle(name, NOMINAL, "training") for name in names]
    ids = [w.world_id for w in worlds]
    logs = collect_logs(
        roster,
        worlds,
        minutes,
        seed,
        episode_seconds,
        workers,
        show_progress,
        preset_name,
        platforms={name: name for name in names},
    )
    collected = time.perf_counter()
    by_vehicle = [[logs[name, w] for w in ids] for name in names]
    _, _, error, ratio = _model_errors(list(names), by_vehicle, world_terrains(worlds), lags, seed)
    steps = STEPS[1]
    others = ratio[steps] + np.diag(np.full(len(names), np.inf))  # a platform's own model left out
    own_best = {name: round(float(others[:, j].min()), 4) for j, name in enumerate(names)}
    now = time.perf_counter()
    return {
        "simulator": SIMULATOR,
        "platforms": list(names),
        "configuration": NOMINAL.label(),
        "worlds": ids,
        "minutes": minutes,
        "episode_seconds": episode_seconds,
        "seed": seed,
        "lags": lags,
        "horizon": HORIZON,
        "error_m": {k: _listed(e, 6) for k, e in error.items()},
        "ratio": {k: _listed(r, 4) for k, r in ratio.items()},
        "separation": {k: _listed(v, 5) for k, v in _separations(by_vehicle).items()},
        "own_best": own_best,
        "all_own_best": all(v > 1.0 for v in own_best.values()),
        "wall_s": {"collect": round(collected - start, 1), "total": round(now - start, 1)},
    }


def collect_logs(
    roster: Sequence[StudyVehicle],
    worlds: Sequence[WorldSpec],
    minutes: float,
    seed: int,
    episode_seconds: float,
    workers: int = 1,
    show_progress: bool = False,
    preset_name: str = "quick",
    platforms: dict[str, str] | None = None,
) -> dict[tuple[str, str], Log]:
    """Every vehicle's log in every world by (vehicle_id, world_id), all driven with the same commands
    (through a temporary dataset); ``platforms``: a vehicle id's platform, when not the four-wheeler."""
    with tempfile.TemporaryDirectory(prefix="heterogeneity-") as tmp:
        manifest = collect(
            [(v.vehicle_id, v.config) for v in roster],
            worlds,
            tmp,
            preset_name=preset_name,
            minutes=minutes,
            seed=seed,
            workers=workers,
            show_progress=show_progress,
            episode_seconds=episode_seconds,
            shared_commands=True,
            platforms=platforms,
        )
        return {(e.vehicle_id, e.world_id): read_log(Path(tmp) / e.file) for e in manifest.logs}


def _model_errors(
    ids: Sequence[str],
    logs: Sequence[Sequence[Log]],
    terrains: Sequence[PoseRegressors],
    lags: int,
    seed: int,
) -> tuple[
    dict[str, tuple[_Half, _Half]], list[list[dict[str, Any]]], dict[str, np.ndarray], dict[str, np.ndarray]
]:
    """Each vehicle's (fitting, scoring) halves, every model's scores on every vehicle's scoring half
    (``[model][data]``), and from them the error E and ratio R matrices per step count (module docstring)."""
    # Every vehicle splits the ids of the longest episode list in each world: episode k is the k-th draw
    # of start pose and signal for every vehicle (:func:`sim.collect.record`) whatever its length, unless
    # an earlier one was dropped for rolling over at once.
    episodes = [
        np.arange(max(len(by_world[w].meta.episode_end) for by_world in logs)) for w in range(len(logs[0]))
    ]
    halves = {
        vid: _halves(by_world, episodes, terrains, lags, seed)
        for vid, by_world in zip(ids, logs, strict=True)
    }
    for vid, (fit, score) in halves.items():
        windows = sum(len(s) for _, s, _ in score.windows)
        n_features = polynomial(fit.F[:1], DEGREE).shape[1]
        if len(fit.F) <= n_features or not windows:
            raise ValueError(
                f"{vid}: {len(fit.F)} fitting transitions for {n_features} regressors and {windows} "
                f"scoring windows of {HORIZON} steps; collect more minutes or shorter episodes"
            )
    models = {vid: fit_ridge(fit.F, fit.y, degree=DEGREE, clip=True) for vid, (fit, _) in halves.items()}
    scores = [[_errors(models[i], halves[j][1], lags) for j in ids] for i in ids]
    error = {k: np.array([[s[k] for s in row] for row in scores]) for k in STEPS}
    ratio = {k: e / np.diag(e)[None, :] for k, e in error.items()}
    return halves, scores, error, ratio


def cross_errors(
    roster: Sequence[StudyVehicle],
    logs: Sequence[Sequence[Log]],
    terrains: Sequence[PoseRegressors],
    lags: int,
    seed: int,
) -> dict[str, Any]:
    """The study's matrices and targets for the vehicles of ``roster`` from their logs (``logs[v]``: one
    per world, the same worlds in the same order for every vehicle, driven with the same commands;
    ``terrains``: each world's :func:`terrain_regressors`)."""
    halves, scores, error, ratio = _model_errors([v.vehicle_id for v in roster], logs, terrains, lags, seed)
    index = {v.vehicle_id: n for n, v in enumerate(roster)}
    apart = _separations(logs)
    return {
        "lags": lags,
        "degree": DEGREE,
        "horizon": HORIZON,
        "window_stride": WINDOW_STRIDE,
        "transitions": {
            vid: {
                "fit": len(fit.F),
                "score": len(score.F),
                "windows": sum(len(s) for _, s, _ in score.windows),
            }
            for vid, (fit, score) in halves.items()
        },
        "error_m": {k: _listed(e, 6) for k, e in error.items()},
        "ratio": {k: _listed(r, 4) for k, r in ratio.items()},
        "one_step_mse": _listed(np.array([[s["mse"] for s in row] for row in scores]), 8),
        "one_step_r2": {
            c: _listed(np.array([[s["r2"][n] for s in row] for row in scores]), 4)
            for n, c in enumerate(COMPONENTS)
        },
        "separation": {
            "steps": SEPARATION_STEPS,
            "yaw_rate": _listed(apart["yaw_rate"], 5),
            "speed": _listed(apart["speed"], 5),
            "episodes": apart["episodes"].astype(int).tolist(),
        },
        "targets": _targets(roster, ratio, index, apart),
        "pairs": pairs(roster, ratio, apart),
    }


def pairs(
    roster: Sequence[StudyVehicle], ratio: dict[str, np.ndarray], apart: dict[str, np.ndarray]
) -> dict[str, Any]:
    """What the nearest-vehicle target measures, over every ordered pair (model i, data j) of distinct
    vehicles that are not twins: the 16-step ratio against the normalised configuration distance and
    against the model-free yaw-rate separation (Spearman's rho of each), the configuration entry that
    differs most, and the ratios per :data:`SEPARATION_BINS` bin with the share reaching
    ``NEAREST_TARGET``. ``resolved_from`` is the smallest separation from which every pair reaches it
    (None when the most separated pair does not): the simulator's difference a 10 Hz model resolves."""
    from scipy.stats import spearmanr

    steps = STEPS[1]
    rows = []
    for i, a in enumerate(roster):
        for j, b in enumerate(roster):
            if i == j or "twin" in (a.role, b.role):
                continue
            gap = np.abs(a.config.normalized() - b.config.normalized())
            rows.append(
                {
                    "model": a.vehicle_id,
                    "data": b.vehicle_id,
                    "distance": round(a.config.distance(b.config), 4),
                    "entry": CONFIG_FIELDS[int(np.argmax(gap))],
                    "yaw_rate": round(float(apart["yaw_rate"][i, j]), 5),
                    "ratio": round(float(ratio[steps][i, j]), 4),
                }
            )
    doc: dict[str, Any] = {"rows": rows, "target": NEAREST_TARGET}
    if len(rows) < 3:
        return doc | {"spearman": None, "bins": [], "resolved_from": None}
    r, d, s = (np.array([row[k] for row in rows]) for k in ("ratio", "distance", "yaw_rate"))
    finite = np.isfinite(s)  # a pair whose commands never agreed has no separation
    r, d, s = r[finite], d[finite], s[finite]
    doc["spearman"] = {
        # None where either side is constant: rho is undefined there
        name: round(float(spearmanr(x, r).statistic), 3) if np.ptp(x) > 0 and np.ptp(r) > 0 else None
        for name, x in (("distance", d), ("yaw_rate", s))
    }
    doc["bins"] = [
        {
            "yaw_rate": [lo, hi],
            "pairs": int(inside.sum()),
            "median_ratio": round(float(np.median(r[inside])), 3),
            "reaching_target": round(float(np.mean(r[inside] >= NEAREST_TARGET)), 3),
        }
        for lo, hi in itertools.pairwise(SEPARATION_BINS)
        if (inside := (s >= lo) & (s < hi)).any()
    ]
    failing = s[r < NEAREST_TARGET]
    above = s[s > failing.max()] if len(failing) else s
    doc["resolved_from"] = round(float(above.min()), 5) if len(above) else None
    return doc


def _targets(
    roster: Sequence[StudyVehicle],
    ratio: dict[str, np.ndarray],
    index: dict[str, int],
    apart: dict[str, np.ndarray],
) -> list[dict[str, Any]]:
    """Per novel vehicle: the nearest training vehicle (the nearest other vehicle when all are novel)
    and its model's ratio, and the twin's, each against its target, with the separation of their
    trajectories from the vehicle's."""
    others = [v for v in roster if v.role == "training"] or [v for v in roster if v.role == "novel"]
    rows = []
    for v in roster:
        if v.role != "novel":
            continue
        twin = next(t for t in roster if t.twin_of == v.vehicle_id)
        nearest = nearest_training_vehicle(
            v.config, {o.vehicle_id: o.config for o in others if o.vehicle_id != v.vehicle_id}
        )
        j = index[v.vehicle_id]
        rows.append(
            {
                "vehicle": v.vehicle_id,
                "config": v.config.label(),
                "nearest": nearest,
                "twin": twin.vehicle_id,
                "nearest_ratio": _check(ratio, index[nearest["vehicle"]], j, NEAREST_TARGET, at_least=True),
                "twin_ratio": _check(ratio, index[twin.vehicle_id], j, TWIN_TARGET, at_least=False),
                "separation": {
                    name: {k: round(float(apart[k][index[other], j]), 5) for k in ("yaw_rate", "speed")}
                    for name, other in (("nearest", nearest["vehicle"]), ("twin", twin.vehicle_id))
                },
            }
        )
    return rows


def _check(ratio: dict[str, np.ndarray], i: int, j: int, bound: float, at_least: bool) -> dict[str, Any]:
    """Model i's ratio on vehicle j's data against ``bound``, at ``HORIZON`` steps (and at 1 step for
    reference)."""
    value, one_step = (float(ratio[k][i, j]) for k in reversed(STEPS))
    return {
        "value": round(value, 4),
        "value_1_step": round(one_step, 4),
        "target": f"{'>=' if at_least else '<='} {bound}",
        "pass": bool(value >= bound if at_least else value <= bound),
    }
