"""One MPPI control step on the CPU: ``client.mppi.MPPI`` against ``pytorch_mppi.MPPI`` driving the same
dynamics and cost, and against the floor set by the step's floating-point work.

Target: K = 256 samples, T = 20 steps in at most 50 ms median (20 Hz) on 2 threads, terrain
conditioning included. Everything is measured on 2 threads and again on 1, with the load average
recorded: on a machine whose cores are busy elsewhere, 1 thread is often the faster setting.

Both controllers get the same callables, K, T, lambda, noise sigma (white, as pytorch_mppi samples it)
and bounds; the cost is :class:`client.costs.NavigationCost` on a 20 m s-curve. Rows:

* ``proxy``: dynamics representative of the learned model: 8 tanh MLPs 32-64-64-6 (stacked weights,
  batched ``baddbmm``) on [ODE state (6), x_t (8), u (2), terrain features (16)], integrated with RK4
  over dt = 0.1 s and combined with a coefficient vector alpha (8,). Per step the terrain features are
  sampled bilinearly at the predicted (x, y) from a precomputed (16, 128, 128) feature grid
  (``GridMap.sample``, i.e. ``grid_sample``). As in the real model, the part of the first layer fed by
  the inputs held over the step (x_t, u, terrain) is computed once per step, not at every RK4 stage.
* ``function_encoder``: :class:`vertiakd.function_encoder.TerrainConditionedBasis` at the quick preset's
  sizes (random weights) on a map-wide feature map: each step crops K rotated feature patches at the
  predicted poses.
* ``proxy_traced``: the proxy through ``torch.jit.trace`` (one trace per K), MPPI unchanged.
* ``client_dynamics``: the vehicle client's dynamics, :class:`client.dynamics.FunctionEncoderDynamics`
  (quick sizes, random weights, traced), on a random local map of the preset's size; its per-map cost
  (``TerrainField``: the map encoded in 4 orientations), paid once per control step, is
  ``client_set_map_ms``.

K = 256, 512 and 1024 on 2 threads; K = 256 on 1 thread and for the traced proxy. The client's dynamics
also with 1 intra-op thread and MPPI ``workers = 2`` (two rollout threads over halves of the samples),
K = 256, 512 and 1024: the other way to put both cores to work. The target is judged on the faster of
the two.

The floor: FLOPs of the proxy's MLP matmuls per step (x K x T x 4 RK4 stages x 8 bases) at the matmul
rate measured here with a large ``torch.mm`` on the same threads. ``floor_ms`` counts the full 32-input
first layer at every stage; ``executed_floor_ms`` counts what the proxy computes (that layer split).
"""

from __future__ import annotations

import math
import os
import statistics
import time
import warnings
from collections.abc import Callable
from functools import partial
from typing import Any

import pytorch_mppi
import torch
from torch import Tensor

from bench.common import matmul_gflops
from client.costs import POSE_DIM, NavigationCost, ReferencePath
from client.dynamics import FunctionEncoderDynamics
from client.mppi import MPPI, Dynamics, MPPIConfig
from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder
from vertiakd.config import DT, NEXT_STATE_DIM, preset
from vertiakd.frames import compose
from vertiakd.function_encoder import TerrainConditionedBasis, advance, initial_state, input_dim
from vertiakd.heap import retain_heap
from vertiakd.integrators import rk4_step
from vertiakd.patches import GridMap, patch_offsets

