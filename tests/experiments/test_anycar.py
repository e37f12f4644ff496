"""The AnyCar baselines on the synthetic fleet: fleet training, fine-tuning to a vehicle outside the
fleet's gains, the rollout buffer, causality, the terrain token, determinism and the errors."""

from dataclasses import replace

import pytest
import torch

from tests.experiments.synthetic_fleet import flat_terrain, fleet, vehicle_segments
from vertiakd.experiments.baselines import AdaptedModel, AnyCar, AnyCarSettings
from vertiakd.experiments.one_step import rollout_model, window_errors

SMALL = AnyCarSettings(
    history=8,
    width=32,
    layers=1,
    ffn=64,
    steps=200,
    batch=32,
    eval_every=50,
    finetune_steps=200,
    few_shot_steps=150,
    finetune_lr=1e-3,
)
NOVEL = (1.8, 1.0)  # speed gain above every training vehicle's


@pytest.fixture(scope="module")
def threads():
    # One torch thread, as the commands run: two contending threads make these small batches crawl.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def fitted(threads):
    """(baseline, fit record) of the plain AnyCar on the synthetic fleet."""
    baseline = AnyCar(SMALL, seed=0)
    return baseline, baseline.fit(fleet(32, 16), flat_terrain)


@pytest.fixture(scope="module")
def heldout():
    """Held-out 16-step segments of the novel vehicle."""
    return vehicle_segments(*NOVEL, 24, 16, seed=99)


def _pose_mse(model: AdaptedModel, windows) -> float:
    return float(window_errors(model, windows, flat_terrain, horizon=16).pose_sq.mean())


