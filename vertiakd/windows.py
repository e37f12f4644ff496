"""Trajectory windows and their mobility embeddings: what serving and training both read.

* :class:`WindowDataset`: windows of L consecutive transitions within one episode, with their terrain
  embeddings, vehicle configuration, vehicle index and world index.
* :func:`encode_windows`: the mobility encoder's embeddings z^c or z^u of a dataset's windows.

Training (:mod:`vertiakd.triplets`), descriptor fitting and the served prior
(:mod:`vertiakd.prior`) all window logs this way; this module holds no training code.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from vertiakd.config import TOKEN_DIM
from vertiakd.logs import Log
from vertiakd.mobility import CONFIG_DIM, MobilityEncoder


@dataclass(frozen=True)
class WindowDataset:
    """Trajectory windows of ``window`` consecutive transitions, each inside one episode.

    Transitions are stored once per row and windows index into them, so overlapping windows (stride 1)
    cost no extra memory.

    Rows (N):
        tokens: (N, 16) float32 ``[x_t, u_t, x_{t+1}]``.
        terrain: (N, De) float32 terrain embeddings e_t.
        episode: (N,) int64 episode key, unique across the dataset; an episode's rows are contiguous.
    Windows (M):
        starts: (M,) int64 first row of each window.
        config: (M, 3) float32 min-max normalised configuration, or None when unknown (new vehicles).
        vehicle: (M,) int64 index into ``vehicle_names``.
        world: (M,) int64 index into ``world_names``.
    """

    tokens: torch.Tensor
    terrain: torch.Tensor
    episode: np.ndarray
    starts: np.ndarray
    config: torch.Tensor | None
    vehicle: np.ndarray
    world: np.ndarray
    window: int
    vehicle_names: tuple[str, ...] = field(default=())
    world_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n, m, length = self.tokens.shape[0], self.starts.shape[0], self.window
        if self.tokens.ndim != 2 or self.tokens.shape[1] != TOKEN_DIM:
            raise ValueError(f"tokens must be (N, {TOKEN_DIM}), got {tuple(self.tokens.shape)}")
        if self.terrain.ndim != 2 or self.terrain.shape[0] != n:
            raise ValueError(f"terrain must be (N={n}, De), got {tuple(self.terrain.shape)}")
        if self.episode.shape != (n,):
            raise ValueError(f"episode must be (N={n},), got {self.episode.shape}")
        if length < 1:
            raise ValueError(f"window length must be positive, got {length}")
        for name in ("starts", "vehicle", "world"):
            if getattr(self, name).shape != (m,):
                raise ValueError(f"{name} must be (M={m},), got {getattr(self, name).shape}")
        if self.config is not None and tuple(self.config.shape) != (m, CONFIG_DIM):
            raise ValueError(f"config must be (M={m}, {CONFIG_DIM}) or None, got {tuple(self.config.shape)}")
        if m:
            if self.starts.min() < 0 or self.starts.max() + length > n:
                raise ValueError(f"window starts must lie in [0, N - L] = [0, {n - length}]")
            if np.any(self.episode[self.starts] != self.episode[self.starts + length - 1]):
                raise ValueError("every window must lie inside one episode")
            if self.vehicle_names and self.vehicle.max() >= len(self.vehicle_names):
                raise ValueError("vehicle index beyond vehicle_names")
            if self.world_names and self.world.max() >= len(self.world_names):
                raise ValueError("world index beyond world_names")

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    @property
    def terrain_dim(self) -> int:
        return int(self.terrain.shape[1])

    @property
    def window_episode(self) -> np.ndarray:
        """(M,) episode key of each window."""
        return self.episode[self.starts]

    @property
    def group(self) -> np.ndarray:
        """(M,) vehicle-world group index ``vehicle * n_worlds + world``."""
        n_worlds = max(len(self.world_names), int(self.world.max(initial=0)) + 1)
        return self.vehicle * n_worlds + self.world

    @classmethod
    def from_logs(
        cls, logs: Sequence[Log], terrain: Sequence[torch.Tensor], window: int, stride: int
    ) -> WindowDataset:
        """Windows of every log (``Log.window_starts(window, stride)``).

        Args:
            logs: one log per vehicle and world; the vehicle is named by ``meta.vehicle_id`` (or its
                configuration when there is no id) and the world by ``meta.world_id``.
            terrain: per log, its terrain embeddings (N_i, De) (:meth:`TerrainFeatures.vector`).
        """
        if len(logs) != len(terrain) or not logs:
            raise ValueError(
                f"need one terrain tensor per log, got {len(logs)} logs and {len(terrain)} tensors"
            )
        has_config = {log.meta.vehicle_config is not None for log in logs}
        if len(has_config) > 1:
            raise ValueError("either every log or no log must carry a vehicle configuration")
        vehicles: dict[str, int] = {}
        worlds: dict[str, int] = {}
        tokens: list[torch.Tensor] = []
        terr: list[torch.Tensor] = []
        episode, starts, config, vehicle, world = [], [], [], [], []
        rows = episodes = 0
        for log, e in zip(logs, terrain, strict=True):
            de = terr[0].shape[1] if terr else (e.shape[-1] if e.ndim else 0)
            if e.ndim != 2 or tuple(e.shape) != (len(log), de):
                raise ValueError(
                    f"terrain of the log in world {log.meta.world_id} must be ({len(log)}, De={de}), "
                    f"got {tuple(e.shape)}"
                )
            cfg = log.meta.vehicle_config
            name = log.meta.vehicle_id or (cfg.label() if cfg is not None else "unknown")
            v = vehicles.setdefault(name, len(vehicles))
            w = worlds.setdefault(log.meta.world_id, len(worlds))
            s = log.window_starts(window, stride)
            _, ep = np.unique(log.episode, return_inverse=True)
            tokens.append(torch.from_numpy(np.concatenate([log.x, log.u, log.x_next], axis=1)).float())
            terr.append(e.float())
            episode.append(ep.astype(np.int64) + episodes)
            starts.append(s + rows)
            if cfg is not None:
                config.append(np.repeat(cfg.normalized()[None], len(s), axis=0))
            vehicle.append(np.full(len(s), v, dtype=np.int64))
            world.append(np.full(len(s), w, dtype=np.int64))
            rows += len(log)
            episodes += int(ep.max(initial=-1)) + 1
        return cls(
            tokens=torch.cat(tokens),
            terrain=torch.cat(terr),
            episode=np.concatenate(episode),
            starts=np.concatenate(starts).astype(np.int64),
            config=torch.from_numpy(np.concatenate(config)).float() if config else None,
            vehicle=np.concatenate(vehicle),
            world=np.concatenate(world),
            window=window,
            vehicle_names=tuple(vehicles),
            world_names=tuple(worlds),
        )

    def rows(self, index: np.ndarray) -> np.ndarray:
        """(B, L) row indices of the windows ``index`` (B,)."""
        return self.starts[index][:, None] + np.arange(self.window)

    def gather(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Windows ``index`` (B,) -> tokens (B, L, 16), terrain (B, L, De), config (B, 3) or None."""
        rows = torch.from_numpy(self.rows(np.asarray(index, dtype=np.int64)))
        config = None if self.config is None else self.config[torch.as_tensor(index)]
        return self.tokens[rows], self.terrain[rows], config

    def subset(self, index: np.ndarray) -> WindowDataset:
        """The windows ``index`` (sharing the rows)."""
        index = np.asarray(index, dtype=np.int64)
        return WindowDataset(
            tokens=self.tokens,
            terrain=self.terrain,
            episode=self.episode,
            starts=self.starts[index],
            config=None if self.config is None else self.config[torch.from_numpy(index)],
            vehicle=self.vehicle[index],
            world=self.world[index],
            window=self.window,
            vehicle_names=self.vehicle_names,
            world_names=self.world_names,
        )

    def split(self, val_fraction: float, seed: int) -> tuple[WindowDataset, WindowDataset]:
        """(train, held-out) by whole episodes, stratified by vehicle-world group: each group with at least
        two episodes holds out ``max(1, round(val_fraction * episodes))`` of them, so held-out windows never
        overlap training windows."""
        rng = np.random.default_rng(seed)
        ep, group = self.window_episode, self.group
        held: list[int] = []
        for g in np.unique(group):
            eps = np.unique(ep[group == g])
            if len(eps) >= 2:
                k = min(len(eps) - 1, max(1, round(val_fraction * len(eps))))
                held += rng.choice(eps, size=k, replace=False).tolist()
        if not held:
            raise ValueError("no vehicle-world group has two episodes; cannot hold out whole episodes")
        is_val = np.isin(ep, held)
        return self.subset(np.flatnonzero(~is_val)), self.subset(np.flatnonzero(is_val))


