"""One config system with two named presets, ``quick`` (2 CPU cores, the default) and ``paper`` (GPU).

Every size used by the pipeline is a preset value here, never a constant in the code that uses it.
Units are given in the field comments. ``preset(name)`` is the only way to obtain one; overrides go
through :func:`with_overrides` (validated) so the config hash (``Preset.digest``) always names what ran.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

# --- State, control and time contract (docs/design.md, section 3) ---------------------------------
DT = 0.1  # s, control and recording period (10 Hz)
STATE_DIM = 8  # x_t = [0, 0, 0, roll, pitch, 0, yaw_rate, v]
NEXT_STATE_DIM = 6  # x_{t+1} = [dx, dy, dz, roll', pitch', dyaw] in the gravity-aligned body frame of t
CONTROL_DIM = 2  # u_t = [steer, speed], each normalised to [-1, 1]
# The paper calls a transition token p_t = [x_t, u_t, x_{t+1}] an element of R^18, but its own
# definitions give 8 + 2 + 6 = 16. We follow the definitions: a transition token has 16 entries.
TOKEN_DIM = STATE_DIM + CONTROL_DIM + NEXT_STATE_DIM

# Physical limits behind the normalised controls (also documented in sim/vehicle.py).
MAX_STEER_RAD = 0.45  # rad, front wheel angle at steer = +-1 (positive steers left)
MAX_SPEED_MPS = 5.0  # m/s, the speed scale of the throttle u[1] = +-1 (sim/vehicle.py: no speed loop)

CONFIG_FIELDS = ("mass_scale", "tire_friction", "spring_scale")
# Training ranges of c = [mass_scale, tire_friction, spring_scale] (paper, Sec. IV-A).
CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "mass_scale": (0.5, 2.0),
    "tire_friction": (0.6, 0.9),
    "spring_scale": (0.6, 1.8),
}
# What the simulator builds and drives (tests/sim/test_vehicle.py drives every corner with finite states):
# novel vehicles may lie outside the training ranges, the fleet's models then extrapolate.
SIM_RANGES: dict[str, tuple[float, float]] = {
    "mass_scale": (0.25, 4.0),
    "tire_friction": (0.2, 1.5),
    "spring_scale": (0.3, 3.6),
}


# A vehicle id, the one rule of the HTTP API, the Zenoh key expressions and the registry: 1-64 letters,
# digits, '.', '_' or '-', starting with a letter or digit (so never "." or ".."), with no "/", "*", "$",
# "?", "#" or "@": safe in a URL path, as one key-expression chunk and as a file name.
VEHICLE_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"  # for OpenAPI; use is_vehicle_id in code
VEHICLE_ID_RULE = "1-64 of A-Z a-z 0-9 . _ - starting alphanumeric"  # what is_vehicle_id takes, in words
_VEHICLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def is_vehicle_id(value: object) -> bool:
    """Whether ``value`` is a vehicle id (:data:`VEHICLE_ID_PATTERN`, the whole string: a trailing
    newline, which ``$`` lets through, is refused)."""
    return isinstance(value, str) and _VEHICLE_ID.fullmatch(value) is not None


# The largest entry any configuration may hold: a vehicle of ten times the nominal mass or stiffness, or
# a friction coefficient of ten, is no vehicle; far larger values overflow the embeddings' float32.
CONFIG_MAX = 10.0


class ConfigRangeError(ValueError):
    """A vehicle configuration entry lies outside the simulator's ranges."""


