"""The AnyCar and AnyCar-Terrain baselines of Table II.

AnyCar (Xiao et al., "AnyCar to Anywhere: Learning Universal Dynamics Model for Agile and Adaptive
Mobility", 2024; github.com/LeCAR-Lab/anycar, ``car_foundation``) is a universal dynamics model: a
transformer over a history of state and action tokens, trained on many cars pooled, with no vehicle
identity, to predict the state changes to come, and adapted to a new car by fine-tuning it on that car's
data. :class:`AnyCar` is that recipe on the training fleet's segments (ours):

* **Tokens**: one per step, a linear embedding of [z-scored x_in (8 + 2H), u_t] plus a learned position
  embedding, at most ``history`` of them (the oldest first).
* **Model** (:class:`CausalDynamics`): pre-LN causal self-attention layers; the head at each position l
  predicts the z-scored increment y_l = x_{l+1} - s0 of step l
  (:func:`vertiakd.function_encoder.increment_targets`) from steps 0..l.
* **AnyCar-Terrain** (``terrain=True``): each step's terrain token is *added* to its token: the elevation
  and semantic features at the step's pose, each channel z-scored, flattened together and projected
  linearly, as :class:`~vertiakd.experiments.one_step.OneStepMLP` projects them. Step l so attends to its
  own terrain and that of the steps before it, at no extra sequence length.
* **Fit** (:meth:`AnyCar.fit`): teacher forcing on windows of ``history`` consecutive transitions at random
  offsets of the pooled segments, every position predicted (so that it also learns the short contexts a
  rollout starts with); normalised MSE, Adam with cosine decay to lr / 10, early stopped on a seeded
  ``val_fraction`` of the segments (best weights kept after ``patience`` evaluations without a gain).
* **Adapt** (:meth:`AnyCar.adapt`): a deep copy fine-tuned, every weight, with Adam at ``finetune_lr``
  for at most ``finetune_steps`` steps on the vehicle's windows, early stopped on a held-back tenth of its
  segments when it has at least 10, for exactly ``few_shot_steps`` otherwise. The normalisation stays the
  fleet's; the fleet-trained model is left unchanged.
* **Rollout** (:class:`AnyCarModel`): a buffer of the last ``history`` tokens, emptied by
  ``begin_rollout`` (:func:`vertiakd.experiments.one_step.rollout_model` calls it); each step appends its
  token and returns the increment predicted at the last position.

History: 16 steps (1.6 s at 10 Hz), the length of the fleet's segments and so the longest window that
training can cut. Measured on the synthetic fleet of the tests (4 vehicles x 340 segments of 16 steps,
default settings otherwise, seed 0), the 64-step pose MSE (m^2 and rad^2 averaged) of unadapted rollouts
at history 4 / 8 / 16 was 4.84 / 1.97 / 1.23 on held-out segments of the training vehicles, 4.63 / 1.58 /
0.94 on a vehicle inside their gains and 8.32 / 3.19 / 3.05 on one outside them: the longer context
identifies the vehicle better. Fine-tuned on 40 segments, 16 was best inside the gains (0.086 against
0.103 at 8), 8 outside them (0.83 against 1.23).

Changed from the original, and why:

* State: the original's state token is [dx, dy, dyaw (body frame), vx, vy, yaw rate] at 50 Hz, its
  action a separate token; ours is one token per step holding the project's 10 Hz state input x_in
  (roll, pitch, yaw rate, speed, earlier rate changes) and u_t together: half the sequence, and a step's
  prediction must read its control anyway.
* Target: the original reads 250 steps (5 s) and predicts the next 50 (1 s) at once, open loop, a decoder
  over the future actions attending to the encoded history; ours predicts one step's increment at every
  position and is rolled out step by step, so that Table II scores it with the rollout (terrain re-read
  at the predicted poses) and the metric of every other row.
* Terrain: the original has none (flat tracks); AnyCar-Terrain adds it.
* Size: the original's width 64, 4 heads and 2 layers, but feed-forward blocks of 128 (not 256), no
  dropout (early stopping instead), Adam with cosine decay (not AdamW with warm-up) and none of its noise
  injected into the history, so that a fit takes minutes on one CPU core.
* Fine-tuning: every weight, as the original (which steps at a tenth of its training step, 5e-5); ours
  at ``finetune_lr`` = 0.3 x ``lr`` for at most 1,000 steps. On the synthetic fleet (defaults, 64-step
  pose MSE) 40 segments of a vehicle outside the fleet's gains took it from 3.05 to 0.48 (0.94 to 0.053
  inside them); 3 segments, fine-tuned for a fixed 1,000 steps, made it worse (5.89, 1.19): with so
  little data the fine-tuned copy overfits, and no held-back segment can stop it. Below 10 segments it
  therefore takes ``few_shot_steps`` (300), which gained a little on the vehicle inside the gains.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vertiakd.config import CONTROL_DIM, NEXT_STATE_DIM
from vertiakd.experiments.baselines.protocol import Progress
from vertiakd.experiments.one_step.model import OneStepMLP
from vertiakd.experiments.one_step.training import BestWeights, _offset_segments, validation_split
from vertiakd.fe_training import TrajectorySegments, _concat
from vertiakd.function_encoder import WorldTerrainFn, increment_targets, input_dim

_MIN_VAL_SEGMENTS = 10  # adaptation data with fewer segments is fine-tuned for a fixed number of steps


@dataclass(frozen=True)
class AnyCarSettings:
    """The transformer and its training. Budget of the defaults, 2-4 minutes of one CPU thread: ``fit``
    on 5 vehicles x 5,440 transitions (340 segments of 16 steps, terrain features (4, 8, 8)) took 131 s
    (AnyCar) and 128 s (AnyCar-Terrain) on a shared 2-core machine, 204 s and 196 s under heavier load,
    the 2,000 steps all taken; ``adapt`` on 40 segments about 35 s."""

    history: int = 16  # most steps (tokens) the model reads
    width: int = 64  # token embedding
    heads: int = 4  # attention heads (must divide width)
    layers: int = 2  # transformer layers
    ffn: int = 128  # hidden units of each layer's feed-forward block
    steps: int = 2000  # most Adam steps of fit
    batch: int = 64  # windows per step
    lr: float = 1e-3  # fit's step, cosine decay to lr / 10 over ``steps``
    val_fraction: float = 0.1  # fleet segments held back for early stopping
    eval_every: int = 100  # steps between validation losses (fit and fine-tuning)
    patience: int = 8  # validation losses without a gain before training stops
    finetune_steps: int = 1000  # most Adam steps of adapt, early stopped on a held-back tenth
    # Steps of adapt below 10 segments, where nothing can be held back to stop on: on the synthetic fleet
    # 1000 steps on 3 segments ended worse than no adaptation, 300 a little better.
    few_shot_steps: int = 300
    finetune_batch: int = 32  # windows per fine-tuning step
    finetune_lr: float = 3e-4  # constant

    def __post_init__(self) -> None:
        positive = ("history", "width", "heads", "layers", "ffn", "steps", "batch", "eval_every", "patience")
        bad = [
            n
            for n in (*positive, "finetune_steps", "few_shot_steps", "finetune_batch")
            if getattr(self, n) < 1
        ]
        bad += [n for n in ("lr", "finetune_lr") if not getattr(self, n) > 0]
        if not 0 < self.val_fraction < 1:
            bad.append("val_fraction (in (0, 1))")
        if self.heads >= 1 and self.width % self.heads:
            bad.append("heads (must divide width)")
        if bad:
            raise ValueError(f"invalid AnyCar settings: {', '.join(bad)}")


class CausalDynamics(OneStepMLP):
    """``forward(x (N, L, 8 + 2H), u (N, L, 2), elev (N, L, C, H, W), sem (N, L, C, H, W)) -> y (N, L, 6)``
    (m, rad): at each position l the increment x_{l+1} - s0 of step l, from steps 0..l (L <= ``context``).
    :class:`OneStepMLP` with its MLP replaced by a causal transformer, for its normalisation (fit on the
    fleet, :meth:`fit_normalization`) and its terrain projection (here to the token width)."""

    def __init__(
        self,
        feature_shape: tuple[int, int, int],
        state_history: int,
        context: int,
        s: AnyCarSettings,
        terrain: bool,
    ) -> None:
        super().__init__(feature_shape, state_history, terrain_dim=s.width)
        del self.net  # the transformer below replaces the MLP
        if not terrain:
            del self.terrain
        self.uses_terrain, self.context = terrain, int(context)
        self.embed = nn.Linear(self.state_dim + CONTROL_DIM, s.width)
        self.position = nn.Parameter(0.02 * torch.randn(self.context, s.width))
        layer = nn.TransformerEncoderLayer(
            s.width, s.heads, s.ffn, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(
            layer, s.layers, nn.LayerNorm(s.width), enable_nested_tensor=False
        )
        self.head = nn.Linear(s.width, NEXT_STATE_DIM)

    def tokens(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """Tokens (..., width) of steps: x (..., 8 + 2H), u (..., 2), elev and sem (..., C, H, W)."""
        xn = (x.to(self.x_mean) - self.x_mean) / self.x_std
        token = self.embed(torch.cat([xn, u.to(xn)], -1))
        if not self.uses_terrain:
            return token

        def maps(f: Tensor, mean: Tensor, std: Tensor) -> Tensor:
            return ((f.to(mean) - mean[:, None, None]) / std[:, None, None]).flatten(-3)

        features = [maps(elev, self.elev_mean, self.elev_std), maps(sem, self.sem_mean, self.sem_std)]
        return token + self.terrain(torch.cat(features, -1))

    def predict(self, tokens: Tensor) -> Tensor:
        """The z-scored increments (N, L, 6) at every position of token sequences (N, L, width)."""
        n = tokens.shape[1]
        if not 1 <= n <= self.context:
            raise ValueError(f"the model reads 1 to {self.context} steps, got {n}")
        mask = nn.Transformer.generate_square_subsequent_mask(n, device=tokens.device, dtype=tokens.dtype)
        return self.head(self.blocks(tokens + self.position[:n], mask=mask, is_causal=True))

    def normalized(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """The z-scored increments (N, L, 6) of step sequences (shapes as :meth:`forward`)."""
        return self.predict(self.tokens(x, u, elev, sem))


class AnyCarModel:
    """An AnyCar model as Table II scores it (:class:`~vertiakd.experiments.baselines.AdaptedModel`):
    ``model(x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> y (N, 6)`` (m, rad), the
    increment of the step given, from it and the steps given before it since :meth:`begin_rollout` (the
    last ``net.context`` of them)."""

    def __init__(self, net: CausalDynamics) -> None:
        self.net = net.eval()
        self._tokens: Tensor | None = None  # (N, <= context, width), the oldest first
        self._n: int | None = None

    def begin_rollout(self, n: int) -> None:
        """Forget the steps given so far: the next call starts a rollout of ``n`` windows."""
        self._tokens, self._n = None, int(n)

    def __call__(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        n = self._n if self._tokens is None else self._tokens.shape[0]
        if n is not None and x.shape[0] != n:
            raise ValueError(f"a step of {x.shape[0]} windows in a rollout of {n}: call begin_rollout first")
        with torch.no_grad():
            token = self.net.tokens(x, u, elev, sem)[:, None]
            past = token if self._tokens is None else torch.cat([self._tokens, token], 1)
            self._tokens = past[:, -self.net.context :]
            return self.net.predict(self._tokens)[:, -1] * self.net.y_std + self.net.y_mean

    def sequence(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor:
        """Teacher-forced increments (N, L, 6) (m, rad) of step sequences x (N, L, 8 + 2H), u (N, L, 2),
        elev and sem (N, L, C, H, W), L <= ``net.context``; the rollout buffer is left alone."""
        with torch.no_grad():
            return self.net(x, u, elev, sem)


def _loss(net: CausalDynamics, w: TrajectorySegments) -> Tensor:
    """Normalised MSE of every position of the windows ``w``."""
    y = (increment_targets(w.x, w.x_next).to(net.y_mean) - net.y_mean) / net.y_std
    return (net.normalized(w.x, w.u, w.elev, w.sem) - y).square().mean()


def _mean_loss(net: CausalDynamics, seg: TrajectorySegments, length: int, batch: int = 512) -> float:
    """:func:`_loss` over the windows of ``length`` steps at every offset of every segment."""
    total, count = 0.0, 0
    with torch.no_grad():
        for offset in range(seg.horizon - length + 1):
            for start in range(0, len(seg), batch):
                rows = np.arange(start, min(start + batch, len(seg)))
                windows = _offset_segments(seg, rows, np.full(len(rows), offset), length)
                total += float(_loss(net, windows)) * len(rows)
                count += len(rows)
    return total / count


def _train(
    net: CausalDynamics,
    train: TrajectorySegments,
    val: TrajectorySegments | None,
    steps: int,
    batch: int,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
    s: AnyCarSettings,
    seed: int,
    progress: Progress | None,
) -> dict[str, Any]:
    """Adam steps on random windows of ``train``, validated every ``eval_every`` steps on ``val`` (if
    any: else all ``steps`` are taken and the validation losses are None), the best weights kept and
    training stopped after ``patience`` validations without a gain."""
    length = min(net.context, train.horizon)
    gen = torch.Generator().manual_seed(seed)
    net.train()
    initial = _mean_loss(net, val, length) if val is not None else float("inf")
    keep = BestWeights(net, initial, s.patience)
    log: list[dict[str, float]] = []
    since: list[float] = []
    step = 0
    for step in range(1, steps + 1):
        rows = torch.randint(len(train), (batch,), generator=gen).numpy()
        offsets = torch.randint(train.horizon - length + 1, (batch,), generator=gen).numpy()
        loss = _loss(net, _offset_segments(train, rows, offsets, length))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        since.append(float(loss.detach()))
        if progress is not None:
            progress(step, steps, since[-1])
        if val is not None and (step % s.eval_every == 0 or step == steps):
            val_loss = _mean_loss(net, val, length)
            log.append({"step": step, "train_loss": float(np.mean(since)), "val_loss": val_loss})
            since = []
            if keep.update(net, val_loss, step):
                break
    net.eval()
    if val is None:
        return {
            "steps": step,
            "best_step": step,
            "initial_val_loss": None,
            "best_val_loss": None,
            "history": log,
        }
    keep.restore(net)
    return {
        "steps": step,
        "best_step": keep.step,
        "initial_val_loss": initial,
        "best_val_loss": keep.loss,
        "history": log,
    }


class AnyCar:
    """The AnyCar baseline (``terrain=False``, Table II key ``anycar``) or AnyCar-Terrain (``terrain=True``,
    ``anycar_terrain``), a :class:`~vertiakd.experiments.baselines.Baseline`; see the module docstring.
    ``seed`` draws the initial weights, the batches and the validation splits: the same seed, the same
    results. :attr:`model` is the fleet-trained model after :meth:`fit`."""

    def __init__(self, settings: AnyCarSettings, seed: int, terrain: bool = False) -> None:
        self.settings, self.seed, self.terrain = settings, int(seed), bool(terrain)
        self.name = "anycar_terrain" if terrain else "anycar"
        self.model: AnyCarModel | None = None

    def fit(
        self,
        tasks: Mapping[str, TrajectorySegments],
        terrain_fn: WorldTerrainFn,
        progress: Progress | None = None,
    ) -> dict[str, Any]:
        """Train on the segments of every training vehicle pooled (their terrain features are those at the
        true poses: ``terrain_fn`` is not called). ``progress(step, steps, loss)`` after each step. The
        record: settings, seed, terrain, context (most tokens read), transitions trained on, steps taken,
        best_step, initial_val_loss and best_val_loss (normalised MSE), history ({step, train_loss,
        val_loss} of each validation) and seconds."""
        if not tasks:
            raise ValueError("AnyCar.fit needs at least one training vehicle's segments")
        for what, key in (
            ("state width", lambda g: g.x.shape[-1]),
            ("terrain feature shape", lambda g: g.feature_shape),
            ("segment length", lambda g: g.horizon),
        ):
            values = {vid: key(seg) for vid, seg in tasks.items()}
            if len(set(values.values())) > 1:
                raise ValueError(f"the training vehicles' segments disagree on the {what}: {values}")
        start, s = time.perf_counter(), self.settings
        pooled = _concat(list(tasks.values()))
        train_rows, val_rows = validation_split(len(pooled), s.val_fraction, self.seed)
        train, val = pooled.select(torch.from_numpy(train_rows)), pooled.select(torch.from_numpy(val_rows))
        state_history = (pooled.x.shape[-1] - input_dim(0)) // 2
        with torch.random.fork_rng():
            torch.manual_seed(self.seed)
            net = CausalDynamics(
                pooled.feature_shape, state_history, min(s.history, pooled.horizon), s, self.terrain
            )
        x = train.x.flatten(0, 1)
        net.fit_normalization(
            x,
            increment_targets(x, train.x_next.flatten(0, 1)),
            train.elev.flatten(0, 1),
            train.sem.flatten(0, 1),
        )
        optimizer = torch.optim.Adam(net.parameters(), lr=s.lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, s.steps, s.lr / 10)
        record = _train(net, train, val, s.steps, s.batch, optimizer, scheduler, s, self.seed, progress)
        self.model = AnyCarModel(net)
        return {
            "settings": asdict(s),
            "seed": self.seed,
            "terrain": self.terrain,
            "context": net.context,
            "transitions": len(train) * train.horizon,
            **record,
            "seconds": time.perf_counter() - start,
        }

    def adapt(
        self, data: TrajectorySegments, terrain_fn: WorldTerrainFn, progress: Progress | None = None
    ) -> tuple[AnyCarModel, dict[str, Any]]:
        """A copy of the fleet-trained model fine-tuned on a novel vehicle's segments (terrain features at
        the true poses: ``terrain_fn`` is not called); the fleet-trained model is left unchanged. The
        record: steps taken, best_step, the validation losses and history as :meth:`fit`'s (None and
        empty without a held-back tenth), early_stopped_on (segments held back, 0 for none), transitions,
        loss_before and loss_after (normalised MSE over every window of ``data``) and seconds."""
        if self.model is None:
            raise ValueError(f"{self.name}: adapt before fit")
        fleet = self.model.net
        if data.x.shape[-1] != fleet.state_dim or data.feature_shape != fleet.feature_shape:
            raise ValueError(
                f"{self.name} was fit on state inputs of width {fleet.state_dim} and terrain features "
                f"{fleet.feature_shape}, got {data.x.shape[-1]} and {data.feature_shape}"
            )
        start, s = time.perf_counter(), self.settings
        net = copy.deepcopy(fleet)
        length = min(net.context, data.horizon)
        before = _mean_loss(net, data, length)
        train, val = data, None
        if len(data) >= _MIN_VAL_SEGMENTS:
            train_rows, val_rows = validation_split(len(data), 0.1, self.seed)
            train, val = data.select(torch.from_numpy(train_rows)), data.select(torch.from_numpy(val_rows))
        optimizer = torch.optim.Adam(net.parameters(), lr=s.finetune_lr)
        steps = s.finetune_steps if val is not None else s.few_shot_steps
        record = _train(net, train, val, steps, s.finetune_batch, optimizer, None, s, self.seed + 1, progress)
        return AnyCarModel(net), {
            **record,
            "early_stopped_on": len(val) if val is not None else 0,
            "transitions": len(data) * data.horizon,
            "loss_before": before,
            "loss_after": _mean_loss(net, data, length),
            "seconds": time.perf_counter() - start,
        }
