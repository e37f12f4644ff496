"""The MAML baseline (vertiakd/experiments/baselines/maml.py) on the synthetic fleet: meta-training
learns, adapting to a vehicle inside the fleet's gain box (not one of its corners) on 3 trajectories
lowers its one-step and 16-step rollout errors, the fleet weights stay as they were, a seed fixes it all."""

import json
from dataclasses import asdict, replace

import pytest
import torch

from tests.experiments.synthetic_fleet import flat_terrain, fleet, vehicle_segments
from vertiakd.experiments.baselines import MAML, AdaptedModel, MAMLSettings
from vertiakd.experiments.one_step import window_errors
from vertiakd.experiments.one_step.training import _one_step_loss, _Transitions

# Small enough for a unit test (a few seconds); the 3x larger meta_lr than the default makes up for the steps.
SMALL = MAMLSettings(
    meta_steps=100,
    meta_batch=2,
    query_segments=4,
    inner_steps=2,
    inner_lr=0.2,
    meta_lr=3e-3,
    hidden=32,
    terrain_dim=4,
    eval_every=20,
    patience=5,
)
TINY = replace(SMALL, meta_steps=6, eval_every=3, adapt_batch=32)  # for what needs no learning


@pytest.fixture(scope="module")
def threads():
    # One torch thread, as the commands run: contending threads make these small batches crawl.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tasks():
    return fleet(n_per_vehicle=24, length=16)


@pytest.fixture(scope="module")
def novel():
    """(3 adaptation trajectories of 64 steps, as the evaluation adapts on, and 40 held-out segments of 16
    steps) of a vehicle inside the gain box, away from its centre: nearer the fleet's average, the
    meta-trained network leaves adaptation too little to correct for a margin a test can hold."""
    return vehicle_segments(0.7, 1.3, 3, 64, seed=11), vehicle_segments(0.7, 1.3, 40, 16, seed=12)


@pytest.fixture(scope="module")
def fitted(tasks, threads):
    maml = MAML(SMALL, seed=0)
    return maml, maml.fit(tasks, flat_terrain)


def _pose_mse(model, windows) -> float:
    return float(window_errors(model, windows, flat_terrain, horizon=16).pose_sq.mean())


@pytest.mark.slow
def test_fit_learns_and_records(fitted):
    maml, record = fitted
    assert json.loads(json.dumps(record)) == record
    assert record["settings"] == asdict(SMALL) and record["seed"] == 0
    assert record["tasks"] == ["a", "b", "c", "d"]
    assert 0 < record["best_step"] <= record["steps"] <= SMALL.meta_steps
    assert [h["step"] for h in record["history"]] == list(range(20, record["steps"] + 1, 20))
    assert record["best_val_loss"] == min(h["val_loss"] for h in record["history"])
    # From the untrained network's post-adaptation loss to a small fraction of it.
    assert record["best_val_loss"] < 0.03 * record["initial_val_loss"]
    assert record["seconds"] > 0 and not maml.model.training


@pytest.mark.slow
def test_adaptation_lowers_the_novel_vehicles_errors(fitted, novel):
    maml, _ = fitted
    support, held = novel
    adapted, record = maml.adapt(support, flat_terrain)
    assert isinstance(adapted, AdaptedModel) and not adapted.training
    assert adapted(held.x[:, 0], held.u[:, 0], held.elev[:, 0], held.sem[:, 0]).shape == (40, 6)
    assert record["steps"] == SMALL.adapt_steps and record["transitions"] == record["batch"] == 192
    assert record["loss_after"] < 0.8 * record["loss_before"]
    heldout = _Transitions.of(held)
    assert _one_step_loss(adapted, heldout) < 0.85 * _one_step_loss(maml.model, heldout)
    assert _pose_mse(adapted, held) < 0.8 * _pose_mse(maml.model, held)


@pytest.mark.slow
def test_adapt_leaves_the_fleet_weights_unchanged(fitted, novel):
    maml, _ = fitted
    before = {k: v.clone() for k, v in maml.model.state_dict().items()}
    adapted, _ = maml.adapt(novel[0], flat_terrain)
    after = maml.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not torch.equal(adapted.net[0].weight, after["net.0.weight"])
    # The normalisation is fit on the fleet and not adapted.
    assert torch.equal(adapted.y_std, after["y_std"]) and torch.equal(adapted.x_mean, after["x_mean"])


@pytest.mark.slow
def test_many_trajectories_adapt_in_seeded_minibatches(fitted, novel):
    maml, _ = fitted
    held = novel[1]
    small_batch = MAML(replace(SMALL, adapt_batch=64), seed=0)
    small_batch.model = maml.model
    adapted, record = small_batch.adapt(held, flat_terrain)
    assert record["transitions"] == 640 and record["batch"] == 64
    assert record["loss_after"] < 0.85 * record["loss_before"]
    again, _ = small_batch.adapt(held, flat_terrain)
    assert all(torch.equal(a, b) for a, b in zip(adapted.parameters(), again.parameters(), strict=True))