class StuckRule(BaseModel):
    """When a vehicle is stuck: over the last ``window_s`` it moved less than ``distance_m`` while
    commanded at least ``command_mps`` on average (and, for a vehicle that turns on the spot, turned less
    than ``turn_rad``). Data collection ends such an episode (:func:`sim.collect.record`) and the vehicle
    client such a run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_s: float = Field(default=3.0, gt=0)  # s
    distance_m: float = Field(default=0.2, ge=0)  # m, planar
    command_mps: float = Field(default=0.5, ge=0)  # m/s, mean commanded speed over the window
    # rad of summed |yaw change| over the window: a skid-steered vehicle pivoting is not stuck
    turn_rad: float = Field(default=0.5, ge=0)

    def is_stuck(self, moved_m: float, mean_command_mps: float, turned_rad: float = 0.0) -> bool:
        """Whether ``moved_m`` m of planar motion and ``turned_rad`` rad of summed |yaw change| over
        ``window_s`` at a mean commanded ``mean_command_mps`` m/s mean stuck (``turned_rad`` 0: the
        rotation is not counted, as for a car that cannot turn on the spot)."""
        return (
            moved_m < self.distance_m and turned_rad < self.turn_rad and mean_command_mps >= self.command_mps
        )


class VehicleConfig(BaseModel):
    """Physical configuration c = [mass_scale, tire_friction, spring_scale] of one vehicle."""

    model_config = ConfigDict(frozen=True, allow_inf_nan=False)

    mass_scale: float = Field(
        gt=0,
        le=CONFIG_MAX,
        description="vehicle mass / nominal vehicle mass (a payload on the sprung chassis)",
    )
    tire_friction: float = Field(gt=0, le=CONFIG_MAX, description="tyre friction coefficient")
    spring_scale: float = Field(gt=0, le=CONFIG_MAX, description="suspension stiffness / nominal stiffness")

    @classmethod
    def parse(cls, text: str) -> VehicleConfig:
        """Parse ``"0.6,0.75,1.2"`` (mass_scale, tire_friction, spring_scale)."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 3:
            raise ValueError(
                f"vehicle configuration needs 3 comma-separated numbers "
                f"{CONFIG_FIELDS}, got {len(parts)}: {text!r}"
            )
        try:
            values = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError(f"vehicle configuration {text!r} is not numeric") from exc
        return cls.from_array(values)

    @classmethod
    def from_array(cls, values: np.ndarray | list[float] | tuple[float, ...]) -> VehicleConfig:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
        if arr.shape != (3,):
            raise ValueError(f"vehicle configuration must have 3 entries {CONFIG_FIELDS}, got {arr.shape}")
        return cls(**dict(zip(CONFIG_FIELDS, (float(v) for v in arr), strict=True)))

    def as_array(self) -> np.ndarray:
        """(3,) float64 in CONFIG_FIELDS order."""
        return np.array([self.mass_scale, self.tire_friction, self.spring_scale], dtype=np.float64)

    def normalized(self) -> np.ndarray:
        """(3,) min-max normalised to [0, 1] over the training ranges (values outside map outside)."""
        lo = np.array([CONFIG_RANGES[f][0] for f in CONFIG_FIELDS])
        hi = np.array([CONFIG_RANGES[f][1] for f in CONFIG_FIELDS])
        return (self.as_array() - lo) / (hi - lo)

    def distance(self, other: VehicleConfig) -> float:
        """Euclidean distance to ``other`` between the normalised configurations (:meth:`normalized`)."""
        return float(np.linalg.norm(self.normalized() - other.normalized()))

    def out_of_range(self, ranges: dict[str, tuple[float, float]] = CONFIG_RANGES) -> list[str]:
        """Names and values of entries outside ``ranges`` (default the training ranges; empty when all
        are inside)."""
        problems = []
        for name in CONFIG_FIELDS:
            lo, hi = ranges[name]
            value = getattr(self, name)
            if not lo - 1e-9 <= value <= hi + 1e-9:
                problems.append(f"{name}={value:g} outside [{lo:g}, {hi:g}]")
        return problems

    def require_simulable(self) -> VehicleConfig:
        """This configuration, if the simulator supports it (SIM_RANGES); else ConfigRangeError."""
        problems = self.out_of_range(SIM_RANGES)
        if problems:
            raise ConfigRangeError(
                "vehicle configuration outside the ranges the simulator supports: " + "; ".join(problems)
            )
        return self

    def label(self) -> str:
        return f"[{self.mass_scale:g}, {self.tire_friction:g}, {self.spring_scale:g}]"


