"""Terrain-aware triplet training of the mobility encoder (paper, Secs. III-B and IV-B).

It trains on :class:`vertiakd.windows.WindowDataset` windows and embeds them with
:func:`vertiakd.windows.encode_windows`.

* Gaussian terrain signatures and their symmetric KL divergence (:func:`terrain_signature`,
  :func:`symmetric_kl`).
* :class:`TripletSampler`: a candidate pool, precomputed and refreshed every ``pool_refresh``
  iterations; for each anchor ``candidates`` windows from the pool (half from the anchor's vehicle, half
  from the others) pick the positive and the negative by the KL rule stated on the class.
* Losses ``L_u``, ``L_c`` (:func:`triplet_loss`), ``L_var`` (:func:`variance_loss`) and their weighted sum
  (:func:`mobility_loss`); optionally margins graded by configuration distance (:func:`triplet_margins`).
* :func:`train_mobility_encoder`: Adam, early stopping on the held-out *conditional embedding
  separation* (:func:`embedding_separation`: silhouette of z^c by vehicle-world group).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from rich.progress import Progress
from sklearn.metrics import silhouette_score
from torch import nn

from vertiakd.config import EncoderConfig
from vertiakd.devices import autocast, check_precision
from vertiakd.distributed import gather_rows, shard_rows, world, wrap
from vertiakd.mobility import MobilityEncoder
from vertiakd.windows import WindowDataset, encode_windows

KL_VAR_EPS = 1e-3  # variance floor of a signature, in units of the dimension's global variance
_KL_DIM_CHUNK = 1024  # embedding dimensions per pairwise-KL product
_GATHER_ELEMENTS = 1 << 24  # floats gathered at once when computing pool signatures (64 MB)


def terrain_signature(e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper, Sec. III-B: Gaussian terrain signature of windows e (B, L, De) -> mean, variance (B, De),
    ``mu = 1/L sum_t e_t`` and ``sigma^2 = 1/L sum_t (e_t - mu)^2``."""
    if e.ndim != 3:
        raise ValueError(f"terrain windows must be (B, L, De), got {tuple(e.shape)}")
    return e.mean(dim=1), e.var(dim=1, unbiased=False)


def symmetric_kl(
    mu1: torch.Tensor, var1: torch.Tensor, mu2: torch.Tensor, var2: torch.Tensor, eps: float = KL_VAR_EPS
) -> torch.Tensor:
    """Paper, Sec. III-B: symmetric KL divergence between diagonal Gaussian terrain signatures, averaged
    over the De dimensions, for every pair of rows: (A, De) x2 and (B, De) x2 -> (A, B) float64.

    Per dimension ``KL(p||q) + KL(q||p) = ((v1 + (m1 - m2)^2) / v2 + (v2 + (m1 - m2)^2) / v1) / 2 - 1``
    (the log terms cancel), with ``v = var + eps`` so constant dimensions stay finite. Expanding the
    square turns the sum over dimensions into one matrix product, so a whole pool costs one GEMM.
    """
    if mu1.ndim != 2 or mu2.ndim != 2 or mu1.shape != var1.shape or mu2.shape != var2.shape:
        raise ValueError(
            f"signatures must be (A, De) and (B, De) mean/variance pairs, got {tuple(mu1.shape)}, "
            f"{tuple(var1.shape)}, {tuple(mu2.shape)}, {tuple(var2.shape)}"
        )
    if mu1.shape[1] != mu2.shape[1]:
        raise ValueError(f"signature widths differ: {mu1.shape[1]} and {mu2.shape[1]}")
    de = mu1.shape[1]
    total = torch.zeros(mu1.shape[0], mu2.shape[0], dtype=torch.float64)
    for a in range(0, de, _KL_DIM_CHUNK):  # bounded memory for wide embeddings (paper: De = 9216)
        cols = slice(a, a + _KL_DIM_CHUNK)
        m1, m2 = mu1[:, cols].double(), mu2[:, cols].double()
        v1, v2 = var1[:, cols].double() + eps, var2[:, cols].double() + eps
        i1, i2 = 1.0 / v1, 1.0 / v2
        left = torch.cat([v1, i1, m1 * m1, i1, -2 * m1 * i1, -2 * m1], dim=1)
        right = torch.cat([i2, v2, i2, m2 * m2, m2, m2 * i2], dim=1)
        total += left @ right.T + (m1 * m1 * i1).sum(1, keepdim=True) + (m2 * m2 * i2).sum(1)[None]
    return (0.5 * total / de - 1.0).clamp_min(0.0)