@pytest.mark.slow
def test_same_seed_same_fit_and_adaptation(tasks, novel, threads):
    runs = []
    for seed in (3, 3, 4):
        maml = MAML(TINY, seed=seed)
        record = maml.fit(tasks, flat_terrain)
        adapted, adapt_record = maml.adapt(novel[0], flat_terrain)  # 192 transitions in minibatches of 32
        record.pop("seconds"), adapt_record.pop("seconds")
        runs.append((maml.model.state_dict(), record, adapted.state_dict(), adapt_record))
    (fit_a, rec_a, ad_a, adrec_a), (fit_b, rec_b, ad_b, adrec_b), (fit_c, *_) = runs
    assert rec_a == rec_b and adrec_a == adrec_b and adrec_a["batch"] == 32
    assert all(torch.equal(fit_a[k], fit_b[k]) and torch.equal(ad_a[k], ad_b[k]) for k in fit_a)
    assert not torch.equal(fit_a["net.0.weight"], fit_c["net.0.weight"])


@pytest.mark.slow
def test_first_order_meta_trains_and_differs_from_second_order(tasks, novel, threads):
    one_step = replace(TINY, meta_steps=1)
    weights = {}
    for first_order in (False, True):
        maml = MAML(replace(one_step, first_order=first_order), seed=0)
        maml.fit(tasks, flat_terrain)
        weights[first_order] = maml.model.net[0].weight
    # Same draws, one outer step: only the dropped second-order terms tell them apart.
    assert not torch.allclose(weights[False], weights[True])

    fomaml = MAML(replace(SMALL, first_order=True, meta_steps=60), seed=0)
    record = fomaml.fit(tasks, flat_terrain)
    assert record["best_val_loss"] < 0.05 * record["initial_val_loss"]
    support, held = novel
    adapted, _ = fomaml.adapt(support, flat_terrain)
    heldout = _Transitions.of(held)
    assert _one_step_loss(adapted, heldout) < 0.85 * _one_step_loss(fomaml.model, heldout)
    assert _pose_mse(adapted, held) < 0.8 * _pose_mse(fomaml.model, held)


def test_settings_are_validated():
    with pytest.raises(ValueError, match="patience, inner_lr"):
        MAMLSettings(inner_lr=0.0, patience=0)
    with pytest.raises(ValueError, match=r"val_fraction \(in \(0, 1\)\)"):
        MAMLSettings(val_fraction=1.0)
    with pytest.raises(ValueError, match="support_segments"):
        MAMLSettings(support_segments=0)


def test_bad_tasks_and_data_raise(tasks, novel):
    maml = MAML(TINY, seed=0)
    with pytest.raises(ValueError, match="before fit"):
        maml.adapt(novel[0], flat_terrain)
    with pytest.raises(ValueError, match="at least 2 training vehicles"):
        maml.fit({"a": tasks["a"]}, flat_terrain)
    # 4 held back (support 3 + 1 scored) and 3 support + 4 query to train on: 11.
    short = {**tasks, "b": tasks["b"].select(slice(0, 10))}
    with pytest.raises(ValueError, match="task 'b' has 10 segments, MAML needs 11"):
        maml.fit(short, flat_terrain)
    longer_history = vehicle_segments(0.9, 1.1, 24, 16, seed=5, history=2)
    with pytest.raises(ValueError, match="task 'e' has state width 12"):
        maml.fit({**tasks, "e": longer_history}, flat_terrain)
    seg = tasks["c"]
    wide = replace(seg, elev=seg.elev.repeat(1, 1, 2, 1, 1), sem=seg.sem.repeat(1, 1, 2, 1, 1))
    with pytest.raises(ValueError, match=r"terrain features \(2, 2, 2\)"):
        maml.fit({**tasks, "c": wide}, flat_terrain)
    assert maml.model is None


@pytest.mark.slow
def test_adapt_rejects_data_of_another_width(fitted):
    maml, _ = fitted
    with pytest.raises(ValueError, match="adaptation data has state width 12"):
        maml.adapt(vehicle_segments(0.9, 1.1, 3, 16, seed=5, history=2), flat_terrain)


@pytest.mark.slow
def test_a_non_finite_meta_step_is_skipped_not_taken(threads, tasks, monkeypatch):
    from vertiakd.experiments.baselines import maml

    calls = {"n": 0}
    real = maml._loss

    def sometimes_nan(*args):
        calls["n"] += 1
        loss = real(*args)
        # The initial validation makes 4 tasks x (2 inner + 1 query) calls and each meta-step 2 x 3:
        # call 21 is the second meta-step's first query loss.
        return loss * float("nan") if calls["n"] == 21 else loss

    monkeypatch.setattr(maml, "_loss", sometimes_nan)
    model = MAML(TINY, seed=0)
    record = model.fit(tasks, flat_terrain)
    assert record["skipped_steps"] == 1
    assert all(torch.isfinite(p).all() for p in model.model.parameters())
    assert all(h["train_loss"] == h["train_loss"] for h in record["history"])  # no NaN reached the log