# 2: all of this machine's cores (the target's setting). 1: the client shares the cores with the
# simulator, and with every core busy, intra-op threads wait on each other (several times slower).
TARGET_THREADS = 2
THREADS = (TARGET_THREADS, 1)
HORIZON = 20
SAMPLES = (256, 512, 1024)
WARMUP = 3
REPEATS = 20
TARGET_MS = 50.0
WORKERS = 2  # MPPI rollout workers (threads over chunks of the samples), one per core
N_BASIS = 8
HIDDEN = 64
TERRAIN_CHANNELS = 16
MAP_CELLS = 128  # per side of the local feature map
MAP_RESOLUTION = 0.2  # m per cell: a 25.6 m map around the vehicle covers a 2 s horizon at 5 m/s
X_DIM = input_dim(preset("quick").function_encoder.history)  # the basis' state input x_in (8 + 2H)
PACKED_DIM = POSE_DIM + X_DIM  # the client's sample state [world pose (6), x_in]
HELD_INPUTS = X_DIM + 2 + TERRAIN_CHANNELS  # x_in, u, terrain: held over a step (zero-order hold)
MLP_INPUTS = NEXT_STATE_DIM + HELD_INPUTS


def _linear(n_basis: int, fan_in: int, fan_out: int, gen: torch.Generator) -> Tensor:
    """Stacked (n_basis, fan_in, fan_out) weights initialised like nn.Linear."""
    bound = 1.0 / math.sqrt(fan_in)
    return (torch.rand(n_basis, fan_in, fan_out, generator=gen) * 2 - 1) * bound


def _split(state: Tensor) -> tuple[Tensor, Tensor]:
    """Packed states (K, 6 + X_DIM) -> world poses (K, 6) and state inputs x_in (K, X_DIM)."""
    return state[:, :POSE_DIM], state[:, POSE_DIM:]


def _advance(pose: Tensor, x: Tensor, x_next: Tensor) -> Tensor:
    """Packed next state from the world pose (K, 6), state input x_in (K, X_DIM) and predicted x_{t+1}
    (K, 6)."""
    return torch.cat([compose(pose, x_next), advance(x, x_next, DT)], 1)


class ProxyDynamics:
    """``(state (K, n), u (K, 2), t) -> state (K, n)``: 8 batched tanh MLPs (6 + 26 + X_DIM)-64-64-6
    with RK4."""

    def __init__(self, seed: int = 0) -> None:
        gen = torch.Generator().manual_seed(seed)
        w_in = _linear(N_BASIS, MLP_INPUTS, HIDDEN, gen)
        self.w_ode, self.w_held = w_in[:, :NEXT_STATE_DIM], w_in[:, NEXT_STATE_DIM:]
        self.b_in = torch.zeros(N_BASIS, 1, HIDDEN)
        self.w_hidden, self.b_hidden = _linear(N_BASIS, HIDDEN, HIDDEN, gen), torch.zeros(N_BASIS, 1, HIDDEN)
        self.w_out, self.b_out = (
            _linear(N_BASIS, HIDDEN, NEXT_STATE_DIM, gen),
            torch.zeros(N_BASIS, 1, NEXT_STATE_DIM),
        )
        self.alpha = torch.rand(N_BASIS, generator=gen) / N_BASIS
        features = torch.randn(TERRAIN_CHANNELS, MAP_CELLS, MAP_CELLS, generator=gen)
        half = MAP_CELLS * MAP_RESOLUTION / 2
        self.terrain = GridMap(features, (-half, -half), MAP_RESOLUTION)

    def __call__(self, state: Tensor, u: Tensor, t: int) -> Tensor:
        pose, x = _split(state)
        e = self.terrain.sample(pose[:, 0], pose[:, 1])  # (K, 16) at the predicted positions
        held = torch.cat([x, u, e], 1).expand(N_BASIS, -1, -1)  # (8, K, HELD_INPUTS)
        h_in = torch.baddbmm(self.b_in, held, self.w_held)  # (8, K, 64), once per step

        def rates(s: Tensor) -> Tensor:  # ODE state (8, K, 6) -> ds/dt (8, K, 6)
            z = torch.tanh(torch.baddbmm(h_in, s, self.w_ode))
            z = torch.tanh(torch.baddbmm(self.b_hidden, z, self.w_hidden))
            return torch.baddbmm(self.b_out, z, self.w_out)

        s0 = initial_state(x)  # (K, 6)
        increments = rk4_step(rates, s0.expand(N_BASIS, -1, -1), DT) - s0  # (8, K, 6)
        x_next = s0 + torch.einsum("b,bkj->kj", self.alpha, increments)
        return _advance(pose, x, x_next)

    @staticmethod
    def flops_per_sample_step() -> tuple[int, int]:
        """(full, executed) matmul FLOPs of one dynamics call for one sample, all bases and RK4 stages."""
        per_eval = 2 * (MLP_INPUTS * HIDDEN + HIDDEN * HIDDEN + HIDDEN * NEXT_STATE_DIM)
        full = 4 * N_BASIS * per_eval
        per_stage = 2 * (NEXT_STATE_DIM * HIDDEN + HIDDEN * HIDDEN + HIDDEN * NEXT_STATE_DIM)
        executed = N_BASIS * (4 * per_stage + 2 * HELD_INPUTS * HIDDEN)
        return full, executed


