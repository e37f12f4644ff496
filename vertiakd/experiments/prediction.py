"""``vertiakd eval prediction``: the paper's Table I (Sec. V-A.1, kinodynamic prediction accuracy) on our
simulator.

For every novel vehicle configuration: collect its sinusoidal exploration in the given worlds (default:
the bundle's training worlds plus one unseen world, :func:`vertiakd.experiments.worlds.default_worlds`),
assign whole episodes to one role each (:func:`split_episodes`): adaptation data, a From Scratch
training set and held-out evaluation windows; then score ``horizon``-step autoregressive predictions
(terrain re-read at predicted poses) of

* **VertiAKD**: ``alpha_prior`` from :class:`vertiakd.prior.PriorEngine` on ``adapt_trajectories``
  trajectories (paper: three) and on ``adapt_minutes`` of driving, with the configuration given
  (conditional embeddings) and without (unconditional);
* **Descriptor k**: each descriptor's ``alpha*_k`` transferred directly, with its SWD to the new vehicle;
* **From Scratch**: a function encoder trained on that vehicle's ``scratch_trajectories`` only (its own
  basis, and its own alpha by Eqn. 2 over all of them, refined on their rollouts as the fleet's
  coefficient library is: :func:`vertiakd.training_data.refine_on_windows`). Its training groups are the
  worlds it drove, its own vehicle-terrain conditions, the way the fleet's are its descriptors; trained
  as one group, each step saw half the trajectories a fleet step sees. With ``scratch_seeds`` > 1 it is
  trained once per seed and the acceptance takes their mean;
* references: the fleet's size-weighted mean alpha, and alpha = 0 (zero motion, roll and pitch held).

Metric (:class:`vertiakd.fe_training.PredictionErrors`): the headline **pose MSE** compares the
predicted pose after every step, relative to the window's start pose, with the true one:
``[x, y, z]`` in m^2 and ``[roll, pitch, yaw]`` in rad^2, averaged over the 6 components and the horizon
within a window, then mean +- std over the held-out windows. The per-step ``x_{t+1}`` MSE (the same
components, each step in its own body frame) is reported beside it.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
import zlib
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from sim.collect import collect
from sim.terrain import WorldSpec
from vertiakd.bundle import Bundle
from vertiakd.config import DT, FunctionEncoderConfig, Preset, VehicleConfig
from vertiakd.dataset import Dataset
from vertiakd.experiments import write_report
from vertiakd.experiments.worlds import default_worlds, require_this_simulator, trained_on
from vertiakd.fe_training import (
    TrainResult,
    TrajectorySegments,
    fit_coefficients,
    prediction_errors,
    train_function_encoder,
)
from vertiakd.frames import compose, relative_motion
from vertiakd.function_encoder import (
    ProgressFn,
    TerrainConditionedBasis,
    alpha_prior,
    combine,
    increment_targets,
    rollout,
)
from vertiakd.heap import retain_heap
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.pipeline import progress_display
from vertiakd.prior import DescriptorScore, PriorEngine, PriorResult
from vertiakd.training_data import MapTerrain, Rows, chunk_starts, log_features, refine_on_windows

ROLES = ("adaptation", "scratch", "evaluation", "unused")
MODES = {"c": "config given", "u": "no config"}


# --- Settings --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PredictionSettings:
    """Sizes of one Table I run (defaults: :meth:`from_preset`)."""

    horizon: int  # steps of autoregressive prediction (and of every scratch / held-out trajectory)
    adapt_trajectories: int  # trajectories of L steps behind the main prior (paper: three)
    adapt_minutes: float  # minutes of driving behind the second prior
    scratch_trajectories: int  # From Scratch training trajectories (paper: 400)
    heldout_windows: int  # held-out windows scored per vehicle (at most)
    scratch_steps: int  # gradient steps of the From Scratch function encoder
    minutes: float  # simulated minutes collected per novel vehicle, spread evenly over the worlds
    episode_seconds: float  # s, longest collected episode
    seed: int = 0
    # From Scratch bases trained per vehicle, seeds seed, seed + 1, ...: their 64-step errors spread by
    # about a quarter between training seeds on the same data, so one run alone decides little.
    scratch_seeds: int = 1
    workers: int = 2  # parallel processes of the collection and of the From Scratch trainings
    path_windows: int = 3  # held-out windows drawn in the path plot

    @classmethod
    def from_preset(cls, cfg: Preset, **overrides: Any) -> PredictionSettings:
        """Sizes from the preset's ``eval``, ``collect`` and ``function_encoder`` sections."""
        base: dict[str, Any] = {
            "horizon": cfg.eval.horizon,
            "adapt_trajectories": 3,
            "adapt_minutes": 1.0,
            "scratch_trajectories": cfg.eval.scratch_trajectories,
            "heldout_windows": cfg.eval.heldout_windows,
            "scratch_steps": cfg.function_encoder.steps,
            "minutes": cfg.collect.novel_minutes,
            "episode_seconds": cfg.collect.episode_seconds,
            "seed": cfg.seed,
        }
        return cls(**(base | overrides))

    def __post_init__(self) -> None:
        counts = (
            "horizon",
            "adapt_trajectories",
            "scratch_trajectories",
            "heldout_windows",
            "scratch_steps",
            "scratch_seeds",
        )
        bad = [n for n in counts if getattr(self, n) < 1]
        bad += [n for n in ("adapt_minutes", "minutes", "episode_seconds") if not getattr(self, n) > 0]
        if bad:
            raise ValueError(f"prediction settings must be positive: {', '.join(bad)}")


# --- Vehicles --------------------------------------------------------------------------------------


def training_vehicles(bundle: Bundle) -> dict[str, VehicleConfig]:
    """Training fleet configurations by vehicle id, from the bundle's provenance labels ``[m, f, s]``."""
    labels = bundle.manifest.provenance.get("vehicles", {})
    return {vid: VehicleConfig.parse(label.strip("[]")) for vid, label in labels.items()}


def nearest_training_vehicle(config: VehicleConfig, fleet: dict[str, VehicleConfig]) -> dict[str, Any]:
    """The training vehicle closest in the normalised configuration space; refuses an identical one."""
    if not fleet:
        return {}
    dist = {vid: config.distance(c) for vid, c in fleet.items()}
    vid = min(dist, key=dist.__getitem__)
    if dist[vid] < 1e-9:
        raise ValueError(
            f"novel vehicle {config.label()} equals training vehicle {vid}: it would not test transfer"
        )
    return {"vehicle": vid, "config": fleet[vid].label(), "normalized_distance": dist[vid]}


# --- Split -----------------------------------------------------------------------------------------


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


def trajectory_logs(logs: Sequence[Log], starts: np.ndarray, length: int) -> list[Log]:
    """Trajectories of ``length`` rows from global ``starts``, as one log per source log that holds any;
    each trajectory is its own episode, so that no embedding window straddles two of them."""
    offsets = np.cumsum([0, *(len(log) for log in logs)])
    out = []
    for i, log in enumerate(logs):
        local = np.sort(starts[(starts >= offsets[i]) & (starts < offsets[i + 1])]) - offsets[i]
        if len(local):
            picked = log.select((local[:, None] + np.arange(length)).reshape(-1))
            out.append(replace(picked, episode=np.repeat(np.arange(len(local), dtype=np.int32), length)))
    return out


