"""``vertiakd eval baselines``: the paper's Table II (Sec. V-A.2, few-shot generalisation) on our simulator.

VertiAKD's prior from three trajectories of a novel vehicle against baselines trained on the same
training-fleet data (:mod:`vertiakd.experiments.baselines`: MAML, AnyCar, AnyCar-Terrain) and adapted
with three and with 400 of its trajectories, each fit once per seed, all scored on the held-out windows
of Table I's split with Table I's 64-step pose MSE, each with its adaptation wall time.

* :mod:`.settings`: the sizes of a run (:class:`FewShotSettings`);
* :mod:`.fleet`: the training fleet as one task per vehicle (:func:`fleet_tasks`);
* :mod:`.run`: the whole run (:func:`run_few_shot`), resumable per baseline and seed;
* :mod:`.report`: ``report.md`` from the results alone and the plot.
"""

from __future__ import annotations

from vertiakd.experiments.few_shot.fleet import episode_chunks, fleet_tasks
from vertiakd.experiments.few_shot.report import plot_few_shot, render_report
from vertiakd.experiments.few_shot.run import adaptation_data, run_few_shot
from vertiakd.experiments.few_shot.settings import FewShotSettings

__all__ = [
    "FewShotSettings",
    "adaptation_data",
    "episode_chunks",
    "fleet_tasks",
    "plot_few_shot",
    "render_report",
    "run_few_shot",
]