@pytest.mark.slow
def test_fit_learns_the_fleet(fitted):
    baseline, record = fitted
    assert baseline.name == "anycar" and isinstance(baseline.model, AdaptedModel)
    assert AnyCar(SMALL, 0, terrain=True).name == "anycar_terrain"
    assert record["settings"]["history"] == 8 and record["settings"]["steps"] == 200
    assert record["context"] == 8 and record["transitions"] > 0.85 * 4 * 32 * 16
    assert 1 <= record["best_step"] <= record["steps"] <= SMALL.steps
    assert [h["step"] for h in record["history"]][:2] == [50, 100]
    assert record["best_val_loss"] < 0.1 * record["initial_val_loss"]
    assert record["seconds"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("segments", [3, 40])
def test_adaptation_lowers_the_novel_vehicles_pose_error(fitted, heldout, segments):
    baseline, _ = fitted
    assert baseline.model is not None
    fleet_state = {k: v.clone() for k, v in baseline.model.net.state_dict().items()}
    adapted, record = baseline.adapt(vehicle_segments(*NOVEL, segments, 16, seed=7), flat_terrain)
    unadapted_mse, adapted_mse = _pose_mse(baseline.model, heldout), _pose_mse(adapted, heldout)
    assert adapted_mse < 0.9 * unadapted_mse
    assert record["loss_after"] < record["loss_before"]
    assert record["transitions"] == segments * 16
    # A held-back tenth of 40 segments stops it early; 3 segments give the fixed few-shot steps.
    assert record["early_stopped_on"] == (4 if segments == 40 else 0)
    assert record["steps"] == SMALL.few_shot_steps or segments == 40
    # The fleet-trained model is not the one fine-tuned.
    after = baseline.model.net.state_dict()
    assert all(torch.equal(fleet_state[k], after[k]) for k in fleet_state)


@pytest.mark.slow
def test_begin_rollout_empties_the_buffer(fitted, heldout):
    model = fitted[0].model
    w = heldout.select(slice(0, 6))

    def rollout() -> torch.Tensor:
        terrain = (w.elev[:, 0], w.sem[:, 0])  # flat: the same features at every pose
        return rollout_model(model, w.x[:, 0], w.poses[:, 0], w.u, lambda poses: terrain).x_next

    first, second = rollout(), rollout()
    assert torch.equal(first, second)
    # Without the reset the second rollout's first step would read the first rollout's last steps.
    step = (w.x[:, 0], w.u[:, 0], w.elev[:, 0], w.sem[:, 0])
    model.begin_rollout(6)
    alone = model(*step)
    model(*step)
    assert not torch.allclose(alone, model(*step), atol=1e-4)


@pytest.mark.slow
def test_predictions_are_causal_and_match_the_rollout(fitted, heldout):
    model = fitted[0].model
    assert model is not None
    w = heldout.select(slice(0, 4))
    seq = (w.x[:, :8], w.u[:, :8], w.elev[:, :8], w.sem[:, :8])
    base = model.sequence(*seq)
    later = (w.x[:, :8].clone(), w.u[:, :8].clone(), *seq[2:])
    later[0][:, 5:] += 1.0
    later[1][:, 5:] = -later[1][:, 5:]
    changed = model.sequence(*later)
    assert torch.allclose(base[:, :5], changed[:, :5], atol=1e-6)
    assert (base[:, 5:] - changed[:, 5:]).abs().max() > 1e-3
    # Step by step, the buffer gives the teacher-forced predictions; past 8 steps, those of the last 8.
    model.begin_rollout(4)
    steps = torch.stack([model(w.x[:, t], w.u[:, t], w.elev[:, t], w.sem[:, t]) for t in range(12)], 1)
    assert torch.allclose(steps[:, :8], base, atol=1e-5)
    tail = model.sequence(w.x[:, 4:12], w.u[:, 4:12], w.elev[:, 4:12], w.sem[:, 4:12])
    assert torch.allclose(steps[:, 11], tail[:, -1], atol=1e-5)


@pytest.mark.slow
def test_only_the_terrain_variant_reads_the_terrain(fitted, heldout, threads):
    few = replace(SMALL, steps=20, eval_every=10)
    terrain = AnyCar(few, seed=0, terrain=True)
    terrain.fit(fleet(12, 16), flat_terrain)
    w = heldout.select(slice(0, 4))
    bumpy = (w.elev[:, :8] + torch.linspace(-1, 1, 2 * 2).reshape(2, 2), w.sem[:, :8] * 0.3)
    for baseline, reads in ((terrain, True), (fitted[0], False)):
        assert baseline.model is not None
        flat = baseline.model.sequence(w.x[:, :8], w.u[:, :8], w.elev[:, :8], w.sem[:, :8])
        moved = baseline.model.sequence(w.x[:, :8], w.u[:, :8], *bumpy)
        assert ((flat - moved).abs().max() > 1e-4) == reads


@pytest.mark.slow
def test_same_seed_same_results(threads):
    tiny = replace(SMALL, steps=30, eval_every=10, finetune_steps=10)
    tasks, data = fleet(12, 16), vehicle_segments(*NOVEL, 3, 16, seed=7)

    def run(seed: int) -> tuple[dict, torch.Tensor]:
        baseline = AnyCar(tiny, seed)
        record = baseline.fit(tasks, flat_terrain)
        adapted, _ = baseline.adapt(data, flat_terrain)
        return record, adapted.sequence(data.x[:, :8], data.u[:, :8], data.elev[:, :8], data.sem[:, :8])

    (rec_a, out_a), (rec_b, out_b), (rec_c, out_c) = run(3), run(3), run(4)
    assert rec_a["history"] == rec_b["history"] and torch.equal(out_a, out_b)
    assert rec_a["history"] != rec_c["history"] and not torch.allclose(out_a, out_c)


def test_settings_are_validated():
    with pytest.raises(ValueError, match="width, heads") as err:
        AnyCarSettings(width=0, heads=0, val_fraction=1.0)
    assert "val_fraction" in str(err.value)
    with pytest.raises(ValueError, match="heads \\(must divide width\\)"):
        AnyCarSettings(width=30, heads=4)
    with pytest.raises(ValueError, match="finetune_lr"):
        AnyCarSettings(finetune_lr=0.0)


def test_bad_inputs_raise(threads):
    tiny = replace(SMALL, steps=2, eval_every=1, finetune_steps=1)
    baseline = AnyCar(tiny, seed=0)
    with pytest.raises(ValueError, match="adapt before fit"):
        baseline.adapt(vehicle_segments(*NOVEL, 3, 8, seed=1), flat_terrain)
    with pytest.raises(ValueError, match="at least one training vehicle"):
        baseline.fit({}, flat_terrain)
    a = vehicle_segments(0.6, 0.5, 4, 8, seed=1)
    with pytest.raises(ValueError, match="state width"):
        baseline.fit({"a": a, "b": vehicle_segments(0.6, 0.5, 4, 8, seed=2, history=2)}, flat_terrain)
    wide = replace(a, elev=torch.zeros(4, 8, 1, 3, 3), sem=torch.zeros(4, 8, 1, 3, 3))
    with pytest.raises(ValueError, match="terrain feature shape"):
        baseline.fit({"a": a, "b": wide}, flat_terrain)
    baseline.fit({"a": a}, flat_terrain)
    with pytest.raises(ValueError, match="width 10 .* got 12"):
        baseline.adapt(vehicle_segments(*NOVEL, 3, 8, seed=1, history=2), flat_terrain)
    assert baseline.model is not None
    baseline.model.begin_rollout(4)
    with pytest.raises(ValueError, match="call begin_rollout"):
        baseline.model(a.x[:3, 0], a.u[:3, 0], a.elev[:3, 0], a.sem[:3, 0])
