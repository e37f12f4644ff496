import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from mobility_synthetic import synthetic_windows

from vertiakd.config import VehicleConfig, preset
from vertiakd.logs import LogMeta, make_log
from vertiakd.triplets import (
    TripletSampler,
    config_span,
    embedding_separation,
    mobility_loss,
    symmetric_kl,
    terrain_signature,
    train_mobility_encoder,
    triplet_loss,
    triplet_margins,
    variance_loss,
)
from vertiakd.windows import WindowDataset, encode_windows

pytestmark = pytest.mark.usefixtures("torch_single_thread")


def _cfg(**update):
    base = {"batch": 32, "pool_size": 256, "pool_refresh": 10, "max_iters": 30, "eval_every": 10}
    return preset("quick").encoder.model_copy(update=base | update)


def test_terrain_signature_is_the_window_mean_and_population_variance():
    e = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [5.0, 6.0]]])  # (1, L=3, De=2)
    mu, var = terrain_signature(e)
    torch.testing.assert_close(mu, torch.tensor([[3.0, 2.0]]))
    torch.testing.assert_close(var, torch.tensor([[8 / 3, 8.0]]))


def test_symmetric_kl_matches_a_hand_computed_gaussian_pair():
    # N(0, 1) vs N(1, 4): KL(p||q) = ln 2 + 2/8 - 1/2, KL(q||p) = -ln 2 + 5/2 - 1/2, sum 1.75.
    one = symmetric_kl(
        torch.tensor([[0.0]]), torch.tensor([[1.0]]), torch.tensor([[1.0]]), torch.tensor([[4.0]]), eps=0
    )
    expected = (math.log(2) + 0.25 - 0.5) + (-math.log(2) + 2.5 - 0.5)
    assert float(one) == pytest.approx(expected, abs=1e-12)
    # Averaged over dimensions: the same pair plus an identical dimension halves it.
    two = symmetric_kl(
        torch.tensor([[0.0, 5.0]]),
        torch.tensor([[1.0, 2.0]]),
        torch.tensor([[1.0, 5.0]]),
        torch.tensor([[4.0, 2.0]]),
        eps=0,
    )
    assert float(two) == pytest.approx(expected / 2, abs=1e-12)


def test_symmetric_kl_is_symmetric_and_zero_on_identical_signatures():
    g = torch.Generator().manual_seed(0)
    mu, var = torch.randn(6, 10, generator=g), torch.rand(6, 10, generator=g) + 0.1
    kl = symmetric_kl(mu, var, mu, var)
    torch.testing.assert_close(kl, kl.T)
    torch.testing.assert_close(torch.diagonal(kl), torch.zeros(6, dtype=torch.float64), atol=1e-9, rtol=0)
    assert (kl[~torch.eye(6, dtype=torch.bool)] > 0.01).all()
    # The pairwise product form equals the per-dimension formula.
    v1, v2, d2 = var[0] + 1e-3, var[3] + 1e-3, (mu[0] - mu[3]) ** 2
    direct = (0.5 * ((v1 + d2) / v2 + (v2 + d2) / v1) - 1).mean()
    assert float(kl[0, 3]) == pytest.approx(float(direct), rel=1e-5)
    # Wide signatures (paper: De = 9216) are summed in dimension chunks with the same result.
    wide_mu, wide_var = torch.randn(2, 2500, generator=g), torch.rand(2, 2500, generator=g) + 0.1
    v1, v2, d2 = wide_var[0] + 1e-3, wide_var[1] + 1e-3, (wide_mu[0] - wide_mu[1]) ** 2
    direct = (0.5 * ((v1 + d2) / v2 + (v2 + d2) / v1) - 1).mean()
    assert float(symmetric_kl(wide_mu, wide_var, wide_mu, wide_var)[0, 1]) == pytest.approx(
        float(direct), rel=1e-5
    )
    with pytest.raises(ValueError, match="signature"):
        symmetric_kl(mu, var, mu[:, :3], var[:, :3])