# --- One novel vehicle -----------------------------------------------------------------------------


@dataclass
class VehicleRun:
    """A novel vehicle's results: ``record`` (JSON) and the arrays behind the plots."""

    record: dict[str, Any]
    step_curves: dict[str, np.ndarray]  # model key -> (T,) pose MSE per horizon step
    paths: dict[str, np.ndarray]  # "truth" and model keys -> (P, T + 1, 2) x, y in the start frame (m)
    latent: dict[str, np.ndarray]  # "<set>_<mode>" -> (n, p) the vehicle's PCA coordinates


@dataclass(frozen=True)
class OneStep:
    """Teacher-forced one-step outputs of a basis on every transition of some windows: does it fit at all?"""

    G: torch.Tensor  # (n, 6, K_b) basis outputs at the true states
    y: torch.Tensor  # (n, 6) true increments x_{t+1} - s0 (m, rad)

    @classmethod
    def of(cls, basis: TerrainConditionedBasis, windows: TrajectorySegments) -> OneStep:
        x = windows.x.flatten(0, 1)
        with torch.no_grad():
            G = basis(x, windows.u.flatten(0, 1), windows.elev.flatten(0, 1), windows.sem.flatten(0, 1))
        return cls(G, increment_targets(x, windows.x_next.flatten(0, 1)))

    def r2(self, alpha: torch.Tensor) -> list[float]:
        """(6,) 1 - MSE / variance of each increment component under ``alpha`` (K_b,)."""
        residual = self.G @ alpha.to(self.G) - self.y
        return (1 - residual.square().mean(0) / self.y.var(0)).tolist()

    def position_errors(self, alpha: torch.Tensor) -> np.ndarray:
        """(n,) m, |[dx, dy, dz] predicted - true| of each transition under ``alpha`` (K_b,): the error
        :class:`client.adapt.OnlineAdaptation` tracks."""
        return (combine(self.G, alpha) - self.y)[:, :3].norm(dim=1).numpy()


@contextmanager
def _timed(seconds: dict[str, float], phase: str) -> Iterator[None]:
    start = time.perf_counter()
    yield
    seconds[phase] = round(time.perf_counter() - start, 2)


def _model_key(family: str, mode: str = "", subset: str = "") -> str:
    return "/".join(p for p in (family, mode, subset) if p)


@dataclass
class PreparedVehicle:
    """A collected novel vehicle up to its From Scratch training (:func:`prepare_vehicle`): its data,
    split, priors and the From Scratch trainings it needs (:attr:`jobs`)."""

    vehicle_id: str
    config: VehicleConfig
    data_dir: Path
    logs: list[Log]
    rows: Rows
    terrain_fn: MapTerrain
    split: Split
    sizes: dict[str, int]  # adaptation subset -> trajectories
    priors: dict[str, PriorResult]  # "<subset>/<mode>" -> the served prior
    seg_starts: np.ndarray  # (S,) global row starts of the From Scratch training segments
    scratch_segments: TrajectorySegments  # (S, rollout_steps) the From Scratch training data
    jobs: list[ScratchJob]
    seconds: dict[str, float]  # phase -> wall time (s)


@dataclass(frozen=True)
class ScratchJob:
    """One From Scratch training (model ``key`` of vehicle ``vehicle_id``). Picklable, so it runs in a
    worker process (:func:`train_scratch`) as it does in this one."""

    vehicle_id: str
    key: str
    seed: int
    groups: dict[str, TrajectorySegments]
    terrain_fn: MapTerrain
    cfg: FunctionEncoderConfig

    @property
    def name(self) -> str:
        return f"{self.vehicle_id} From Scratch (seed {self.seed})"

    def run(self, progress: ProgressFn | None = None) -> TrainResult:
        return train_function_encoder(self.groups, self.terrain_fn, self.cfg, self.seed, progress)


def prepare_vehicle(
    engine: PriorEngine,
    vehicle_id: str,
    config: VehicleConfig,
    data_dir: Path,
    settings: PredictionSettings,
) -> PreparedVehicle:
    """Load a collected novel vehicle, split its episodes, compute its priors and set up its From Scratch
    trainings."""
    models: TrainedModels = engine.models
    cfg = models.preset
    seconds: dict[str, float] = {}
    with _timed(seconds, "load_and_features"):
        dataset = Dataset.load(data_dir)
        if (dataset.manifest.patch_size, dataset.manifest.patch_resolution) != (
            cfg.patch.size,
            cfg.patch.resolution,
        ):
            raise ValueError(
                f"novel data patches are {dataset.manifest.patch_size} px at "
                f"{dataset.manifest.patch_resolution} m/px; the library uses {cfg.patch.size} px at "
                f"{cfg.patch.resolution} m/px"
            )
        logs = dataset.logs
        rows = Rows.build(logs, log_features(models.terrain, logs), models.basis.history)
        terrain_fn = MapTerrain(models.terrain, dataset.maps, cfg.patch.size, cfg.patch.resolution)
    window = cfg.encoder.window
    sizes = {"trajectories": settings.adapt_trajectories, "minute": minute_trajectories(settings, window)}
    split = split_episodes(
        logs,
        window=window,
        horizon=settings.horizon,
        adaptation=max(sizes.values()),
        scratch=settings.scratch_trajectories,
        heldout=settings.heldout_windows,
        seed=settings.seed,
    )
    adaptation = {name: trajectory_logs(logs, split.adapt_starts[:n], window) for name, n in sizes.items()}

    # VertiAKD: the served prior from each adaptation subset, with and without the configuration.
    priors: dict[str, PriorResult] = {}
    with _timed(seconds, "priors"):
        for subset, subset_logs in adaptation.items():
            for mode in MODES:
                priors[f"{subset}/{mode}"] = engine.prior(subset_logs, config if mode == "c" else None)

    # From Scratch: the vehicle's own basis, trained as the fleet's is, on its trajectories alone, once per
    # training seed (same data and split).
    fe = cfg.function_encoder.model_copy(update={"steps": settings.scratch_steps})
    seg_starts = chunk_starts(split.scratch_starts, settings.horizon, fe.rollout_steps)
    scratch_segments = rows.segments(seg_starts, fe.rollout_steps)
    groups = scratch_groups(scratch_segments, fe.traj_per_descriptor)
    jobs = [
        ScratchJob(vehicle_id, key, seed, groups, terrain_fn, fe)
        for key, seed in scratch_seeds(settings).items()
    ]
    return PreparedVehicle(
        vehicle_id,
        config,
        data_dir,
        logs,
        rows,
        terrain_fn,
        split,
        sizes,
        priors,
        seg_starts,
        scratch_segments,
        jobs,
        seconds,
    )


def _progress_sink(progress: Progress | None, job: ScratchJob) -> ProgressFn | None:
    """A training progress callback that shows ``job`` as its own task of ``progress``."""
    if progress is None:
        return None
    task = progress.add_task(job.name, total=job.cfg.steps)

    def on_step(done: int, total: int, loss: float) -> None:
        progress.update(task, completed=done, description=f"{job.name} loss {loss:.4f}")

    return on_step


def _train_in_worker(job: ScratchJob, threads: int, queue: Any) -> TrainResult:
    """A worker process's From Scratch training on ``threads`` torch threads, its progress sent to
    ``queue`` as (vehicle id, model key, steps done, total steps, loss) every 10 steps and at the end."""
    torch.set_num_threads(threads)
    retain_heap()

    def on_step(done: int, total: int, loss: float) -> None:
        if done % 10 == 0 or done == total:
            queue.put((job.vehicle_id, job.key, done, total, loss))

    return job.run(on_step)