class EncoderDynamics:
    """The function encoder as MPPI dynamics, feature patches cropped per step from a map-wide feature map."""

    def __init__(self, seed: int = 0) -> None:
        torch.manual_seed(seed)  # the module's own initialisation draws from the global generator
        cfg = preset("quick")
        self.feature_shape = cfg.autoencoder.feature_shape
        self.basis = TerrainConditionedBasis.from_config(cfg.function_encoder, self.feature_shape).eval()
        self.alpha = torch.rand(self.basis.n_basis) / self.basis.n_basis
        c, h, w = self.feature_shape
        # Each feature pixel spans patch side / feature side; the map-wide grid has that spacing and
        # twice the local map's extent, so that rollouts stay on it.
        res = cfg.patch.size * cfg.patch.resolution / h
        tiles = 2 * math.ceil(cfg.patch.local_map_size * cfg.patch.resolution / (h * res))
        maps = torch.randn(2, tiles, tiles, c, h, w)  # elevation and semantic features, tile by tile
        hwc = maps.permute(1, 4, 2, 5, 0, 3).reshape(tiles * h, tiles * w, 2 * c)
        half = tiles * h * res / 2
        # Channels-last storage: grid_sample then reads each point's channels from one place (~25% faster).
        self.features = GridMap(hwc.contiguous().permute(2, 0, 1), (-half, -half), res)
        self.forward, self.left = patch_offsets(h, res)

    def _crop(self, pose: Tensor) -> tuple[Tensor, Tensor]:
        """Elevation and semantic feature patches (K, C, h, w) at the poses, rows forward, columns left."""
        yaw = pose[:, 5, None, None]
        cos, sin = torch.cos(yaw), torch.sin(yaw)
        wx = pose[:, 0, None, None] + cos * self.forward - sin * self.left
        wy = pose[:, 1, None, None] + sin * self.forward + cos * self.left
        values = self.features.sample(wx, wy).permute(0, 3, 1, 2)  # (K, 2C, h, w)
        c = self.feature_shape[0]
        return values[:, :c], values[:, c:]

    def __call__(self, state: Tensor, u: Tensor, t: int) -> Tensor:
        pose, x = _split(state)
        h = self.basis.features(x, u, *self._crop(pose))
        G = self.basis.increments(x, h)  # (K, 6, K_b)
        return _advance(pose, x, initial_state(x) + G @ self.alpha)


