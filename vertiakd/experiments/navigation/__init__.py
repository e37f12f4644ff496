"""``vertiakd eval navigation``: the paper's Table III (Sec. V-A.2, closed-loop trajectory tracking) on our
simulator, and a study of the model's one-step error under RLS.

For every vehicle configuration, in a *seen* world (default: the bundle's first training world) and an
*unseen* one (default: :func:`vertiakd.experiments.worlds.unseen_world`):

1. the vehicle explores for ``explore_s`` of vehicle time (the paper's minute) with the client's own
   drive (:func:`client.explore.explore`), and :class:`vertiakd.prior.PriorEngine` computes its
   ``alpha_prior`` from that log with the configuration given (conditional embeddings);
2. ``trials`` trials follow the reference path with the client's
   :class:`~client.vehicle_client.Navigator` in two modes, **adapted** (RLS refines alpha from the
   streamed transitions) and **fixed** (alpha stays at the prior). Trial i starts both modes from the
   same pose, the path start moved sideways and turned by a draw of seed ``(seed, i)``, with the same
   MPPI seed, so the two modes are compared pair by pair. Optional **cautious** modes (one per weight
   in ``NavigationSettings.cautious``) are adapted trials whose MPPI cost also charges the model's
   predictive variance from the RLS covariance (:func:`client.dynamics.planar_variance`): does making
   MPPI careful where the model is unsure help?

The vehicle runs in this process (:class:`sim.inprocess.InProcessLink`) in lockstep with the client:
MPPI plans once per 0.1 s simulated step on that step's state, as in real time, and the runs are
deterministic. The plans' wall times are reported, with the number that took longer than a step (they
would have been a step late in real time on this machine). Success is :func:`success_definition`.

Beyond the paper (``study``): on every adapted trial's own stream, the one-step position error
``|[dx, dy, dz] predicted - true|`` (m) of the fixed prior, of the RLS alpha at that moment (before it
learnt from that transition: the error :class:`client.adapt.OnlineAdaptation` tracks) and of a hindsight
reference like From Scratch's alpha: ridge regression (Eqn. 2) on all of the vehicle's navigation
transitions in that world, the floor the RLS alpha should approach. Errors are binned over the run's
time.

Modules, one job each: :mod:`.settings` (what a run is made of), :mod:`.world` (one vehicle in one
world), :mod:`.study` (the one-step study), :mod:`.run` (the whole run), :mod:`.report` and
:mod:`.plots`.
"""

from vertiakd.experiments.navigation.run import run_navigation
from vertiakd.experiments.navigation.settings import (
    ROLES,
    Mode,
    NavigationSettings,
    success_definition,
    trial_plans,
)
from vertiakd.experiments.navigation.study import stream_rows
from vertiakd.experiments.statistics import mcnemar_exact

__all__ = [
    "ROLES",
    "Mode",
    "NavigationSettings",
    "mcnemar_exact",
    "run_navigation",
    "stream_rows",
    "success_definition",
    "trial_plans",
]