# --- Preset sections ----------------------------------------------------------------------------


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PatchConfig(_Section):
    size: int = Field(gt=0)  # px, side of the square vehicle-aligned terrain patch
    resolution: float = Field(gt=0)  # m/px
    # Elevation is stored in metres relative to the terrain height under the vehicle and divided by
    # this global scale (then clipped) to reach [-1, 1] (paper: "globally normalized").
    elevation_scale: float = 1.0  # m that maps to +-1
    local_map_size: int = Field(gt=0)  # px, side of the world-aligned local map the vehicle publishes

    @property
    def extent(self) -> float:
        """Side of the patch in metres."""
        return self.size * self.resolution


class AutoencoderConfig(_Section):
    feature_shape: tuple[int, int, int]  # (C, H, W) of the encoder's spatial feature map
    hidden: int  # channels of the hidden conv layers
    lr: float = 1e-4
    batch: int = 64
    steps: int  # gradient steps per autoencoder


class EncoderConfig(_Section):
    blocks: int = 4
    d: int = 32
    heads: int = 4
    ffn: int = 128  # hidden width of each Transformer block's feed-forward network (paper: unstated)
    window: int = 64  # L, transitions per trajectory window
    margin: float = 2.0  # triplet margin delta
    # "fixed": the paper's delta for every negative. "config": a negative from another vehicle on
    # similar terrain gets delta times its configuration distance to the anchor over the fleet's largest
    # (normalised configurations), so that distances between vehicles grow with their physical
    # difference instead of being pushed to one margin (:func:`vertiakd.triplets.triplet_margins`).
    margin_grading: Literal["fixed", "config"] = "fixed"
    w_u: float = 1.0
    w_c: float = 1.0
    w_v: float = 0.1
    var_target: float = 1.0  # rho of L_var
    config_hidden: tuple[int, int, int] = (3, 8, 32)  # config MLP sizes, Tanh
    adaln_scale: float = 0.5
    null_p: float = 0.1  # probability of the null configuration embedding in training
    candidates: int = 32  # candidate windows per anchor
    pool_refresh: int  # iterations between refreshes of the candidate pool
    pool_size: int = 2048  # windows in the candidate pool (anchors and candidates are drawn from it)
    val_fraction: float = Field(default=0.2, gt=0, lt=1)  # episodes held out for early stopping
    eval_windows: int = 1024  # held-out windows scored at each evaluation (a seeded subsample)
    lr: float = 1e-4
    batch: int = 128
    max_iters: int
    eval_every: int
    patience: int = 10  # evaluations without improvement before early stopping
    # False: train all max_iters and keep the last weights. Graded margins trade the vehicle-world
    # separation that early stopping selects on for graded distances between vehicles.
    early_stopping: bool = True


class DescriptorConfig(_Section):
    pca_dims: int  # dimensions kept by PCA
    k_min: int = 2
    k_max: int  # KMeans K searched in [k_min, k_max] by silhouette
    swd_projections: int  # random projections of the sliced Wasserstein distance
    retain_weight: float = 0.9  # keep the top descriptors whose cumulative weight exceeds this
    window_stride: int  # transitions between consecutive embedding windows
    silhouette_sample: int = 4000  # windows scored per K when choosing K (a seeded subsample)
    ood_quantile: float = Field(default=0.95, gt=0, lt=1)  # quantile of in-fleet SWDs used as OOD threshold
    ood_repeats: int = 64  # held-out subsets drawn to calibrate the OOD threshold


