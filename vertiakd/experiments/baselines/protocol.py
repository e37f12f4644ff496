"""What every Table II baseline is to the evaluation (:class:`Baseline`): trained once on the training
fleet's data, then adapted to a novel vehicle's trajectories into an increment model that Table I's
rollout and metric score (:func:`vertiakd.experiments.one_step.window_errors`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

from vertiakd.fe_training import TrajectorySegments
from vertiakd.function_encoder import ProgressFn, WorldTerrainFn

# progress(step, total steps, loss) after each optimiser step
Progress = ProgressFn


@runtime_checkable
class AdaptedModel(Protocol):
    """``model(x_in (N, 8 + 2H), u (N, 2), elev (N, C, H, W), sem (N, C, H, W)) -> y (N, 6)`` (m, rad): the
    increment ``x_{t+1} - s0`` of one step (:data:`vertiakd.experiments.one_step.IncrementModel`). A
    model that keeps a history of its inputs also has ``begin_rollout(n)``, which
    :func:`vertiakd.experiments.one_step.rollout_model` calls before the first step of every rollout of
    ``n`` windows."""

    def __call__(self, x: Tensor, u: Tensor, elev: Tensor, sem: Tensor) -> Tensor: ...


class Baseline(Protocol):
    """A Table II baseline. ``fit`` trains it on the training fleet (one task per training vehicle, each a
    set of segments of consecutive transitions, terrain features at the true poses); ``adapt`` returns a
    new model adapted to a novel vehicle's segments and leaves the fleet-trained one unchanged, so that
    one fit serves every vehicle and every amount of adaptation data. Both return a JSON-able record of
    what they did: steps taken, wall time (s), losses, and the settings that bound the effort."""

    name: str  # the baseline's key in Table II

    def fit(
        self,
        tasks: Mapping[str, TrajectorySegments],
        terrain_fn: WorldTerrainFn,
        progress: Progress | None = None,
    ) -> dict[str, Any]: ...

    def adapt(
        self,
        data: TrajectorySegments,
        terrain_fn: WorldTerrainFn,
        progress: Progress | None = None,
    ) -> tuple[AdaptedModel, dict[str, Any]]: ...