def test_sampler_obeys_the_kl_rule():
    data = synthetic_windows()
    cfg = _cfg()
    sampler = TripletSampler(data, cfg, np.random.default_rng(0))
    trip = sampler.sample(200)
    v, tau = data.vehicle, trip.threshold
    # Candidates: half from the anchor's vehicle (never the anchor itself), half from other vehicles.
    assert trip.candidates.shape == (200, cfg.candidates)
    same = v[trip.candidates] == v[trip.anchor][:, None]
    np.testing.assert_array_equal(same, trip.same_vehicle)
    assert same[:, : cfg.candidates // 2].all() and not same[:, cfg.candidates // 2 :].any()
    assert not (trip.candidates[:, : cfg.candidates // 2] == trip.anchor[:, None]).any()
    # The reported KL is the symmetric KL of the standardised terrain signatures.
    e = data.terrain
    std = (e - e.mean(0)) / e.std(0)
    mu, var = terrain_signature(std[torch.from_numpy(data.rows(np.arange(len(data))))])
    kl = symmetric_kl(mu, var, mu, var).numpy()
    np.testing.assert_allclose(trip.kl, kl[trip.anchor[:, None], trip.candidates], rtol=1e-4, atol=1e-6)
    # Positives: same vehicle, similar terrain, lowest KL among the anchor's same-vehicle candidates.
    ok = trip.valid
    assert ok.mean() > 0.9
    assert (v[trip.positive] == v[trip.anchor]).all() and (trip.positive != trip.anchor).all()
    kl_pos = kl[trip.anchor, trip.positive]
    assert (kl_pos[ok] <= tau + 1e-9).all()
    np.testing.assert_allclose(kl_pos, np.where(trip.same_vehicle, trip.kl, np.inf).min(axis=1), rtol=1e-4)
    # Negatives differ in vehicle, in terrain (KL above tau) or both, as their kind says.
    kl_neg = kl[trip.anchor, trip.negative]
    other = v[trip.negative] != v[trip.anchor]
    dissimilar = kl_neg > tau
    assert (other | dissimilar).all()
    np.testing.assert_array_equal(trip.negative_kind == 0, other & ~dissimilar)
    np.testing.assert_array_equal(trip.negative_kind == 1, ~other & dissimilar)
    np.testing.assert_array_equal(trip.negative_kind == 2, other & dissimilar)
    assert set(np.unique(trip.negative_kind)) == {0, 1, 2}
    # tau is the median KL between distinct same-vehicle pool windows.
    pool = sampler.pool
    pairs = (v[pool][:, None] == v[pool][None]) & ~np.eye(len(pool), dtype=bool)
    assert tau == pytest.approx(float(np.median(kl[pool][:, pool][pairs])), rel=1e-4)


def test_sampler_refresh_draws_a_new_pool_and_needs_two_vehicles():
    data = synthetic_windows()
    sampler = TripletSampler(data, _cfg(pool_size=100), np.random.default_rng(0))
    first = sampler.pool.copy()
    sampler.refresh()
    assert len(sampler.pool) == 100 and set(first.tolist()) != set(sampler.pool.tolist())
    one_vehicle = data.subset(np.flatnonzero(data.vehicle == 0))
    with pytest.raises(ValueError, match="two vehicles"):
        TripletSampler(one_vehicle, _cfg(), np.random.default_rng(0))


def test_losses():
    za, zp = torch.zeros(2, 2), torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    zn = torch.tensor([[3.0, 0.0], [2.0, 0.0]])
    # max(1 - 3 + 2, 0) = 0 and max(1 - 2 + 2, 0) = 1.
    assert float(triplet_loss(za, zp, zn, margin=2.0)) == pytest.approx(0.5)
    assert float(variance_loss(torch.ones(8, 4), target=1.0)) == pytest.approx(1 - math.sqrt(1e-4))
    spread = torch.tensor([[-2.0], [2.0]]).repeat(1, 3)  # std 2.83 > rho
    assert float(variance_loss(spread, target=1.0)) == 0.0
    cfg = preset("quick").encoder
    z = torch.randn(3, 4, 32)
    total, parts = mobility_loss(z, z + 1, cfg)
    expected = cfg.w_u * parts["l_u"] + cfg.w_c * parts["l_c"] + cfg.w_v * parts["l_var"]
    assert float(total) == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match=r"\(3, B, D\)"):
        mobility_loss(z[:2], z[:2], cfg)


def test_triplet_loss_takes_one_margin_per_triplet():
    za, zp = torch.zeros(2, 2), torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    zn = torch.tensor([[3.0, 0.0], [2.0, 0.0]])
    # Rows: max(1 - 3 + delta_0, 0) and max(1 - 2 + delta_1, 0).
    assert float(triplet_loss(za, zp, zn, torch.tensor([0.0, 2.0]))) == pytest.approx(0.5)
    assert float(triplet_loss(za, zp, zn, torch.tensor([3.0, 2.0]))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"per-triplet margins must be \(2,\)"):
        triplet_loss(za, zp, zn, torch.tensor([1.0, 1.0, 1.0]))


def test_graded_margins_scale_other_vehicle_negatives_by_configuration_distance():
    data = synthetic_windows()
    assert data.config is not None
    fleet = torch.unique(data.config.double(), dim=0)
    assert len(fleet) == 3
    span = config_span(data.config)
    assert span == pytest.approx(max(float((a - b).norm()) for a in fleet for b in fleet))
    trip = TripletSampler(data, _cfg(pool_size=200), np.random.default_rng(0)).sample(256)
    rows = np.flatnonzero(trip.valid)
    margins = triplet_margins(trip, data.config, 2.0, span, rows)
    assert margins.shape == (len(rows),)
    kind = trip.negative_kind[rows]
    assert set(kind.tolist()) == {0, 1, 2}
    distance = (data.config[trip.anchor[rows]] - data.config[trip.negative[rows]]).norm(dim=-1)
    torch.testing.assert_close(margins[kind == 0], 2.0 * distance[kind == 0] / span)
    assert bool((margins[kind != 0] == 2.0).all())  # dissimilar terrain keeps the paper's delta
    assert 0 < float(margins[kind == 0].min()) and float(margins.max()) <= 2.0 + 1e-6
    with pytest.raises(ValueError, match="two distinct vehicle configurations"):
        triplet_margins(trip, data.config, 2.0, 0.0, rows)


@pytest.mark.slow
def test_graded_margins_leave_vehicles_with_one_configuration_together():
    # Vehicles 0 and 1 drive differently but share a configuration; vehicle 2 has its own. The paper's
    # fixed margin pushes all three apart; graded by configuration, 0 and 1 stay nearer each other
    # than to 2 in the unconditional latent.
    data = synthetic_windows()
    assert data.config is not None
    config = data.config.clone()
    config[torch.from_numpy(data.vehicle == 1)] = config[torch.from_numpy(data.vehicle == 0)][0]
    data = replace(data, config=config)
    ratios = {}
    for grading in ("fixed", "config"):
        cfg = _cfg(max_iters=60, margin_grading=grading, patience=100)
        z = encode_windows(train_mobility_encoder(data, cfg, seed=0).model, data, conditional=False).numpy()
        c = [z[data.vehicle == v].mean(axis=0) for v in range(3)]
        ratios[grading] = np.linalg.norm(c[0] - c[1]) / np.linalg.norm(c[0] - c[2])
    assert ratios["config"] < 0.7 * ratios["fixed"], ratios


def test_dataset_refuses_windows_across_episodes_and_splits_by_episode():
    data = synthetic_windows()
    with pytest.raises(ValueError, match="one episode"):
        replace(data, starts=np.concatenate([[33], data.starts[1:]]))
    with pytest.raises(ValueError, match="config must be"):
        replace(data, config=data.config[:-1])
    train, val = data.split(0.34, seed=0)
    assert len(train) + len(val) == len(data)
    assert not set(train.window_episode.tolist()) & set(val.window_episode.tolist())
    assert set(val.group.tolist()) == set(data.group.tolist())  # every vehicle-world group held out
    tokens, terrain, config = val.gather(np.array([0, 1]))
    assert tokens.shape == (2, data.window, 16) and terrain.shape == (2, data.window, 12)
    assert config is not None and config.shape == (2, 3)


def test_dataset_from_logs():
    rng = np.random.default_rng(0)
    logs, terrain = [], []
    for vid, world, cfg in (
        ("a", "1:low", VehicleConfig.parse("1,0.7,1")),
        ("b", "1:low", VehicleConfig.parse("2,0.9,1.8")),
    ):
        n = 30
        x = np.zeros((n, 8))
        x[:, 3:5] = rng.normal(0, 0.1, (n, 2))
        meta = LogMeta(world_id=world, patch_size=4, patch_resolution=0.1, vehicle_config=cfg, vehicle_id=vid)
        episode = np.repeat([0, 1], [20, 10])
        logs.append(
            make_log(
                meta,
                x=x,
                u=rng.uniform(-1, 1, (n, 2)),
                x_next=rng.normal(0, 0.1, (n, 6)),
                pose=np.zeros((n, 6)),
                elev_patch=np.zeros((n, 4, 4)),
                rgb_patch=np.zeros((n, 4, 4, 3), dtype=np.uint8),
                episode=episode,
                t=np.concatenate([np.arange(20), np.arange(10)]) * 0.1,
            )
        )
        terrain.append(torch.randn(n, 5))
    data = WindowDataset.from_logs(logs, terrain, window=8, stride=4)
    assert data.vehicle_names == ("a", "b") and data.world_names == ("1:low",)
    assert len(data) == 2 * (4 + 1)  # starts 0, 4, 8, 12 in the 20-row episode and 20 in the 10-row one
    tokens, _, config = data.gather(np.array([0]))
    np.testing.assert_allclose(
        tokens[0].numpy(), np.concatenate([logs[0].x, logs[0].u, logs[0].x_next], 1)[:8], rtol=1e-6
    )
    assert config is not None
    np.testing.assert_allclose(config[0].numpy(), VehicleConfig.parse("1,0.7,1").normalized(), rtol=1e-6)
    with pytest.raises(ValueError, match="terrain of the log"):
        WindowDataset.from_logs(logs, [terrain[0], terrain[1][:-1]], window=8, stride=4)


def test_training_reduces_the_loss_and_separates_the_groups():
    data = synthetic_windows()
    result = train_mobility_encoder(data, _cfg(max_iters=30), seed=0)
    losses = [h["loss"] for h in result.history]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    scores = [s for _, s in result.evaluations]
    assert [it for it, _ in result.evaluations] == [0, 10, 20, 30]
    assert max(scores) > scores[0] and result.best_iteration == result.evaluations[int(np.argmax(scores))][0]
    # The returned model holds the best weights: re-evaluating reproduces the best separation.
    z = encode_windows(result.model, result.val, conditional=True).numpy()
    assert embedding_separation(z, result.val.group) == pytest.approx(max(scores), abs=1e-5)


def test_training_is_deterministic_for_a_seed_and_stops_early():
    data = synthetic_windows(episodes=2)
    cfg = _cfg(max_iters=6, eval_every=2, batch=16)
    a = train_mobility_encoder(data, cfg, seed=3)
    b = train_mobility_encoder(data, cfg, seed=3)
    c = train_mobility_encoder(data, cfg, seed=4)
    assert a.history == b.history and a.history != c.history
    for k, v in a.model.state_dict().items():
        torch.testing.assert_close(v, b.model.state_dict()[k], rtol=0, atol=0)
    # With zero learning rate nothing improves: patience 1 stops at the first evaluation after 0.
    frozen = train_mobility_encoder(data, cfg.model_copy(update={"lr": 0.0, "patience": 1}), seed=3)
    assert frozen.stopped_early and len(frozen.history) == 2 and frozen.best_iteration == 0
    # Without early stopping every iteration runs and the last weights are returned.
    full_cfg = cfg.model_copy(update={"patience": 1, "early_stopping": False})
    full = train_mobility_encoder(data, full_cfg, seed=3)
    assert not full.stopped_early and len(full.history) == 6 and full.best_iteration == 6
    # Same seed, same steps: the last weights are the early-stopped run's only where its best was the last.
    last, kept = full.model.state_dict(), a.model.state_dict()
    assert all(torch.equal(last[k], kept[k]) for k in last) == (a.best_iteration == 6)
    with pytest.raises(ValueError, match="configuration"):
        train_mobility_encoder(replace(data, config=None), cfg, seed=0)