class FunctionEncoderConfig(_Section):
    n_basis: int = 8
    dt: float = DT  # s, RK4 step
    # one of vertiakd.integrators.INTEGRATORS (a test keeps the two lists equal); the paper integrates rk4
    integrator: Literal["euler", "midpoint", "rk4"] = "rk4"
    ridge_lambda: float = 1e-3
    feature_dim: int = 16  # state, control and fused terrain features
    hidden: int  # width of each basis MLP
    # Previous steps over which the change of [yaw rate, speed] extends the basis' state input
    # (function_encoder.with_history; 0: the paper's x_t alone).
    # The paper's state holds no acceleration, and a motor-driven car's next step depends on it
    # (``vertiakd study history`` measures what the previous steps add).
    history: int = Field(default=1, ge=0)
    descriptors_per_step: int = 2
    traj_per_descriptor: int = 12
    example_traj: int = 3
    rollout_steps: int = 16
    steps: int  # gradient steps
    lr: float = 1e-3
    # Added to the pipeline seed for this stage's initialisation and draws only: another function
    # encoder on the same descriptors (``vertiakd train --reuse B --set function_encoder.seed_offset=1``).
    seed_offset: int = Field(default=0, ge=0)


class CoefficientsConfig(_Section):
    """How alpha*_k of the coefficient library is computed: Eqn. 2, then refined on rollouts.

    The refinement rolls out ``refine_horizon`` steps, the horizon the function encoder is trained on,
    from every segment of that length in the sampled windows. Refined on whole 64-step windows instead,
    the alphas learned to shrink the predicted motion: far ahead, the trajectories of nearly identical
    vehicles part, and a prediction pulled towards the start scores better there while it predicts
    the first steps worse.
    """

    refine_steps: int = Field(default=40, ge=0)  # Adam steps on the rollout pose error (0: Eqn. 2 alone)
    refine_lr: float = Field(default=0.02, gt=0)  # Adam step size on the (dimensionless) coefficients
    refine_trajectories: int = Field(default=128, ge=1)  # windows of L per descriptor (seeded subsample)
    # steps of each refinement rollout; every window of L is cut into L // refine_horizon segments
    refine_horizon: int = Field(default=16, ge=1)
    # Adam steps between re-reads of the terrain at the predicted poses: re-encoding the patches was
    # two thirds of a step, and ten steps of lr 0.02 move the predicted poses little.
    refine_terrain_every: int = Field(default=10, ge=1)


class RLSConfig(_Section):
    # lambda of P_0 = lambda^-1 I in Algorithm 1 (the paper leaves it open): how much the prior is trusted.
    # A small lambda lets the first update of 10 transitions all but replace the prior; a large one stops
    # RLS from moving (bundles/README.md).
    prior_lambda: float = Field(default=10.0, gt=0)
    buffer: int = 10  # B, transitions per update
    forgetting: float = 0.98  # gamma in (0, 1]
    noise: float = 1e-2  # Q = noise * I
    p_max: float = 1e6  # bound on the covariance trace under forgetting
    # Reject a transition whose innovation has chi-square (6 dof) above this; inf disables the gate.
    outlier_chi2: float = 50.0


class CollectConfig(_Section):
    fleet_size: int = 5  # training vehicles, sampled from CONFIG_RANGES
    worlds: tuple[str, ...]  # "SEED:DIFFICULTY" of the training worlds
    minutes: float  # simulated minutes per vehicle and world
    episode_seconds: float  # s, longest episode before a fresh start pose
    novel_minutes: float  # simulated minutes for each novel vehicle in evaluation


class EvalConfig(_Section):
    horizon: int = 64  # steps of autoregressive prediction
    scratch_trajectories: int  # trajectories of `horizon` steps that train the From Scratch baseline
    heldout_windows: int = 100  # held-out windows of `horizon` steps scored per novel vehicle (at most)