@dataclass(frozen=True)
class Triplets:
    """One batch of triplets (indices into the sampled dataset) and the evidence behind them.

    ``negative_kind``: 0 = other vehicle, similar terrain; 1 = same vehicle, dissimilar terrain;
    2 = other vehicle, dissimilar terrain. ``valid`` is False where the anchor had no similar-terrain
    candidate from its own vehicle (no positive); such rows are left out of the loss.
    """

    anchor: np.ndarray  # (B,)
    positive: np.ndarray  # (B,)
    negative: np.ndarray  # (B,)
    negative_kind: np.ndarray  # (B,)
    valid: np.ndarray  # (B,) bool
    candidates: np.ndarray  # (B, K) dataset window indices
    same_vehicle: np.ndarray  # (B, K) bool
    kl: np.ndarray  # (B, K) symmetric KL of each candidate to its anchor
    threshold: float  # the pool's "similar terrain" KL threshold


class TripletSampler:
    """Terrain-aware triplet sampling (paper, Secs. III-B and IV-B).

    :meth:`refresh` draws a pool of ``cfg.pool_size`` windows and precomputes their terrain signatures
    (on terrain embeddings standardised per dimension over the dataset, which the KL is invariant to
    except through its variance floor), their pairwise symmetric KL, and the threshold ``tau`` = median
    KL over all pairs of distinct pool windows of the same vehicle. :meth:`sample` draws anchors from
    the pool and, for each, ``cfg.candidates`` candidates from the pool: half from the anchor's vehicle
    (never the anchor itself), half from the other vehicles. Then

    * positive: the same-vehicle candidate with the lowest KL; it must have ``KL <= tau`` (similar
      terrain), else the anchor is marked invalid;
    * negative: one of the categories present among the candidates, chosen uniformly -- other vehicle
      with ``KL <= tau``, same vehicle with ``KL > tau``, other vehicle with ``KL > tau`` -- and a
      uniformly random candidate of that category.
    """

    def __init__(self, data: WindowDataset, cfg: EncoderConfig, rng: np.random.Generator):
        if len(np.unique(data.vehicle)) < 2:
            raise ValueError("triplet sampling needs windows of at least two vehicles")
        if cfg.candidates < 2:
            raise ValueError(f"need at least 2 candidates per anchor, got {cfg.candidates}")
        self.data = data
        self.cfg = cfg
        self.rng = rng
        std = data.terrain.std(dim=0)
        self._mean = data.terrain.mean(dim=0)
        self._std = torch.where(std > 1e-6, std, torch.ones_like(std))
        self.refresh()

    def _signatures(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        chunk = max(1, _GATHER_ELEMENTS // (self.data.window * self.data.terrain_dim))
        mus, vs = [], []
        for a in range(0, len(index), chunk):
            rows = torch.from_numpy(self.data.rows(index[a : a + chunk]))
            mu, var = terrain_signature((self.data.terrain[rows] - self._mean) / self._std)
            mus.append(mu)
            vs.append(var)
        return torch.cat(mus), torch.cat(vs)

    def refresh(self) -> None:
        """Draw a new candidate pool; precompute its signatures, pairwise KL and KL threshold."""
        m = len(self.data)
        size = min(self.cfg.pool_size, m)
        pool = np.sort(self.rng.choice(m, size=size, replace=False))
        vehicle = self.data.vehicle[pool]
        order = np.argsort(vehicle, kind="stable")
        self.pool = pool[order]  # pool windows grouped by vehicle
        self.pool_vehicle = vehicle[order]
        vehicles, self._offset, self._count = np.unique(
            self.pool_vehicle, return_index=True, return_counts=True
        )
        if len(vehicles) < 2 or self._count.min() < 2:
            raise ValueError(
                f"the candidate pool of {size} windows needs two or more windows of each of two or more "
                f"vehicles; got counts {dict(zip(vehicles.tolist(), self._count.tolist(), strict=True))}"
            )
        self._slot = np.searchsorted(vehicles, np.arange(int(vehicles.max()) + 1))
        mu, var = self._signatures(self.pool)
        self.kl = symmetric_kl(mu, var, mu, var).numpy()  # (P, P)
        same = self.pool_vehicle[:, None] == self.pool_vehicle[None, :]
        np.fill_diagonal(same, False)
        self.threshold = float(np.median(self.kl[same]))

    def _same_vehicle(self, pos: np.ndarray, k: int) -> np.ndarray:
        """(B, k) pool positions of the anchors' vehicles, never the anchor position ``pos`` (B,)."""
        slot = self._slot[self.pool_vehicle[pos]]
        off, cnt = self._offset[slot][:, None], self._count[slot][:, None]
        r = self.rng.integers(0, cnt - 1, size=(len(pos), k))
        r = r + (r >= pos[:, None] - off)
        return off + r

    def _other_vehicle(self, pos: np.ndarray, k: int) -> np.ndarray:
        slot = self._slot[self.pool_vehicle[pos]]
        off, cnt = self._offset[slot][:, None], self._count[slot][:, None]
        r = self.rng.integers(0, len(self.pool) - cnt, size=(len(pos), k))
        return r + cnt * (r >= off)

    def sample(self, batch: int) -> Triplets:
        """``batch`` triplets (dataset window indices) by the rule in the class docstring."""
        k = self.cfg.candidates
        a = self.rng.integers(len(self.pool), size=batch)
        n_same = k // 2
        cand = np.concatenate([self._same_vehicle(a, n_same), self._other_vehicle(a, k - n_same)], axis=1)
        same = np.zeros((batch, k), dtype=bool)
        same[:, :n_same] = True
        kl = self.kl[a[:, None], cand]
        similar = kl <= self.threshold
        pos_col = np.argmin(np.where(same, kl, np.inf), axis=1)
        rows = np.arange(batch)
        valid = similar[rows, pos_col]
        kinds = np.stack([~same & similar, same & ~similar, ~same & ~similar])  # (3, B, K)
        present = kinds.any(axis=2).T  # (B, 3); the other-vehicle half always supplies one kind
        kind = np.argmax(np.where(present, self.rng.random((batch, 3)), -1.0), axis=1)
        chosen = kinds[kind, rows]  # (B, K)
        neg_col = np.argmax(np.where(chosen, self.rng.random((batch, k)), -1.0), axis=1)
        return Triplets(
            anchor=self.pool[a],
            positive=self.pool[cand[rows, pos_col]],
            negative=self.pool[cand[rows, neg_col]],
            negative_kind=kind,
            valid=valid,
            candidates=self.pool[cand],
            same_vehicle=same,
            kl=kl,
            threshold=self.threshold,
        )


def triplet_loss(
    za: torch.Tensor, zp: torch.Tensor, zn: torch.Tensor, margin: float | torch.Tensor
) -> torch.Tensor:
    """Paper, Sec. III-B, L_u and L_c: ``max(||z_a - z_p||_2 - ||z_a - z_n||_2 + delta, 0)``, averaged
    over the batch of (B, D) embeddings; ``margin`` is delta, one for all or one per triplet (B,)."""
    if isinstance(margin, torch.Tensor) and margin.shape != za.shape[:1]:
        raise ValueError(f"per-triplet margins must be ({za.shape[0]},), got {tuple(margin.shape)}")
    return torch.relu((za - zp).norm(dim=-1) - (za - zn).norm(dim=-1) + margin).mean()


def config_span(config: torch.Tensor) -> float:
    """Largest Euclidean distance between two of the (M, 3) normalised configurations."""
    fleet = torch.unique(config.double(), dim=0)
    return float(torch.cdist(fleet, fleet).max())


def triplet_margins(
    trip: Triplets, config: torch.Tensor, margin: float, span: float, rows: np.ndarray
) -> torch.Tensor:
    """Per-triplet delta (B',) for the triplets ``rows`` of ``trip`` under ``margin_grading="config"``.

    A negative of another vehicle on similar terrain (kind 0) differs from its anchor only by the vehicle,
    so its margin is ``margin * ||c_a - c_n|| / span``: the fleet's two most different vehicles keep the
    paper's delta and near-identical ones are not pushed apart. Negatives on dissimilar terrain (kinds 1
    and 2) keep ``margin``. ``config`` (M, 3) holds the dataset windows' normalised configurations and
    ``span`` their largest pairwise distance (:func:`config_span`).
    """
    if span <= 0:
        raise ValueError("graded margins need at least two distinct vehicle configurations")
    a, n = trip.anchor[rows], trip.negative[rows]
    distance = (config[a].double() - config[n].double()).norm(dim=-1) / span
    graded = torch.from_numpy(trip.negative_kind[rows] == 0)
    return torch.where(graded, margin * distance, torch.full_like(distance, margin)).float()


def variance_loss(z: torch.Tensor, target: float, eps: float = 1e-4) -> torch.Tensor:
    """Paper, Sec. III-B, L_var: ``1/D sum_d max(0, rho - sqrt(Var(z_d) + eps))`` over embeddings (N, D)."""
    return torch.relu(target - torch.sqrt(z.var(dim=0) + eps)).mean()


def mobility_loss(
    z_u: torch.Tensor, z_c: torch.Tensor, cfg: EncoderConfig, margins: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Paper, Sec. III-B: ``L = w_u L_u + w_c L_c + w_v L_var``.

    ``z_u``, ``z_c`` (3, B, D) stack anchor, positive and negative embeddings; L_var is taken over all
    3B embeddings of each kind and averaged over the two kinds. ``margins`` (B,) replaces ``cfg.margin``
    per triplet (:func:`triplet_margins`).
    """
    if z_u.ndim != 3 or z_u.shape[0] != 3 or z_u.shape != z_c.shape:
        raise ValueError(f"z_u and z_c must both be (3, B, D), got {tuple(z_u.shape)} and {tuple(z_c.shape)}")
    delta: float | torch.Tensor = cfg.margin if margins is None else margins.to(z_u.device)
    l_u = triplet_loss(z_u[0], z_u[1], z_u[2], delta)
    l_c = triplet_loss(z_c[0], z_c[1], z_c[2], delta)
    l_var = 0.5 * (
        variance_loss(z_u.flatten(0, 1), cfg.var_target) + variance_loss(z_c.flatten(0, 1), cfg.var_target)
    )
    total = cfg.w_u * l_u + cfg.w_c * l_c + cfg.w_v * l_var
    parts = {"loss": total, "l_u": l_u, "l_c": l_c, "l_var": l_var}
    return total, {k: float(v.detach()) for k, v in parts.items()}


def embedding_separation(z: np.ndarray, groups: np.ndarray) -> float:
    """Separation of embeddings z (M, D) by group (M,): the mean silhouette coefficient (Euclidean),
    in [-1, 1]; 1 when every group is tight and far from the others, about 0 when they overlap."""
    if len(np.unique(groups)) < 2 or len(np.unique(groups)) >= len(groups):
        raise ValueError("separation needs at least two groups and fewer groups than embeddings")
    return float(silhouette_score(z, groups))


@dataclass
class EncoderTraining:
    """Outcome of :func:`train_mobility_encoder`; ``model`` holds the best evaluated weights."""

    model: MobilityEncoder
    history: list[dict[str, float]]  # per iteration: loss, l_u, l_c, l_var, valid (fraction of anchors)
    evaluations: list[tuple[int, float]]  # (iteration, held-out conditional separation)
    best_iteration: int
    stopped_early: bool
    train: WindowDataset
    val: WindowDataset


class _PairForward(nn.Module):
    """:meth:`MobilityEncoder.forward_pair` as a module's forward: the step DistributedDataParallel wraps."""

    def __init__(self, encoder: MobilityEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(
        self, tokens: torch.Tensor, terrain: torch.Tensor, config: torch.Tensor, use_null: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder.forward_pair(tokens, terrain, config, use_null)


def train_mobility_encoder(
    data: WindowDataset,
    cfg: EncoderConfig,
    *,
    seed: int,
    val: WindowDataset | None = None,
    progress: Progress | None = None,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
) -> EncoderTraining:
    """Train E_psi with the terrain-aware triplet objective (paper, Secs. III-B and IV-B).

    Each iteration draws ``cfg.batch`` triplets, computes z^u (null embedding) and z^c (configuration,
    replaced by the null embedding with probability ``cfg.null_p``) and takes an Adam step on
    :func:`mobility_loss` (with :func:`triplet_margins` when ``cfg.margin_grading`` is ``"config"``).
    Every ``cfg.eval_every`` iterations (and at 0 and the end) the conditional
    separation (:func:`embedding_separation` by vehicle-world group) is measured on up to
    ``cfg.eval_windows`` held-out windows; training stops after ``cfg.patience`` evaluations without
    improvement and the best weights are kept (with ``cfg.early_stopping`` off: every iteration runs
    and the last weights are kept).

    Args:
        data: training windows with configurations; when ``val`` is None, whole episodes are held out
            (:meth:`WindowDataset.split` with ``cfg.val_fraction``).
        seed: initialisation, split, pool, triplets and null masks.
        progress: optional rich progress display; one task advances per iteration.
        device: where the steps run; windows are gathered on the CPU and the model is returned there.
        precision: ``fp32`` or ``bf16``: the embeddings under :func:`vertiakd.devices.autocast`, the
            loss in float32; the held-out separation is measured in float32 either way.

    Under ``torchrun`` (:mod:`vertiakd.distributed`) each process embeds its share of every batch and
    the gradients are averaged: the run follows the one-process loss curve with the same ``cfg.batch``.
    """
    if data.config is None:
        raise ValueError("training the mobility encoder needs every window's vehicle configuration")
    check_precision(precision)
    if val is None:
        data, val = data.split(cfg.val_fraction, seed)
    if val.config is None or val.terrain_dim != data.terrain_dim:
        raise ValueError("the held-out windows need configurations and the training terrain dimension")
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MobilityEncoder(cfg, data.terrain_dim)
    used = np.unique(data.rows(np.arange(len(data))))
    model.fit_normalization(data.tokens[used], data.terrain[used])
    model.to(device)
    pair = wrap(_PairForward(model))
    _, processes = world()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sampler = TripletSampler(data, cfg, rng)
    config_all = data.config
    assert config_all is not None  # checked on entry
    span = config_span(config_all) if cfg.margin_grading == "config" else None
    eval_index = np.sort(rng.choice(len(val), size=min(cfg.eval_windows, len(val)), replace=False))
    eval_groups = val.group[eval_index]

    def evaluate() -> float:
        z = encode_windows(model, val, conditional=True, index=eval_index).numpy()
        return embedding_separation(z, eval_groups)

    best = evaluate()
    evaluations = [(0, best)]
    best_state, best_iteration, stale, stopped = copy.deepcopy(model.state_dict()), 0, 0, False
    history: list[dict[str, float]] = []
    task = progress.add_task("mobility encoder", total=cfg.max_iters) if progress is not None else None
    model.train()
    for it in range(1, cfg.max_iters + 1):
        if it > 1 and (it - 1) % cfg.pool_refresh == 0:
            sampler.refresh()
        trip = sampler.sample(cfg.batch)
        keep = np.flatnonzero(trip.valid)
        if len(keep) >= 2:  # L_var needs two embeddings; a batch without positives is skipped
            index = np.concatenate([trip.anchor[keep], trip.positive[keep], trip.negative[keep]])
            tokens, terrain, config = data.gather(index)
            assert config is not None  # checked on entry
            use_null = torch.rand(len(index), generator=gen) < cfg.null_p
            # Every process drew the same triplets; each embeds its share of the rows (all of them when
            # alone) and the loss is taken over the whole batch (vertiakd.distributed).
            mine = shard_rows(len(index))
            with autocast(device, precision):
                z_u, z_c = pair(
                    tokens[mine].to(device),
                    terrain[mine].to(device),
                    config[mine].to(device),
                    use_null[mine].to(device),
                )
            # The loss in float32: its distances and margins are small differences of embeddings.
            z_u, z_c = gather_rows(z_u.float(), len(index)), gather_rows(z_c.float(), len(index))
            margins = None if span is None else triplet_margins(trip, config_all, cfg.margin, span, keep)
            loss, parts = mobility_loss(z_u.view(3, len(keep), -1), z_c.view(3, len(keep), -1), cfg, margins)
            opt.zero_grad(set_to_none=True)
            (loss * processes if processes > 1 else loss).backward()
            opt.step()
            history.append({**parts, "valid": len(keep) / cfg.batch})
        if it % cfg.eval_every == 0 or it == cfg.max_iters:
            score = evaluate()
            model.train()
            evaluations.append((it, score))
            if score > best:
                best, best_state, best_iteration, stale = score, copy.deepcopy(model.state_dict()), it, 0
            else:
                stale += 1
        if progress is not None and task is not None:
            loss_text = f"{history[-1]['loss']:.3f}" if history else "-"
            progress.update(
                task, advance=1, description=f"mobility encoder loss {loss_text} sep {evaluations[-1][1]:.3f}"
            )
        if cfg.early_stopping and stale >= cfg.patience:
            stopped = True
            break
    if cfg.early_stopping:
        model.load_state_dict(best_state)
    else:
        best_iteration = evaluations[-1][0]
    model.eval()
    return EncoderTraining(model.cpu(), history, evaluations, best_iteration, stopped, data, val)