# (tokens (B, L, 16), terrain tokens (B, L, d), config (B, 3) or None) -> z (B, d)
EncoderPass = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]


@torch.no_grad()
def encode_windows(
    model: MobilityEncoder,
    data: WindowDataset,
    conditional: bool,
    index: np.ndarray | None = None,
    batch: int = 256,
    forward: EncoderPass | None = None,
) -> torch.Tensor:
    """Embeddings (M, d) on the CPU of the windows ``index`` (all when None): z^c if ``conditional`` else
    z^u; batches run on the model's device, through ``forward(tokens, terrain_tokens, config or None)``
    when given (a compiled :meth:`MobilityEncoder.forward_tokens`), else ``model.forward_tokens``.

    Windows overlap (stride < L), so each row's terrain token is projected once and gathered per window.
    """
    if conditional and data.config is None:
        raise ValueError("conditional embeddings need the dataset's vehicle configurations")
    index = np.arange(len(data)) if index is None else np.asarray(index, dtype=np.int64)
    device = model.null.device
    was_training = model.training
    if was_training:  # eval() walks every submodule: skipped on the served path's eval-mode model
        model.eval()
    used, inverse = np.unique(data.rows(index), return_inverse=True)
    at = torch.from_numpy(inverse.reshape(len(index), data.window))
    terrain = model.terrain_tokens(data.terrain[torch.from_numpy(used)].to(device))
    tokens = data.tokens[torch.from_numpy(used)].to(device)
    config = None if data.config is None or not conditional else data.config[torch.from_numpy(index)]
    out = [torch.zeros(0, model.d)]
    for a in range(0, len(index), batch):
        rows = at[a : a + batch].to(device)
        cond = None if config is None else config[a : a + batch].to(device)
        out.append((forward or model.forward_tokens)(tokens[rows], terrain[rows], cond).cpu())
    if was_training:
        model.train()
    return torch.cat(out)