def train_scratch(
    jobs: Sequence[ScratchJob], workers: int, progress: Progress | None = None
) -> Iterator[tuple[ScratchJob, TrainResult]]:
    """Train every From Scratch job, yielding each with its result as it completes.

    With ``workers`` > 1 the jobs run in that many spawned processes, the torch threads of this process
    shared out between them (at least one each): a training step gains little from a second thread, and
    two trainings side by side took 0.563 of the time of the same two one after the other (``python -m
    bench scratch``). A job's result does not depend on where it ran, given the same number of threads.
    With ``workers`` <= 1 they run here one after the other.
    """
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield job, job.run(_progress_sink(progress, job))
        return
    threads = max(1, torch.get_num_threads() // workers)
    sinks = {(j.vehicle_id, j.key): _progress_sink(progress, j) for j in jobs}
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()

        def drain() -> None:
            while not queue.empty():
                vid, key, done, total, loss = queue.get()
                sink = sinks[(vid, key)]
                if sink is not None:
                    sink(done, total, loss)

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            futures = {pool.submit(_train_in_worker, job, threads, queue): job for job in jobs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                drain()
                for future in done:
                    yield futures[future], future.result()
            drain()


def evaluate_vehicle(
    engine: PriorEngine,
    vehicle_id: str,
    config: VehicleConfig,
    data_dir: Path,
    settings: PredictionSettings,
    progress: Progress | None = None,
) -> VehicleRun:
    """Split, priors, From Scratch (trained here) and every model's prediction errors for one collected
    novel vehicle."""
    prep = prepare_vehicle(engine, vehicle_id, config, data_dir, settings)
    runs = {job.key: result for job, result in train_scratch(prep.jobs, 1, progress)}
    return score_vehicle(engine, prep, runs, settings, progress)


def score_vehicle(
    engine: PriorEngine,
    prep: PreparedVehicle,
    scratch_runs: dict[str, TrainResult],
    settings: PredictionSettings,
    progress: Progress | None = None,
    nearest_vehicle: str | None = None,
) -> VehicleRun:
    """Coefficients and every model's prediction errors for a prepared vehicle whose From Scratch bases
    (model key -> training result, one per job) are trained; with ``nearest_vehicle`` (a training vehicle
    id), also the library's alpha for that vehicle."""
    missing = sorted({j.key for j in prep.jobs} - set(scratch_runs))
    if missing:
        raise ValueError(f"{prep.vehicle_id}: From Scratch {missing} not trained")
    models: TrainedModels = engine.models
    cfg = models.preset
    vehicle_id, config, data_dir = prep.vehicle_id, prep.config, prep.data_dir
    logs, rows, terrain_fn, split, sizes, priors = (
        prep.logs,
        prep.rows,
        prep.terrain_fn,
        prep.split,
        prep.sizes,
        prep.priors,
    )
    seg_starts, scratch_segments, seconds = prep.seg_starts, prep.scratch_segments, prep.seconds
    # Each training's own wall time; where several ran side by side, they overlapped.
    seconds["scratch_training"] = round(sum(run.seconds for run in scratch_runs.values()), 2)
    seeds = {job.key: job.seed for job in prep.jobs}
    fe = prep.jobs[0].cfg
    lam, coef_cfg = fe.ridge_lambda, cfg.coefficients
    windows = rows.segments(split.eval_starts, settings.horizon)
    refinements: dict[str, dict[str, Any]] = {}

    def library_alpha(
        name: str, basis: TerrainConditionedBasis, eqn2: torch.Tensor, starts: np.ndarray
    ) -> torch.Tensor:
        """An Eqn. 2 alpha (K_b,) refined on the windows at ``starts``, as the coefficient library is made.
        Each model draws its refinement windows from its own stream, seeded by the run's seed and its name:
        that draw alone moves a 64-step error by 3-4%, so it must not depend on which models came before
        (the number of From Scratch seeds)."""
        rng = np.random.default_rng([settings.seed, zlib.crc32(name.encode())])
        alpha, refinements[name] = refine_on_windows(
            basis,
            eqn2,
            rows,
            starts,
            settings.horizon,
            terrain_fn,
            coef_cfg,
            rng,
        )
        return alpha

    with _timed(seconds, "coefficients"):
        scratch_alphas = {
            key: library_alpha(
                key, run.basis, fit_coefficients(run.basis, scratch_segments, lam), split.scratch_starts
            )
            for key, run in scratch_runs.items()
        }
        own_eqn2 = fit_coefficients(models.basis, scratch_segments, lam)
        own_alpha = library_alpha("own_alpha", models.basis, own_eqn2, split.scratch_starts)
        oracle_eqn2 = fit_coefficients(models.basis, windows, lam)
        oracle_alpha = library_alpha("oracle_alpha", models.basis, oracle_eqn2, split.eval_starts)

    candidates: dict[str, tuple[str, TerrainConditionedBasis, torch.Tensor]] = {}
    for key, res in priors.items():
        subset, mode = key.split("/")
        label = f"VertiAKD ({MODES[mode]}, {_subset_label(subset, settings)})"
        candidates[_model_key("vertiakd", mode, subset)] = (
            label,
            models.basis,
            torch.from_numpy(res.alpha_prior),
        )
    for k in range(models.descriptors.k):
        candidates[_model_key(f"descriptor{k}")] = (f"Descriptor {k}", models.basis, models.alphas[k])
    for key, run in scratch_runs.items():
        label = "From Scratch" if len(seeds) == 1 else f"From Scratch (seed {seeds[key]})"
        candidates[key] = (label, run.basis, scratch_alphas[key])
    # References that bound what any prior on the fleet basis can do: the fleet's mean alpha, alpha fitted
    # as the library's are on the From Scratch data and on the held-out windows themselves, and alpha = 0.
    candidates["fleet_mean"] = ("Fleet mean alpha", models.basis, models.fleet_alpha)
    candidates["own_alpha"] = ("Fleet basis, alpha from the From Scratch data", models.basis, own_alpha)
    candidates["oracle_alpha"] = (
        "Fleet basis, alpha fitted on the held-out windows",
        models.basis,
        oracle_alpha,
    )
    # The paper's alpha (Eqn. 2 alone) on the same windows: what the refinement adds, on the near and
    # the far horizon and on the predicted travel.
    candidates["oracle_eqn2"] = (
        "Fleet basis, Eqn. 2 alpha on the held-out windows (not refined)",
        models.basis,
        oracle_eqn2,
    )
    # Trivial identifications the SWD weighting must beat: the configuration's nearest training vehicle
    # (its descriptors weighted by how many of its windows each holds), and Eqn. 2 on the same 3
    # adaptation trajectories the prior sees, its ridge centred on zero and on alpha_prior.
    composition = models.descriptors.composition()
    if nearest_vehicle is not None:
        counts = np.array([float(d["vehicles"].get(nearest_vehicle, 0)) for d in composition])
        if counts.sum() > 0:
            candidates["nearest_vehicle"] = (
                f"Nearest training vehicle's descriptors ({nearest_vehicle})",
                models.basis,
                alpha_prior(counts, models.alphas),
            )
    adapt_segments = rows.segments(split.adapt_starts[: sizes["trajectories"]], cfg.encoder.window)
    prior_c = torch.from_numpy(priors["trajectories/c"].alpha_prior).to(models.fleet_alpha)
    candidates["adapt_eqn2"] = (
        "Eqn. 2 on the adaptation trajectories",
        models.basis,
        fit_coefficients(models.basis, adapt_segments, lam),
    )
    candidates["adapt_eqn2_centred"] = (
        "Eqn. 2 on the adaptation trajectories, ridge centred on alpha_prior",
        models.basis,
        fit_coefficients(models.basis, adapt_segments, lam, centre=prior_c),
    )
    candidates["zero_motion"] = (
        "Zero motion (alpha = 0)",
        models.basis,
        torch.zeros_like(models.fleet_alpha),
    )

    eval_task = progress.add_task(f"{vehicle_id} evaluate", total=len(candidates)) if progress else None
    results: dict[str, dict[str, Any]] = {}
    curves: dict[str, np.ndarray] = {}
    per_window: dict[str, np.ndarray] = {}  # (W,) pose MSE of each held-out window, for paired statistics
    shorter = shorter_horizons(settings.horizon)
    # (W,) pose MSE over each window's first h steps: where the simulator is still predictable
    early: dict[int, dict[str, np.ndarray]] = {h: {} for h in shorter}
    bases = [models.basis, *(run.basis for run in scratch_runs.values())]
    one_step = {id(b): OneStep.of(b, windows) for b in bases}
    with _timed(seconds, "evaluation"):
        for key, (label, basis, alpha) in candidates.items():
            errors = prediction_errors(basis, alpha, windows, terrain_fn, settings.horizon)
            per_window[key] = errors.pose_sq.mean(axis=(1, 2))
            for h in shorter:
                early[h][key] = errors.pose_sq[:, :h].mean(axis=(1, 2))
            results[key] = {
                "label": label,
                "alpha": alpha.double().tolist(),
                "errors": errors.summary(),
                "pose_mse_per_window": per_window[key].tolist(),  # (W,), for paired analyses afterwards
                "pose_mse_by_world": {
                    world: float(per_window[key][np.asarray(windows.world_ids) == world].mean())
                    for world in sorted(set(windows.world_ids))
                },
                "one_step_r2": one_step[id(basis)].r2(alpha),
            }
            curves[key] = errors.pose_sq.mean(axis=(0, 2))
            if progress is not None and eval_task is not None:
                progress.advance(eval_task)

    paths = _paths(candidates, windows.select(slice(0, settings.path_windows)), terrain_fn, split, priors)
    latent = {
        key.replace("/", "_"): models.descriptors.project(res.embeddings)
        for key, res in priors.items()
        if res.embeddings is not None
    }

    record = {
        "vehicle_id": vehicle_id,
        "config": config.as_array().tolist(),
        "label": config.label(),
        "out_of_training_range": config.out_of_range(),
        "data": {
            "dir": str(data_dir),
            "logs": [
                {"world": log.meta.world_id, "transitions": len(log), "episodes": len(log.meta.episode_end)}
                for log in logs
            ],
        },
        "split": {
            "adaptation_trajectories": sizes,
            "adaptation_transitions": {name: n * cfg.encoder.window for name, n in sizes.items()},
            "scratch_trajectories": len(split.scratch_starts),
            "scratch_segments": len(seg_starts),
            "heldout_windows": len(split.eval_starts),
            "shortfalls": split.shortfalls,
            "episodes": {role: [asdict(e) for e in refs] for role, refs in split.roles.items()},
        },
        "priors": {key: res.record() for key, res in priors.items()},
        "scratch_training": {
            key: {"seed": seeds[key], "first_loss": run.losses[0], "final_loss": run.losses[-1]}
            for key, run in scratch_runs.items()
        },
        "coefficient_refinement": refinements,
        "models": results,
        "acceptance": _acceptance(priors, per_window, settings.seed),
        "acceptance_by_horizon": {str(h): _acceptance(priors, early[h], settings.seed) for h in shorter},
        "wall_s": seconds,
    }
    return VehicleRun(record, curves, paths, latent)


def scratch_groups(segments: TrajectorySegments, least: int) -> dict[str, TrajectorySegments]:
    """From Scratch's training groups: its segments by world, a world with fewer than ``least`` segments
    joining the largest group (all in one group if no world has enough)."""
    ids = np.asarray(segments.world_ids)
    worlds, counts = np.unique(ids, return_counts=True)
    big = [str(w) for w, n in zip(worlds, counts, strict=True) if n >= least]
    if not big:
        return {"scratch": segments}
    largest = str(worlds[np.argmax(counts)])
    owner = {str(w): (str(w) if str(w) in big else largest) for w in worlds}
    return {
        g: segments.select(torch.from_numpy(np.flatnonzero([owner[w] == g for w in ids.tolist()])))
        for g in big
    }


def scratch_seeds(settings: PredictionSettings) -> dict[str, int]:
    """Model key -> training seed of each From Scratch basis: ``scratch`` for the run's own seed (the one
    plotted), ``scratch/seed{s}`` for the extra seeds."""
    seeds = [settings.seed + i for i in range(settings.scratch_seeds)]
    return {("scratch" if i == 0 else f"scratch/seed{s}"): s for i, s in enumerate(seeds)}


def minute_trajectories(settings: PredictionSettings, window: int) -> int:
    """Trajectories of ``window`` steps that hold at least ``adapt_minutes`` of driving."""
    return math.ceil(settings.adapt_minutes * 60 / DT / window)


def _subset_label(subset: str, settings: PredictionSettings) -> str:
    if subset == "trajectories":
        return f"{settings.adapt_trajectories} traj"
    return f"{settings.adapt_minutes:g} min"


def _paths(
    candidates: dict[str, tuple[str, TerrainConditionedBasis, torch.Tensor]],
    windows: TrajectorySegments,
    terrain_fn: MapTerrain,
    split: Split,
    priors: dict[str, PriorResult],
) -> dict[str, np.ndarray]:
    """Planar paths (P, T + 1, 2) in each window's start frame: the truth, VertiAKD (config given, main
    prior), its best-weighted descriptor and From Scratch."""
    best = priors["trajectories/c"].retained[0]
    keys = [_model_key("vertiakd", "c", "trajectories"), _model_key(f"descriptor{best}"), "scratch"]
    start = windows.poses[:, :1].double()
    # The pose after the last step is the last recorded pose composed with its x_{t+1}.
    last = compose(windows.poses[:, -1:].double(), windows.x_next[:, -1:].double())
    truth = torch.cat([windows.poses.double(), last], 1)
    out = {"truth": relative_motion(start.expand_as(truth), truth)[..., :2].numpy()}
    for key in keys:
        _, basis, alpha = candidates[key]
        with torch.no_grad():
            pred = rollout(
                basis,
                alpha,
                windows.x[:, 0],
                windows.poses[:, 0],
                windows.u,
                lambda poses: terrain_fn(windows.world_ids, poses),
                (windows.elev[:, 0], windows.sem[:, 0]),
            ).poses.double()
        out[key] = relative_motion(start.expand_as(pred), pred)[..., :2].numpy()
    return out


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int, resamples: int = 2000) -> dict[str, float]:
    """Mean of a - b over paired samples (W,) with a 95% percentile-bootstrap interval (seeded).

    Both models are scored on the same held-out windows, so their difference is far less noisy than
    either mean: the interval says whether a gain of a few percent is more than window-to-window noise.
    """
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(f"paired samples must be two (W,) arrays with W >= 2, got {a.shape} and {b.shape}")
    diff = a - b
    idx = np.random.default_rng(seed).integers(0, diff.size, size=(resamples, diff.size))
    lo, hi = np.percentile(diff[idx].mean(axis=1), [2.5, 97.5])
    return {"mean": float(diff.mean()), "ci95_low": float(lo), "ci95_high": float(hi)}


def held_out_choice(
    candidates: np.ndarray, ours: np.ndarray, seed: int, splits: int = 500
) -> dict[str, float]:
    """How much of "the best descriptor" is chosen in hindsight: over random halves of the held-out windows,
    the descriptor with the lowest mean on one half is scored on the other, against ``ours`` there.

    Args:
        candidates: (D, W) per-window pose MSE of each candidate descriptor.
        ours: (W,) per-window pose MSE of VertiAKD on the same windows.

    Returns the mean relative gain of ``ours`` over the descriptor chosen on the other half and over the
    best one on the scored half itself (hindsight, as the acceptance compares), and how often the two
    choices agree. When the descriptors differ by less than window-to-window noise, the hindsight best
    wins by selection alone and the choice made on other windows agrees little more than by chance.
    """
    if candidates.ndim != 2 or ours.shape != (candidates.shape[1],) or candidates.shape[1] < 4:
        raise ValueError(
            f"need (D, W) candidates and (W,) ours with W >= 4, got {candidates.shape} and {ours.shape}"
        )
    rng = np.random.default_rng(seed)
    w = candidates.shape[1]
    chosen_gain, hindsight_gain, agree = [], [], []
    for _ in range(splits):
        order = rng.permutation(w)
        a, b = order[: w // 2], order[w // 2 :]
        chosen = int(np.argmin(candidates[:, a].mean(axis=1)))
        on_b = candidates[:, b].mean(axis=1)
        mine = float(ours[b].mean())
        chosen_gain.append(1.0 - mine / float(on_b[chosen]))
        hindsight_gain.append(1.0 - mine / float(on_b.min()))
        agree.append(chosen == int(np.argmin(on_b)))
    return {
        "gain_over_chosen_on_other_half": float(np.mean(chosen_gain)),
        "gain_over_hindsight_best": float(np.mean(hindsight_gain)),
        "choice_agreement": float(np.mean(agree)),
        "splits": splits,
    }


def shorter_horizons(horizon: int) -> tuple[int, ...]:
    """The horizons below ``horizon`` at which the acceptance is also judged: a quarter and a half of it.

    Far ahead, part of any model's error comes from how trajectories under the same commands part
    (``vertiakd study divergence``), which the vehicle's configuration does not decide; the shorter
    horizons show what it does decide.
    """
    return tuple(h for h in sorted({horizon // 4, horizon // 2}) if 0 < h < horizon)


def identification(prior: PriorResult, descriptor_mse: dict[int, float]) -> dict[str, Any]:
    """How well the SWD identifies the vehicle: the Spearman correlation between a descriptor's SWD and its
    pose MSE (the paper: smaller SWD, lower error), over the retained and over all descriptors; the
    spread of the retained ones' MSE (worst over best); and the effective number of retained descriptors,
    1 / sum w^2 of their renormalised weights."""
    from scipy.stats import spearmanr

    def rho(scores: list[DescriptorScore]) -> float | None:
        if len(scores) < 3:
            return None  # a rank correlation of two points says nothing
        value = spearmanr([d.swd for d in scores], [descriptor_mse[d.descriptor] for d in scores]).statistic
        return None if not np.isfinite(value) else float(value)

    retained = [d for d in prior.descriptors if d.retained]
    errors = [descriptor_mse[d.descriptor] for d in retained]
    weights = np.array([d.weight for d in retained])
    weights = weights / weights.sum()
    return {
        "swd_mse_spearman_retained": rho(retained),
        "swd_mse_spearman_all": rho(prior.descriptors),
        "retained_count": len(retained),
        "retained_mse_spread": max(errors) / min(errors),
        "retained_effective_number": float(1.0 / (weights**2).sum()),
    }


def _acceptance(
    priors: dict[str, PriorResult],
    per_window: dict[str, np.ndarray],
    seed: int,
) -> dict[str, Any]:
    """Issue 3's acceptance for the main prior (adaptation trajectories), in both modes: VertiAKD beats the
    best retained descriptor, and From Scratch beats VertiAKD (pose MSE: the mean of ``per_window``, (W,)
    per model key), each with the paired 95% interval of the difference over the held-out windows. From
    Scratch is the mean over its training seeds (per window, then overall): the expected error of one From
    Scratch training run."""

    def mse(key: str) -> float:
        return float(per_window[key].mean())

    out: dict[str, Any] = {}
    seeds = [k for k in per_window if k == "scratch" or k.startswith("scratch/")]
    scratch_windows = np.mean([per_window[k] for k in seeds], axis=0)
    scratch = float(scratch_windows.mean())
    every = [mse(_model_key(f"descriptor{k}")) for k in range(len(priors["trajectories/c"].descriptors))]
    for mode in MODES:
        key = _model_key("vertiakd", mode, "trajectories")
        ours = mse(key)
        retained = priors[f"trajectories/{mode}"].retained
        best_k = min(retained, key=lambda k: mse(_model_key(f"descriptor{k}")))
        best_key = _model_key(f"descriptor{best_k}")
        best = mse(best_key)
        out[mode] = {
            "vertiakd_mse": ours,
            "best_retained_descriptor": best_k,
            "best_retained_mse": best,
            "best_any_descriptor_mse": min(every),
            "gain_over_best_retained": 1.0 - ours / best,
            "vertiakd_beats_best_retained": ours < best,
            "vertiakd_minus_best_retained": paired_difference(per_window[key], per_window[best_key], seed),
            "best_retained_held_out_choice": held_out_choice(
                np.stack([per_window[_model_key(f"descriptor{k}")] for k in retained]), per_window[key], seed
            ),
            **identification(
                priors[f"trajectories/{mode}"],
                {k: mse(_model_key(f"descriptor{k}")) for k in range(len(every))},
            ),
            "scratch_mse": scratch,
            "scratch_seed_mse": {k: mse(k) for k in seeds},
            "scratch_beats_vertiakd": scratch < ours,
            "scratch_minus_vertiakd": paired_difference(scratch_windows, per_window[key], seed),
        }
    return out


# --- The whole run ---------------------------------------------------------------------------------


def run_prediction(
    bundle_dir: str | Path,
    novel: Sequence[VehicleConfig],
    out_dir: str | Path,
    settings: PredictionSettings,
    worlds: Sequence[WorldSpec] | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Table I for every ``novel`` configuration: collect (under ``out_dir/novel``), evaluate, then write
    ``report.md``, ``results.json`` and the PNG plots to ``out_dir``. Returns the results document.
    ``worlds`` default to :func:`vertiakd.experiments.worlds.default_worlds`.
    """
    if not novel:
        raise ValueError("name at least one novel vehicle configuration")
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundle = Bundle.open(bundle_dir)
    simulator = require_this_simulator(bundle)
    engine = PriorEngine.from_bundle(bundle)
    cfg = engine.models.preset
    worlds = list(worlds) if worlds else default_worlds(bundle)
    fleet = training_vehicles(bundle)
    nearest = {f"novel-{i}": nearest_training_vehicle(c, fleet) for i, c in enumerate(novel)}
    training = trained_on(bundle)

    phases: dict[str, float] = {}
    prepared: list[PreparedVehicle] = []
    progress = progress_display(console)
    with progress:
        overall = progress.add_task("novel vehicles", total=len(novel))
        with _timed(phases, "collect_and_prepare"):
            for i, config in enumerate(novel):
                vid = f"novel-{i}"
                progress.update(overall, description=f"novel vehicles: collecting {vid} {config.label()}")
                t0 = time.perf_counter()
                collect(
                    [(vid, config)],
                    worlds,
                    out / "novel" / vid,
                    preset_name=cfg.name,
                    minutes=settings.minutes / len(worlds),
                    seed=settings.seed,
                    workers=settings.workers,
                    show_progress=False,
                    episode_seconds=settings.episode_seconds,
                )
                collect_s = round(time.perf_counter() - t0, 2)
                prep = prepare_vehicle(engine, vid, config, out / "novel" / vid, settings)
                prep.seconds = {"collect": collect_s, **prep.seconds}
                prepared.append(prep)
        # Every vehicle's From Scratch trainings in parallel processes; a vehicle is scored here as soon as
        # its own are done, while the others still train.
        progress.update(overall, description="novel vehicles: From Scratch training")
        trained: dict[str, dict[str, TrainResult]] = {p.vehicle_id: {} for p in prepared}
        by_id = {p.vehicle_id: p for p in prepared}
        scored: dict[str, VehicleRun] = {}
        jobs = [job for p in prepared for job in p.jobs]
        with _timed(phases, "scratch_training_and_scoring"):
            for job, result in train_scratch(jobs, settings.workers, progress):
                trained[job.vehicle_id][job.key] = result
                prep = by_id[job.vehicle_id]
                if len(trained[prep.vehicle_id]) < len(prep.jobs):
                    continue
                progress.update(overall, description=f"novel vehicles: evaluating {prep.vehicle_id}")
                nearest_id = nearest[prep.vehicle_id].get("vehicle")
                run = score_vehicle(engine, prep, trained[prep.vehicle_id], settings, progress, nearest_id)
                run.record["nearest_training_vehicle"] = nearest[prep.vehicle_id]
                scored[prep.vehicle_id] = run
                progress.advance(overall)
    runs = [scored[p.vehicle_id] for p in prepared]

    with_plots = time.perf_counter()
    plot_error_vs_horizon(runs, out / "error_vs_horizon.png")
    plot_paths(runs, out / "paths.png")
    plot_latent(engine, runs, out / "latent.png")
    results = {
        "bundle": {
            "dir": str(bundle_dir),
            "version": bundle.version,
            "preset": cfg.name,
            "simulator": simulator,
        },
        "settings": asdict(settings),
        "worlds": [{"world_id": w.world_id, "in_training": w.world_id in training} for w in worlds],
        "metric": {
            "headline": "predicted vs true pose after each step, relative to the window's start pose, "
            "[x, y, z] m^2 and [roll, pitch, yaw] rad^2, mean over the 6 components and "
            f"{settings.horizon} steps per window; mean and std over held-out windows",
            "step": "[dx, dy, dz] m^2, [roll', pitch', dyaw] rad^2 of every step in its own "
            "body frame, same averaging",
            "acceptance": "on the prior from the adaptation trajectories, per mode (c: config given, "
            "u: not): VertiAKD < best retained descriptor, From Scratch < VertiAKD (pose MSE)",
        },
        "vehicles": [r.record for r in runs],
        "library": library_diagnostics(engine, bundle),
        "acceptance": _overall([r.record["acceptance"] for r in runs])
        | {
            "by_horizon": {
                str(h): _overall([r.record["acceptance_by_horizon"][str(h)] for r in runs])
                for h in shorter_horizons(settings.horizon)
            }
        },
        "wall_s": {},
        "phases_s": phases,
    }
    return write_report(out, results, render_report, start, with_plots)


def horizon_diagnosis(vehicle: dict[str, Any], mode: str) -> dict[str, Any]:
    """Why the full-horizon acceptance went as it did, from one ``results["vehicles"]`` entry: the forward
    travel (predicted over true) of VertiAKD, the best retained descriptor and From Scratch, and each one's
    pose MSE over the first quarter of the horizon, with the alpha refined on the held-out windows
    themselves (``oracle_alpha``) as the most any weighting of the fleet basis reaches there. From Scratch
    is the mean over its training seeds, as in the acceptance.

    Far ahead, the simulator's divergence rewards a prediction pulled towards the start
    (:func:`shorter_horizons`): a full-horizon winner that travels less than VertiAKD and loses to it over
    the first quarter won by shrinking, not by knowing the vehicle better.
    """
    models, a = vehicle["models"], vehicle["acceptance"][mode]
    horizon = len(models["scratch"]["errors"]["pose"]["step_mse"])
    early = (shorter_horizons(horizon) or (horizon,))[0]
    keys = {
        "vertiakd": [_model_key("vertiakd", mode, "trajectories")],
        "best_retained": [_model_key(f"descriptor{a['best_retained_descriptor']}")],
        "scratch": list(a["scratch_seed_mse"]),
        "oracle_alpha": ["oracle_alpha"],
    }

    def travel(group: list[str]) -> float:
        return float(np.mean([models[k]["errors"]["forward_travel_ratio"] for k in group]))

    def first(group: list[str]) -> float:
        return float(np.mean([np.mean(models[k]["errors"]["pose"]["step_mse"][:early]) for k in group]))

    return {
        "early_horizon": early,
        "travel": {name: travel(group) for name, group in keys.items()},
        "early_mse": {name: first(group) for name, group in keys.items()},
        "oracle_early_gain_over_vertiakd": 1.0 - first(keys["oracle_alpha"]) / first(keys["vertiakd"]),
    }


def _overall(per_vehicle: list[dict[str, Any]]) -> dict[str, bool]:
    """Both acceptance criteria over every vehicle and mode."""
    return {
        crit: all(a[crit] for modes in per_vehicle for a in modes.values())
        for crit in ("vertiakd_beats_best_retained", "scratch_beats_vertiakd")
    }


def library_diagnostics(engine: PriorEngine, bundle: Bundle) -> dict[str, Any]:
    """What any prior has to work with: the encoder's held-out separation, the descriptors' make-up and how
    far apart their coefficient vectors are."""
    alphas = engine.models.alphas.double()
    distance = torch.cdist(alphas, alphas) / alphas.norm(dim=1).mean()
    separation = [s for _, s in bundle.manifest.metrics.get("encoder", {}).get("separation", [])]
    return {
        "encoder_best_separation": max(separation) if separation else None,
        "descriptors": engine.models.descriptors.composition(),
        "alpha_relative_distance": distance.tolist(),
        "alpha_max_relative_distance": float(distance.max()),
    }


# --- Report and plots ------------------------------------------------------------------------------


def _fmt(summary: dict[str, Any], part: str) -> str:
    return f"{summary[part]['mse']:.4f} ± {summary[part]['std']:.4f}"


def _interval(d: dict[str, float]) -> str:
    return f"{d['mean']:+.4f} [{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}]"


def _rho(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.2f}"


def render_report(results: dict[str, Any]) -> str:
    """``report.md``: the Table I blocks per vehicle and mode, references, acceptance and wall times."""
    s = results["settings"]
    lines = [
        "# Kinodynamic prediction accuracy on novel vehicles (paper Table I)",
        "",
        f"Bundle `{results['bundle']['version'][:12]}` ({results['bundle']['preset']} preset), "
        f"simulator `{results['bundle']['simulator']}`. Worlds: "
        + ", ".join(w["world_id"] + ("" if w["in_training"] else " (unseen)") for w in results["worlds"])
        + f". {s['horizon']}-step autoregressive prediction from the true start of every held-out window "
        "with its recorded controls, terrain re-read at predicted poses.",
        "",
        f"**Pose MSE** (headline): {results['metric']['headline']}. **x_{{t+1}} MSE**: "
        f"{results['metric']['step']}.",
        "",
        f"VertiAKD's prior comes from {s['adapt_trajectories']} trajectories of the new vehicle (and, below, "
        f"from {s['adapt_minutes']:g} min); From Scratch trains a function encoder on "
        f"{s['scratch_trajectories']} of its trajectories ({s['scratch_steps']} steps"
        + (f", {s['scratch_seeds']} training seeds" if s["scratch_seeds"] > 1 else "")
        + "). Adaptation, From Scratch and held-out data never share an episode.",
        "",
    ]
    for v in results["vehicles"]:
        models, priors = v["models"], v["priors"]
        split = v["split"]
        lines += [
            f"## {v['label']}",
            "",
            f"{split['heldout_windows']} held-out windows; adaptation trajectories "
            + ", ".join(f"{n} ({k})" for k, n in split["adaptation_trajectories"].items())
            + f"; From Scratch {split['scratch_trajectories']} trajectories. Wall time (s): "
            + ", ".join(f"{k} {t:.1f}" for k, t in v["wall_s"].items())
            + ".",
            "",
        ]
        if v["out_of_training_range"]:
            lines += ["Outside the training ranges: " + "; ".join(v["out_of_training_range"]), ""]
        lines += [
            "| Configuration | Model | SWD | Weight | Pose MSE ± std | x_{t+1} MSE ± std |",
            "|---|---|---|---|---|---|",
        ]
        for mode, mode_label in MODES.items():
            prior = priors[f"trajectories/{mode}"]
            main = models[_model_key("vertiakd", mode, "trajectories")]
            lines.append(
                f"| {v['label']} {mode_label} | **{main['label']}** | – | – | "
                f"**{_fmt(main['errors'], 'pose')}** | {_fmt(main['errors'], 'step')} |"
            )
            for d in prior["descriptors"]:
                if d["retained"]:
                    m = models[_model_key(f"descriptor{d['descriptor']}")]
                    lines.append(
                        f"| | {m['label']} | {d['swd']:.4f} | {d['weight']:.3f} | "
                        f"{_fmt(m['errors'], 'pose')} | {_fmt(m['errors'], 'step')} |"
                    )
        scratch = models["scratch"]
        seed_mse = next(iter(v["acceptance"].values()))["scratch_seed_mse"]
        if len(seed_mse) == 1:
            lines.append(
                f"| | **From Scratch** | – | – | **{_fmt(scratch['errors'], 'pose')}** | "
                f"{_fmt(scratch['errors'], 'step')} |"
            )
        else:
            runs = sorted(seed_mse.values())
            lines.append(
                f"| | **From Scratch, mean of {len(runs)} training seeds** | – | – | "
                f"**{np.mean(runs):.4f}** (seeds {runs[0]:.4f} to {runs[-1]:.4f}) | – |"
            )
        worlds = sorted(models["scratch"]["pose_mse_by_world"])
        # The first quarter of the horizon, where the simulator still tells vehicles apart; among the
        # fleet-basis rows, the alpha refined on the held-out windows is the most any weighting could reach.
        early = shorter_horizons(s["horizon"])[:1]
        lines += [
            "",
            "Every model; one-step R² is teacher-forced on the held-out transitions (dx, dy, dyaw); travel "
            "is the predicted forward travel over the horizon (sum of dx) over the true one; "
            + "".join(f"first {h} is the pose MSE over the first {h} steps; " for h in early)
            + "pose MSE by world; the median is over the held-out windows' pose MSE:",
            "",
            "| Model | Pose MSE ± std | median | "
            + "".join(f"first {h} | " for h in early)
            + "x_{t+1} MSE ± std | one-step R² | travel | "
            + " | ".join(worlds)
            + " |",
            "|---|---|---|" + "---|" * len(early) + "---|---|---|" + "---|" * len(worlds),
        ]
        for m in models.values():
            r2 = m["one_step_r2"]
            steps = np.asarray(m["errors"]["pose"]["step_mse"])
            lines.append(
                f"| {m['label']} | {_fmt(m['errors'], 'pose')} | {m['errors']['pose']['median']:.4f} | "
                + "".join(f"{steps[:h].mean():.4f} | " for h in early)
                + f"{_fmt(m['errors'], 'step')} | "
                f"{r2[0]:.2f}, {r2[1]:.2f}, {r2[5]:.2f} | {m['errors']['forward_travel_ratio']:.2f} | "
                + " | ".join(f"{m['pose_mse_by_world'][w]:.3f}" for w in worlds)
                + " |"
            )
        lines += ["", "Acceptance (prior from the adaptation trajectories):", ""]
        for mode, a in v["acceptance"].items():
            h = a["best_retained_held_out_choice"]
            lines.append(
                f"- {MODES[mode]}: VertiAKD {a['vertiakd_mse']:.4f} vs best retained descriptor "
                f"{a['best_retained_descriptor']} {a['best_retained_mse']:.4f} "
                f"(gain {100 * a['gain_over_best_retained']:+.1f}%, "
                f"{'beats' if a['vertiakd_beats_best_retained'] else 'does NOT beat'} it); From Scratch "
                f"{a['scratch_mse']:.4f} {'beats' if a['scratch_beats_vertiakd'] else 'does NOT beat'} "
                f"VertiAKD. Paired over the held-out windows (mean, 95% interval): VertiAKD - best "
                f"{_interval(a['vertiakd_minus_best_retained'])}, From Scratch - VertiAKD "
                f"{_interval(a['scratch_minus_vertiakd'])}. Best retained descriptor chosen on one half of "
                "the windows, scored on the other: VertiAKD gains "
                f"{100 * h['gain_over_chosen_on_other_half']:+.1f}% "
                f"over it ({100 * h['gain_over_hindsight_best']:+.1f}% over the hindsight best of that half; "
                f"same choice in {100 * h['choice_agreement']:.0f}% of {h['splits']} splits)"
            )
            if "retained_effective_number" in a:
                lines.append(
                    f"  - identification: Spearman(SWD, MSE) {_rho(a['swd_mse_spearman_retained'])} over "
                    f"the {a['retained_count']} retained descriptors, "
                    f"{_rho(a['swd_mse_spearman_all'])} over all; "
                    f"retained MSE worst/best {a['retained_mse_spread']:.2f}, effective number of retained "
                    f"descriptors {a['retained_effective_number']:.1f}"
                )
        lines.append(f"- Why, over the full {s['horizon']} steps:")
        for mode in v["acceptance"]:
            d = horizon_diagnosis(v, mode)
            travel, early_mse = d["travel"], d["early_mse"]
            lines.append(
                f"  - {MODES[mode]}: forward travel predicted over true: VertiAKD "
                f"{travel['vertiakd']:.2f}, best retained descriptor {travel['best_retained']:.2f}, From "
                f"Scratch {travel['scratch']:.2f}; over the first {d['early_horizon']} steps VertiAKD "
                f"{early_mse['vertiakd']:.4f}, that descriptor {early_mse['best_retained']:.4f}, From "
                f"Scratch {early_mse['scratch']:.4f}; the alpha refined on the held-out windows themselves "
                f"gains {100 * d['oracle_early_gain_over_vertiakd']:+.1f}% over VertiAKD there"
            )
        for h, modes in v["acceptance_by_horizon"].items():
            lines.append(f"- Over the first {h} steps only:")
            for mode, a in modes.items():
                lines.append(
                    f"  - {MODES[mode]}: VertiAKD {a['vertiakd_mse']:.4f}, best retained descriptor "
                    f"{a['best_retained_descriptor']} {a['best_retained_mse']:.4f} "
                    f"(gain {100 * a['gain_over_best_retained']:+.1f}%, paired "
                    f"{_interval(a['vertiakd_minus_best_retained'])}; chosen on the other half "
                    f"{100 * a['best_retained_held_out_choice']['gain_over_chosen_on_other_half']:+.1f}%), "
                    f"From Scratch {a['scratch_mse']:.4f} (From Scratch - VertiAKD "
                    f"{_interval(a['scratch_minus_vertiakd'])})"
                )
        if split["shortfalls"]:
            lines += ["", "Data shortfalls: " + "; ".join(split["shortfalls"])]
        lines.append("")
    lib = results["library"]
    sep = lib["encoder_best_separation"]
    lines += [
        "## What the prior works with",
        "",
        f"Mobility encoder held-out separation (silhouette of conditional embeddings by vehicle-world "
        f"group, best evaluation): {'n/a' if sep is None else f'{sep:.3f}'}. {len(lib['descriptors'])} "
        f"descriptors; largest distance between two descriptors' alpha*: "
        f"{lib['alpha_max_relative_distance']:.3f} of the mean |alpha*|.",
        "",
        "| Descriptor | Windows | Worlds | Vehicles |",
        "|---|---|---|---|",
    ]
    for d in lib["descriptors"]:
        lines.append(
            f"| {d['descriptor']} | {d['size']} | "
            + ", ".join(f"{k} {n}" for k, n in d["worlds"].items())
            + " | "
            + ", ".join(f"{k} {n}" for k, n in d["vehicles"].items())
            + " |"
        )
    lines.append("")
    acc = results["acceptance"]
    lines += [
        "## Summary",
        "",
        f"- VertiAKD beats the best retained descriptor on every vehicle and mode: "
        f"{'yes' if acc['vertiakd_beats_best_retained'] else 'no'}",
        f"- From Scratch beats VertiAKD on every vehicle and mode: "
        f"{'yes' if acc['scratch_beats_vertiakd'] else 'no'}",
        *(
            f"- Over the first {h} steps: VertiAKD beats the best retained descriptor on every vehicle and "
            f"mode: {'yes' if a['vertiakd_beats_best_retained'] else 'no'}; From Scratch beats VertiAKD: "
            f"{'yes' if a['scratch_beats_vertiakd'] else 'no'}"
            for h, a in acc["by_horizon"].items()
        ),
        f"- Total wall time {results['wall_s']['total']:.1f} s: collection and preparation "
        f"{results['phases_s']['collect_and_prepare']:.1f} s, From Scratch training and scoring "
        f"{results['phases_s']['scratch_training_and_scoring']:.1f} s ({s['workers']} processes).",
        "",
        "Plots: `error_vs_horizon.png`, `paths.png`, `latent.png`; every number in `results.json`.",
        "",
    ]
    return "\n".join(lines)


def _curve_keys(run: VehicleRun) -> list[str]:
    retained = run.record["priors"]["trajectories/c"]["retained"]
    return [
        _model_key("vertiakd", "c", "trajectories"),
        _model_key("vertiakd", "u", "trajectories"),
        *(_model_key(f"descriptor{k}") for k in retained),
        "scratch",
        "zero_motion",
    ]


def plot_error_vs_horizon(runs: Sequence[VehicleRun], path: Path) -> None:
    """Pose MSE per horizon step (log scale), one panel per vehicle."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4), squeeze=False)
    for ax, run in zip(axes[0], runs, strict=True):
        steps = np.arange(1, len(run.step_curves["scratch"]) + 1)
        for key in _curve_keys(run):
            style = {"scratch": "k-", "zero_motion": ":"}.get(key, "--" if key.startswith("desc") else "-")
            ax.plot(steps, run.step_curves[key], style, label=run.record["models"][key]["label"], lw=1.4)
        ax.set_yscale("log")
        ax.set_xlabel("horizon step")
        ax.set_ylabel("pose MSE (m², rad²)")
        ax.set_title(run.record["label"])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_paths(runs: Sequence[VehicleRun], path: Path) -> None:
    """Predicted vs true planar paths of a few held-out windows, in each window's start frame."""
    cols = max(len(r.paths["truth"]) for r in runs)
    fig, axes = plt.subplots(len(runs), cols, figsize=(3.6 * cols, 3.4 * len(runs)), squeeze=False)
    for row, run in zip(axes, runs, strict=True):
        for j, ax in enumerate(row):
            if j >= len(run.paths["truth"]):
                ax.axis("off")
                continue
            for key, xy in run.paths.items():
                label = "truth" if key == "truth" else run.record["models"][key]["label"]
                ax.plot(xy[j, :, 0], xy[j, :, 1], "k-" if key == "truth" else "-", label=label, lw=1.3)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{run.record['label']} window {j}", fontsize=8)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        row[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_latent(engine: PriorEngine, runs: Sequence[VehicleRun], path: Path) -> None:
    """PCA (first two components) of the training embeddings coloured by descriptor, with each novel
    vehicle's embeddings (adaptation minute: crosses, adaptation trajectories: stars); conditional and
    unconditional spaces."""
    arrays = engine.models.descriptors.arrays
    labels = arrays["labels"]
    fig, axes = plt.subplots(2, len(runs), figsize=(4.5 * len(runs), 8), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for col, run in enumerate(runs):
        for row, mode in enumerate(MODES):
            ax = axes[row][col]
            coords = arrays[f"coords_{mode}"]
            for k in range(engine.models.descriptors.k):
                member = coords[labels == k]
                ax.scatter(member[:, 0], member[:, 1], s=4, alpha=0.35, color=cmap(k % 10), label=f"D{k}")
            minute, traj = run.latent[f"minute_{mode}"], run.latent[f"trajectories_{mode}"]
            ax.scatter(minute[:, 0], minute[:, 1], marker="x", color="k", s=18, label="new: minute")
            ax.scatter(traj[:, 0], traj[:, 1], marker="*", color="red", s=90, label="new: trajectories")
            ax.set_title(f"{run.record['label']} ({MODES[mode]})", fontsize=9)
            ax.set_xlabel("PC 1")
            ax.set_ylabel("PC 2")
        axes[0][col].legend(fontsize=6, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
