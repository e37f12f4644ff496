"""The MAML baseline of Table II: model-agnostic meta-learning (Finn, Abbeel and Levine, "Model-Agnostic
Meta-Learning for Fast Adaptation of Deep Networks", ICML 2017) of a one-step dynamics model.

From the paper: the initial weights of a network are meta-trained so that a few SGD steps on a task's
support set minimise the loss on that task's query set; Adam on the post-adaptation query loss,
differentiated through the inner steps (second order, or first order: FOMAML).

Ours: the network is Table I's terrain-conditioned :class:`~vertiakd.experiments.one_step.OneStepMLP`,
the loss its normalised one-step increment MSE (as :func:`~vertiakd.experiments.one_step.train_one_step`
trains it), a task is one training vehicle, a support set is ``support_segments`` whole segments of it
(the evaluation adapts on 3 trajectories) and the query set other segments of the same vehicle. The
input and output normalisation is fit once on every fleet transition and is never adapted. Training is
early-stopped on the post-adaptation loss of held-back segments of every task, and :meth:`MAML.adapt`
runs the inner loop on all of a novel vehicle's transitions (seeded minibatches where they are many).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.func import functional_call

from vertiakd.experiments.baselines.protocol import Progress
from vertiakd.experiments.one_step.model import OneStepMLP
from vertiakd.experiments.one_step.training import BestWeights, _one_step_loss, _Transitions
from vertiakd.fe_training import TrajectorySegments
from vertiakd.function_encoder import WorldTerrainFn, input_dim

# (x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W), increment y (N, 6))
_Batch = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
_Params = Mapping[str, Tensor]


@dataclass(frozen=True)
class MAMLSettings:
    """The network, the meta-training and the adaptation. Budget of the defaults: a fit on about 27,000
    fleet transitions (5 vehicles x 5,400, 16-step segments) takes about 3-7 minutes on one CPU core,
    second order: 0.1-0.2 s an outer step, at most 2,000 of them (1,000 took 99-136 s on the quick
    fleet beside other jobs), and a search of three inner steps (below)."""

    meta_steps: int = 2000  # most outer (Adam) steps; the quick fleet's validation loss still fell at 1000
    meta_batch: int = 4  # tasks (vehicles) per outer step; all of them where there are fewer
    support_segments: int = 3  # whole segments per support set: the evaluation adapts on 3 trajectories
    query_segments: int = 8  # other segments of the same vehicle per query set
    inner_steps: int = 3  # SGD steps on the support set per task
    # SGD step of the inner loop and of the adaptation. Searched on the quick fleet's validation loss
    # (1000 steps, clipped, seed 0): 0.2 -> 0.302, 0.05 -> 0.261, 0.01 -> 0.256; 0.05 keeps the
    # adaptation's steps large enough to move the network.
    inner_lr: float = 0.05
    meta_lr: float = 1e-3  # Adam step on the initial weights
    first_order: bool = False  # FOMAML: no gradient through the inner steps' gradients
    hidden: int = 128  # width of both hidden layers of the OneStepMLP
    terrain_dim: int = 32  # fused terrain features of the OneStepMLP
    val_fraction: float = 0.1  # segments of each task held back (at least support_segments + 1)
    eval_every: int = 50  # outer steps between validation losses
    patience: int = 6  # validation losses without a gain before meta-training stops
    # Bound on the meta-gradient's norm: second-order meta-gradients spike (the quick fleet's went to NaN
    # within 300 steps at inner_lr 0.2 unclipped).
    max_grad_norm: float = 1.0
    adapt_steps: int = 10  # SGD steps of adapt(); more than inner_steps is allowed
    adapt_batch: int = 2048  # transitions per adaptation step; all of them where they are fewer

    def __post_init__(self) -> None:
        positive: tuple[str, ...] = ("meta_steps", "meta_batch", "support_segments", "query_segments")
        positive += ("inner_steps", "hidden", "terrain_dim", "eval_every", "patience")
        positive += ("adapt_steps", "adapt_batch")
        bad = [n for n in positive if getattr(self, n) < 1]
        bad += [n for n in ("inner_lr", "meta_lr", "max_grad_norm") if not getattr(self, n) > 0]
        if not 0 < self.val_fraction < 1:
            bad.append("val_fraction (in (0, 1))")
        if bad:
            raise ValueError(f"MAML settings must be positive: {', '.join(bad)}")


def _take(data: _Transitions, segments: np.ndarray, horizon: int) -> _Batch:
    """Every transition of ``segments`` (S,), indices of the (M, T) segments ``data`` was flattened from."""
    return data.take((torch.from_numpy(segments)[:, None] * horizon + torch.arange(horizon)).flatten())


@dataclass(frozen=True)
class _Task:
    """One vehicle's transitions, the segments to meta-train on and its fixed validation sets."""

    data: _Transitions
    horizon: int
    train: np.ndarray  # segment indices
    val_support: _Batch
    val_query: _Batch

    def take(self, segments: np.ndarray) -> _Batch:
        return _take(self.data, segments, self.horizon)