def client_dynamics(
    seed: int = 0, preset_name: str = "quick", device: torch.device | str = "cpu"
) -> tuple[FunctionEncoderDynamics, Callable[[], None]]:
    """The client's dynamics at a preset's sizes (random weights) on ``device``, and its per-map step."""
    torch.manual_seed(seed)
    cfg = preset(preset_name)
    basis = TerrainConditionedBasis.from_config(cfg.function_encoder, cfg.autoencoder.feature_shape)
    elev, rgb = (ConvAutoencoder(kind, cfg.patch.size, cfg.autoencoder) for kind in ("elevation", "rgb"))
    terrain = TerrainEncoder(elev, rgb, cfg.patch.elevation_scale)
    alpha = torch.rand(basis.n_basis) / basis.n_basis
    dynamics = FunctionEncoderDynamics(basis, terrain, cfg.patch, alpha, device=device)
    n = cfg.patch.local_map_size
    half = n * cfg.patch.resolution / 2
    local_map = GridMap(
        torch.cat([torch.randn(1, n, n) * 0.2, torch.rand(3, n, n) * 255]),
        (-half, -half),
        cfg.patch.resolution,
    )
    pose = torch.zeros(POSE_DIM)

    def set_map() -> None:
        dynamics.set_map(local_map, pose)

    set_map()
    return dynamics, set_map


def _times_ms(*fns: Callable[[], object]) -> list[list[float]]:
    """Wall times (ms) of REPEATS calls of each function after WARMUP, interleaved so that a change
    in the machine's load hits every function alike."""
    for _ in range(WARMUP):
        for fn in fns:
            fn()
    out: list[list[float]] = [[] for _ in fns]
    for _ in range(REPEATS):
        for fn, times in zip(fns, out, strict=True):
            start = time.perf_counter()
            fn()
            times.append((time.perf_counter() - start) * 1e3)
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    ordered = sorted(ms)
    return {
        "median_ms": round(statistics.median(ordered), 2),
        "p90_ms": round(ordered[math.ceil(0.9 * len(ordered)) - 1], 2),
    }


def _controllers(
    dynamics: Dynamics, cost: NavigationCost, k: int, workers: int = 1
) -> tuple[MPPI, pytorch_mppi.MPPI]:
    # As the vehicle client runs it: the navigation cost scores each rollout in one call.
    cfg = MPPIConfig(
        samples=k, horizon=HORIZON, noise_smoothing=0.0, time_invariant_cost=True, workers=workers
    )
    ours = MPPI(dynamics, cost.running, cost.terminal, cfg)
    sigma = torch.tensor(cfg.noise_sigma)
    theirs = pytorch_mppi.MPPI(
        dynamics,
        cost.running,
        nx=PACKED_DIM,
        noise_sigma=torch.diag(sigma.square()),
        num_samples=k,
        horizon=HORIZON,
        lambda_=cfg.temperature,
        u_min=torch.tensor(cfg.u_min),
        u_max=torch.tensor(cfg.u_max),
        step_dependent_dynamics=True,
        terminal_state_cost=lambda states, actions: cost.terminal(states[0, :, -1]),
    )
    return ours, theirs