class Preset(_Section):
    name: Literal["quick", "paper"]
    seed: int = 0
    patch: PatchConfig
    autoencoder: AutoencoderConfig
    encoder: EncoderConfig
    descriptors: DescriptorConfig
    function_encoder: FunctionEncoderConfig
    coefficients: CoefficientsConfig = CoefficientsConfig()
    rls: RLSConfig
    collect: CollectConfig
    eval: EvalConfig

    @property
    def digest(self) -> str:
        """Content hash of the full config (sha256 of its canonical JSON)."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def _quick() -> Preset:
    return Preset(
        name="quick",
        patch=PatchConfig(size=32, resolution=0.1, local_map_size=128),
        # Every served prior encodes all patches of its log, so the autoencoders are as narrow as keeps
        # Table I's accuracy; with ~100x fewer steps than the paper, Adam runs at 1e-3, not 1e-4
        # (the measurements behind these values: bundles/README.md).
        autoencoder=AutoencoderConfig(feature_shape=(4, 8, 8), hidden=4, steps=2000, lr=1e-3),
        # Two blocks of a narrower FFN halve an iteration; the paper's lr 1e-4 does not separate the
        # vehicles in a few hundred iterations, and 2400 iterations make the SWD weights less flat.
        encoder=EncoderConfig(
            blocks=2,
            ffn=64,
            lr=2e-3,
            batch=64,
            pool_refresh=100,
            max_iters=2400,
            eval_every=50,
            eval_windows=512,
        ),
        # The K range must hold the silhouette's peak for the rule to choose K.
        descriptors=DescriptorConfig(pca_dims=8, k_max=20, swd_projections=64, window_stride=16),
        # Each rollout step re-crops and encodes its patches, so steps are dear; half as many predicted
        # worse at both of Table I's horizons.
        function_encoder=FunctionEncoderConfig(hidden=64, steps=3000, lr=3e-3),
        rls=RLSConfig(),
        collect=CollectConfig(
            worlds=("1:low", "2:mid", "3:high"), minutes=3.0, episode_seconds=60.0, novel_minutes=80.0
        ),
        # The paper's 400 From Scratch trajectories and 200 held-out windows, with the 10 adaptation
        # trajectories, need about 66 simulated minutes per novel vehicle; 80 leave room for episodes
        # that end early (rollover, stuck).
        eval=EvalConfig(scratch_trajectories=400, heldout_windows=200),
    )


def _paper() -> Preset:
    return Preset(
        name="paper",
        patch=PatchConfig(size=128, resolution=0.025, local_map_size=512),
        autoencoder=AutoencoderConfig(feature_shape=(18, 16, 16), hidden=32, steps=20000),
        encoder=EncoderConfig(pool_refresh=1000, max_iters=100_000, eval_every=1000),
        descriptors=DescriptorConfig(pca_dims=16, k_max=32, swd_projections=128, window_stride=8),
        function_encoder=FunctionEncoderConfig(hidden=128, steps=2000),
        rls=RLSConfig(),
        collect=CollectConfig(
            worlds=("1:low", "2:mid", "3:high", "4:mid", "5:high"),
            minutes=30.0,
            episode_seconds=120.0,
            novel_minutes=110.0,
        ),
        eval=EvalConfig(scratch_trajectories=400, heldout_windows=200),
    )


PRESETS = {"quick": _quick, "paper": _paper}


def with_overrides(cfg: Preset, assignments: Sequence[str]) -> Preset:
    """``cfg`` with each ``SECTION.FIELD=VALUE`` (or ``FIELD=VALUE``) of ``assignments`` applied and the
    whole preset validated again. VALUE is read as JSON (``3000``, ``0.5``, ``[1, 2]``), else as text.
    Raises a ValueError naming the assignment that is malformed, unknown or invalid."""
    data = cfg.model_dump(mode="json")
    for assignment in assignments:
        path, sep, text = assignment.partition("=")
        keys = path.strip().split(".")
        if not sep or not all(keys):
            raise ValueError(f"override {assignment!r} must read SECTION.FIELD=VALUE")
        node = data
        for depth, key in enumerate(keys):
            if not isinstance(node, dict) or key not in node:
                raise ValueError(f"override {assignment!r}: the preset has no {'.'.join(keys[: depth + 1])}")
            if depth < len(keys) - 1:
                node = node[key]
        try:
            node[keys[-1]] = json.loads(text)
        except json.JSONDecodeError:
            node[keys[-1]] = text
    try:
        return Preset.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"overrides {list(assignments)} give an invalid preset: {problems}") from None


def preset(name: str = "quick") -> Preset:
    """The named preset (``quick`` or ``paper``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