def _loss(model: OneStepMLP, params: _Params, batch: _Batch) -> Tensor:
    """The normalised one-step MSE of ``model`` with ``params``: (pred - y) / y_std is the z-scored
    output's error, as the normalisation is an affine map."""
    x, u, elev, sem, y = batch
    return ((functional_call(model, dict(params), (x, u, elev, sem)) - y) / model.y_std).square().mean()


def _sgd_step(
    model: OneStepMLP, params: _Params, batch: _Batch, lr: float, create_graph: bool
) -> tuple[_Params, Tensor]:
    """One inner-loop step: the weights after SGD on ``batch``, and the loss before it."""
    loss = _loss(model, params, batch)
    grads = torch.autograd.grad(loss, tuple(params.values()), create_graph=create_graph)
    return {n: p - lr * g for (n, p), g in zip(params.items(), grads, strict=True)}, loss


def _inner_loop(
    model: OneStepMLP, params: _Params, support: _Batch, steps: int, lr: float, create_graph: bool
) -> _Params:
    """The weights after ``steps`` SGD steps on ``support``; a function of ``params`` for the outer
    gradient, through the inner gradients too where ``create_graph``."""
    for _ in range(steps):
        params, _ = _sgd_step(model, params, support, lr, create_graph)
    return params


def _shapes(segments: TrajectorySegments) -> tuple[int, tuple[int, int, int]]:
    """(state width 8 + 2H, terrain feature shape (C, H, W))."""
    return int(segments.x.shape[-1]), segments.feature_shape