def _traced(dynamics: Dynamics, k: int) -> Dynamics:
    """``dynamics`` traced with torch.jit for K samples (the trace holds the shapes it saw)."""
    example = (torch.zeros(k, PACKED_DIM), torch.zeros(k, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks frozen for this K
        traced = torch.jit.trace(lambda state, u: dynamics(state, u, 0), example, check_trace=False)
    return lambda state, u, t: traced(state, u)


def _rollout(dynamics: Dynamics, cost: NavigationCost, x: Tensor) -> None:
    """The work any MPPI must do: T dynamics and cost calls on the samples x (K, n), and the terminal."""
    u = torch.zeros(x.shape[0], 2)
    for t in range(HORIZON):
        x = dynamics(x, u, t)
        cost.running(x, u, t)
    cost.terminal(x)


def _row(
    make_dynamics: Callable[[int], Dynamics],
    path: ReferencePath,
    samples: tuple[int, ...] = SAMPLES,
    workers: int = 1,
) -> dict[str, Any]:
    """Our (with ``workers`` rollout threads) and pytorch_mppi's step time for each K, with the serial
    rollout alone for reference."""
    state = torch.zeros(PACKED_DIM)
    out: dict[str, Any] = {}
    for k in samples:
        dynamics, cost = make_dynamics(k), NavigationCost(path)
        cost.anchor(state)
        ours, theirs = _controllers(dynamics, cost, k, workers)
        mine, base, alone = _times_ms(
            partial(ours.command, state),
            partial(theirs.command, state),
            partial(_rollout, dynamics, cost, state.expand(k, -1)),
        )
        out[f"K={k}"] = {
            "ours": _stats(mine),
            "pytorch_mppi": _stats(base),
            "ratio_ours_to_pytorch_mppi": round(statistics.median(mine) / statistics.median(base), 3),
            "rollout_median_ms": _stats(alone)["median_ms"],
        }
    return out


def _with_floor(row: dict[str, Any], gflops: float) -> dict[str, Any]:
    full, executed = ProxyDynamics.flops_per_sample_step()
    for key in row:
        k = int(key.removeprefix("K="))
        steps = k * HORIZON
        row[key]["floor_ms"] = round(full * steps / (gflops * 1e9) * 1e3, 2)
        row[key]["executed_floor_ms"] = round(executed * steps / (gflops * 1e9) * 1e3, 2)
    return row


def run() -> dict[str, Any]:
    retain_heap()  # as `vertiakd drive` runs the client
    load_before = os.getloadavg()[0]
    path = ReferencePath.named("s-curve", 20.0)
    proxy, encoder = ProxyDynamics(), EncoderDynamics()
    client, set_map = client_dynamics()
    out: dict[str, Any] = {"horizon": HORIZON, "repeats": REPEATS}
    previous = torch.get_num_threads()
    with torch.inference_mode():
        for threads in THREADS:
            torch.set_num_threads(threads)
            gflops = matmul_gflops()
            # The K sweep on the target's 2 threads; K = 256 alone otherwise, to keep the run short.
            samples = SAMPLES if threads == TARGET_THREADS else (256,)
            out[f"threads={threads}"] = {
                "matmul_gflops": round(gflops, 1),
                "proxy": _with_floor(_row(lambda k: proxy, path, samples), gflops),
                "proxy_traced": _with_floor(_row(lambda k: _traced(proxy, k), path, (256,)), gflops),
                "function_encoder": _row(lambda k: encoder, path, samples),
                "client_dynamics": _row(lambda k: client, path, samples),
                "client_set_map_ms": _stats(_times_ms(set_map)[0]),
            }
            if threads == 1:
                # The other way to use both cores: two rollout workers of one intra-op thread each.
                out[f"threads={threads}"][f"client_dynamics_{WORKERS}_workers"] = _row(
                    lambda k: client, path, SAMPLES, WORKERS
                )
    torch.set_num_threads(previous)
    out["load_average_before_after"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    out["target_ms"] = TARGET_MS
    out["k256_median_ms"] = {
        f"threads={n}": {
            row: out[f"threads={n}"][row]["K=256"]["ours"]["median_ms"]
            for row in ("proxy", "proxy_traced", "function_encoder", "client_dynamics")
        }
        for n in THREADS
    }
    workers_row = out["threads=1"][f"client_dynamics_{WORKERS}_workers"]
    out["k256_median_ms"][f"threads=1, {WORKERS} workers"] = {
        "client_dynamics": workers_row["K=256"]["ours"]["median_ms"]
    }
    # The target is the vehicle client's own step (the learned model, terrain field included), not the
    # proxy, in the faster of the two ways to use both cores: 2 intra-op threads or 2 rollout workers.
    two_cores = {
        f"threads={TARGET_THREADS}": out["k256_median_ms"][f"threads={TARGET_THREADS}"]["client_dynamics"],
        f"threads=1, {WORKERS} workers": workers_row["K=256"]["ours"]["median_ms"],
    }
    out["best_two_core_setting"] = min(two_cores, key=two_cores.__getitem__)
    out["meets_target"] = min(two_cores.values()) <= TARGET_MS
    return out
