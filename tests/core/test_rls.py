import math

import numpy as np
import pytest
import torch

from vertiakd.config import preset
from vertiakd.function_encoder import ridge_coefficients
from vertiakd.rls import RLS

K = 5


def _stream(
    rng: np.random.Generator, n: int, alpha: np.ndarray, noise: float
) -> tuple[np.ndarray, np.ndarray]:
    G = rng.normal(size=(n, 6, K))
    y = G @ alpha + noise * rng.normal(size=(n, 6))
    return G, y


def test_without_forgetting_rls_equals_batch_ridge_least_squares():
    rng = np.random.default_rng(0)
    lam = 1e-3
    G, y = _stream(rng, 200, rng.normal(size=K), noise=0.1)
    # Q = I and alpha_0 = 0 make the recursion the exact Bayesian form of Eqn. 2.
    rls = RLS(np.zeros(K), lam, gamma=1.0, noise=1.0, buffer=10, outlier_chi2=math.inf)
    for g, t in zip(G, y, strict=True):
        rls.observe(g, t)
    assert rls.updates == 20 and rls.buffered == 0
    G_rows = torch.from_numpy(G.reshape(-1, K))
    expected = ridge_coefficients(G_rows, torch.from_numpy(y.reshape(-1)), lam).numpy()
    np.testing.assert_allclose(rls.alpha, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        rls.covariance, np.linalg.inv(G_rows.numpy().T @ G_rows.numpy() + lam * np.eye(K)), atol=1e-12
    )


def test_prior_and_noise_enter_as_ridge_towards_the_prior():
    rng = np.random.default_rng(1)
    lam, sigma2 = 0.5, 0.25
    prior = rng.normal(size=K)
    G, y = _stream(rng, 30, rng.normal(size=K), noise=0.5)
    rls = RLS(prior, lam, gamma=1.0, noise=sigma2, buffer=3, outlier_chi2=math.inf)
    for g, t in zip(G, y, strict=True):
        rls.observe(g, t)
    A, b = G.reshape(-1, K), y.reshape(-1)
    expected = np.linalg.solve(A.T @ A + lam * sigma2 * np.eye(K), A.T @ b + lam * sigma2 * prior)
    np.testing.assert_allclose(rls.alpha, expected, atol=1e-10)


def test_forgetting_tracks_a_coefficient_that_changes_mid_stream():
    rng = np.random.default_rng(2)
    before, after = rng.normal(size=K), rng.normal(size=K)
    G1, y1 = _stream(rng, 300, before, noise=0.05)
    G2, y2 = _stream(rng, 300, after, noise=0.05)
    forgetting = RLS(np.zeros(K), 1e-3, gamma=0.8, noise=0.05**2, buffer=10, outlier_chi2=math.inf)
    memory = RLS(np.zeros(K), 1e-3, gamma=1.0, noise=0.05**2, buffer=10, outlier_chi2=math.inf)
    for g, t in zip(G1, y1, strict=True):
        forgetting.observe(g, t)
        memory.observe(g, t)
    np.testing.assert_allclose(forgetting.alpha, before, atol=0.02)
    for g, t in zip(G2, y2, strict=True):
        forgetting.observe(g, t)
        memory.observe(g, t)
    np.testing.assert_allclose(forgetting.alpha, after, atol=0.02)
    # Old data weigh 0.8^30 ~ 1e-3 after 30 updates; without forgetting the estimate stays between regimes.
    assert np.abs(memory.alpha - after).max() > 10 * np.abs(forgetting.alpha - after).max()


def test_nonfinite_transitions_are_rejected_and_counted():
    rng = np.random.default_rng(3)
    G, y = _stream(rng, 40, rng.normal(size=K), noise=0.1)
    clean = RLS(np.zeros(K), 1e-3, buffer=10)
    dirty = RLS(np.zeros(K), 1e-3, buffer=10)
    bad_G = G[0].copy()
    bad_G[2, 1] = np.nan
    bad_y = y[0].copy()
    bad_y[4] = np.inf
    for i, (g, t) in enumerate(zip(G, y, strict=True)):
        clean.observe(g, t)
        if i == 17:
            assert not dirty.observe(bad_G, y[0]) and not dirty.observe(G[0], bad_y)
        dirty.observe(g, t)
    assert dirty.rejected_nonfinite == 2 and clean.rejected_nonfinite == 0
    assert dirty.updates == clean.updates == 4
    np.testing.assert_array_equal(dirty.alpha, clean.alpha)


def test_outlier_transitions_are_gated_once_the_model_is_confident():
    rng = np.random.default_rng(4)
    alpha = rng.normal(size=K)
    G, y = _stream(rng, 100, alpha, noise=0.05)
    clean = RLS(np.zeros(K), 1e-3, noise=0.05**2, buffer=10)
    dirty = RLS(np.zeros(K), 1e-3, noise=0.05**2, buffer=10)
    for i, (g, t) in enumerate(zip(G, y, strict=True)):
        clean.observe(g, t)
        if i == 60:  # a 3 m jump in dx, e.g. a state-estimate glitch
            dirty.observe(g, t + np.array([3.0, 0, 0, 0, 0, 0]))
        dirty.observe(g, t)
    assert dirty.rejected_outliers == 1 and clean.rejected_outliers == 0
    np.testing.assert_array_equal(dirty.alpha, clean.alpha)


def test_covariance_stays_symmetric_positive_definite_and_bounded_without_excitation():
    rng = np.random.default_rng(5)
    rls = RLS(rng.normal(size=K), 1e-3, gamma=0.9, noise=1e-2, buffer=10, p_max=1e5)
    for i in range(5000):
        g = np.zeros((6, K))
        if i % 2:  # only the first two coefficients are ever excited, and only weakly
            g[:, :2] = 1e-3 * rng.normal(size=(6, 2))
        rls.observe(g, g @ np.ones(K))
        P = rls.covariance
        assert np.array_equal(P, P.T)
        assert np.trace(P) <= 1e5 * (1 + 1e-9)
    assert rls.updates == 500 and rls.capped > 0 and rls.failed_updates == 0
    assert np.linalg.eigvalsh(rls.covariance).min() > 0
    assert np.isfinite(rls.alpha).all()


def test_prediction_covariance_from_config_and_shape_errors():
    cfg = preset("quick")
    rls = RLS.from_config(np.zeros(cfg.function_encoder.n_basis), cfg.rls)
    assert rls.buffer_size == cfg.rls.buffer and rls.gamma == cfg.rls.forgetting
    np.testing.assert_allclose(rls.covariance, np.eye(cfg.function_encoder.n_basis) / cfg.rls.prior_lambda)
    G = np.ones((3, 6, cfg.function_encoder.n_basis))
    cov = rls.prediction_covariance(torch.from_numpy(G))
    np.testing.assert_allclose(cov, G @ rls.covariance @ G.transpose(0, 2, 1))
    with pytest.raises(ValueError, match=r"G_row \(6, 8\)"):
        rls.observe(np.zeros((6, 7)), np.zeros(6))
    with pytest.raises(ValueError, match="gamma"):
        RLS(np.zeros(3), 1e-3, gamma=1.5)
    with pytest.raises(ValueError, match="noise"):
        RLS(np.zeros(3), 1e-3, noise=np.ones(3))
    with pytest.raises(ValueError, match="p_max"):
        RLS(np.zeros(3), 1e-3, p_max=10.0)