class MAML:
    """The MAML baseline (:class:`~vertiakd.experiments.baselines.Baseline`): :meth:`fit` meta-trains
    :attr:`model`, the initial weights, across the training vehicles; :meth:`adapt` fine-tunes a copy.
    ``seed`` fixes the initialisation, the validation split and every draw: the same seed gives the same
    fit and adaptations."""

    name = "maml"

    def __init__(self, settings: MAMLSettings | None = None, seed: int = 0) -> None:
        self.settings = MAMLSettings() if settings is None else settings
        self.seed = int(seed)
        self.model: OneStepMLP | None = None  # the meta-trained initial weights, after fit

    def _tasks(self, tasks: Mapping[str, TrajectorySegments]) -> list[_Task]:
        """Each vehicle's split: a seeded ``val_fraction`` of its segments held back, support segments
        drawn from them and the rest scored; the others meta-trained on."""
        s = self.settings
        if len(tasks) < 2:
            raise ValueError(f"MAML needs at least 2 training vehicles (tasks), got {len(tasks)}")
        first = next(iter(tasks))
        width, features = _shapes(tasks[first])
        rng = np.random.default_rng(self.seed)
        out = []
        for vid, seg in tasks.items():
            if _shapes(seg) != (width, features):
                raise ValueError(
                    f"task {vid!r} has state width {_shapes(seg)[0]} and terrain features "
                    f"{seg.feature_shape}, task {first!r} {width} and {features}: tasks must agree"
                )
            n_val = max(s.support_segments + 1, round(s.val_fraction * len(seg)))
            need = n_val + s.support_segments + s.query_segments
            if len(seg) < need:
                raise ValueError(
                    f"task {vid!r} has {len(seg)} segments, MAML needs {need}: {n_val} held back for "
                    f"validation and {s.support_segments} support + {s.query_segments} query to train on"
                )
            order, data, k = rng.permutation(len(seg)), _Transitions.of(seg), s.support_segments
            held = order[:n_val]
            val_support, val_query = _take(data, held[:k], seg.horizon), _take(data, held[k:], seg.horizon)
            out.append(_Task(data, seg.horizon, np.sort(order[n_val:]), val_support, val_query))
        return out

    def _val_loss(self, model: OneStepMLP, tasks: list[_Task]) -> float:
        """Mean over tasks of the held-back query loss after the inner loop on the held-back support."""
        s, params = self.settings, dict(model.named_parameters())
        losses = []
        for task in tasks:
            adapted = _inner_loop(model, params, task.val_support, s.inner_steps, s.inner_lr, False)
            with torch.no_grad():
                losses.append(float(_loss(model, adapted, task.val_query)))
        return float(np.mean(losses))

    def fit(
        self,
        tasks: Mapping[str, TrajectorySegments],
        terrain_fn: WorldTerrainFn,
        progress: Progress | None = None,
    ) -> dict[str, Any]:
        """Meta-train on ``tasks`` (vehicle id -> its segments, x (M, T, 8 + 2H), terrain features
        (M, T, C, H, W); at least 2 vehicles, each of at least ``support_segments + query_segments``
        segments besides the held-back ones). ``terrain_fn`` is not read: the one-step losses use the
        features recorded at the true poses. ``progress(step, meta_steps, query loss)`` after each outer
        step. Returns the record: settings, steps, best step, initial and best validation loss, the
        validation history, seconds."""
        s, start = self.settings, time.perf_counter()
        split = self._tasks(tasks)
        width, features = _shapes(next(iter(tasks.values())))
        with torch.random.fork_rng():
            torch.manual_seed(self.seed)
            model = OneStepMLP(features, (width - input_dim(0)) // 2, s.hidden, s.terrain_dim)
        fields = ("x", "y", "elev", "sem")
        model.fit_normalization(*(torch.cat([getattr(t.data, f) for t in split]) for f in fields))
        params = dict(model.named_parameters())
        optimizer = torch.optim.Adam(params.values(), lr=s.meta_lr)
        gen = torch.Generator().manual_seed(self.seed)
        n_tasks, draw = len(split), s.support_segments + s.query_segments

        initial = self._val_loss(model, split)
        keep = BestWeights(model, initial, s.patience)
        history: list[dict[str, float]] = []
        since: list[float] = []
        step, skipped = 0, 0
        for step in range(1, s.meta_steps + 1):
            optimizer.zero_grad(set_to_none=True)
            chosen = torch.randperm(n_tasks, generator=gen)[: s.meta_batch].tolist()
            total = 0.0
            for i in chosen:
                task = split[i]
                pick = task.train[torch.randperm(len(task.train), generator=gen)[:draw].numpy()]
                support, query = task.take(pick[: s.support_segments]), task.take(pick[s.support_segments :])
                adapted = _inner_loop(model, params, support, s.inner_steps, s.inner_lr, not s.first_order)
                loss = _loss(model, adapted, query) / len(chosen)
                loss.backward()  # per task, so that only one task's graph is held at a time
                total += float(loss.detach())
            if not np.isfinite(total):
                # A non-finite meta-gradient would poison Adam's moments for good: skip the step, count it.
                skipped += 1
                optimizer.zero_grad(set_to_none=True)
                continue
            torch.nn.utils.clip_grad_norm_(params.values(), s.max_grad_norm)
            optimizer.step()
            since.append(total)
            if progress is not None:
                progress(step, s.meta_steps, total)
            if step % s.eval_every == 0 or step == s.meta_steps:
                val = self._val_loss(model, split)
                history.append({"step": step, "train_loss": float(np.mean(since)), "val_loss": val})
                since = []
                if keep.update(model, val, step):
                    break
        keep.restore(model)
        model.eval()
        self.model = model
        return {
            "settings": asdict(s),
            "seed": self.seed,
            "tasks": list(tasks),
            "steps": step,
            "best_step": keep.step,
            "skipped_steps": skipped,
            "initial_val_loss": initial,
            "best_val_loss": keep.loss,
            "history": history,
            "seconds": time.perf_counter() - start,
        }

    def adapt(
        self,
        data: TrajectorySegments,
        terrain_fn: WorldTerrainFn,
        progress: Progress | None = None,
    ) -> tuple[OneStepMLP, dict[str, Any]]:
        """A copy of the meta-trained network after ``adapt_steps`` SGD steps at ``inner_lr`` (the inner
        loop as meta-trained; more steps than its ``inner_steps`` are allowed, the default is 10) on the
        normalised one-step MSE of every transition of ``data`` (x (M, T, 8 + 2H), terrain features
        (M, T, C, H, W) as in fit): full batch when they are at most ``adapt_batch``, else seeded
        minibatches of ``adapt_batch``. ``terrain_fn`` is not read. The meta-trained weights are left
        unchanged. Returns the model in eval mode, ``model(x (N, 8 + 2H), u (N, 2), elev (N, C, H, W),
        sem (N, C, H, W)) -> increments (N, 6)``, and the record: steps, transitions, seconds and the
        one-step loss on ``data`` before and after."""
        if self.model is None:
            raise ValueError("MAML.adapt called before fit: there are no meta-trained weights")
        s, start = self.settings, time.perf_counter()
        expected = (self.model.state_dim, self.model.feature_shape)
        if _shapes(data) != expected:
            raise ValueError(
                f"adaptation data has state width {_shapes(data)[0]} and terrain features "
                f"{data.feature_shape}, the meta-trained network {expected[0]} and {expected[1]}"
            )
        model = copy.deepcopy(self.model)
        trans = _Transitions.of(data)
        n = len(trans.x)
        before = _one_step_loss(model, trans)
        gen = torch.Generator().manual_seed(self.seed)
        params = dict(model.named_parameters())
        for step in range(1, s.adapt_steps + 1):
            rows = slice(None) if n <= s.adapt_batch else torch.randperm(n, generator=gen)[: s.adapt_batch]
            new, loss = _sgd_step(model, params, trans.take(rows), s.inner_lr, False)
            with torch.no_grad():
                for name, p in params.items():
                    p.copy_(new[name])
            if progress is not None:
                progress(step, s.adapt_steps, float(loss.detach()))
        model.eval()
        return model, {
            "steps": s.adapt_steps,
            "transitions": n,
            "batch": min(n, s.adapt_batch),
            "seconds": time.perf_counter() - start,
            "loss_before": before,
            "loss_after": _one_step_loss(model, trans),
        }
