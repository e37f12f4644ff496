import json
import time

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from vertiakd.config import preset
from vertiakd.descriptors import (
    Descriptors,
    retain_top,
    sorted_projections,
    swd_projections,
    swd_reference,
    swd_sorted,
    swd_weights,
)

pytestmark = pytest.mark.usefixtures("torch_single_thread")

D = 32  # embedding width


def _blobs(k: int = 4, per: int = 150, seed: int = 0):
    """k well-separated blobs in R^32 as (z_c, z_u, label); z_u is z_c shifted by a blob-specific offset."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 6, (k, D))
    label = np.repeat(np.arange(k), per)
    z_c = centres[label] + rng.normal(0, 0.5, (k * per, D))
    z_u = z_c + rng.normal(0, 1.0, (k, D))[label]
    return z_c, z_u, label, centres


def _fit(seed: int = 0, heldout: bool = True):
    z_c, z_u, label, centres = _blobs(seed=seed)
    cfg = preset("quick").descriptors
    held = None
    if heldout:
        hz_c, hz_u, hlabel, _ = _blobs(per=60, seed=seed)
        hz_c = centres[hlabel] + np.random.default_rng(9).normal(0, 0.5, hz_c.shape)
        hz_u = hz_c + (z_u - z_c)[np.searchsorted(label, hlabel)]
        held = (hz_c, hz_u, hlabel)
    desc = Descriptors.fit(
        z_c, z_u, vehicle=label % 2, world=label // 2, cfg=cfg, seed=0,
        vehicle_names=("a", "b"), world_names=("w0", "w1"), heldout=held,
    )  # fmt: skip
    return desc, z_c, z_u, label, centres


def test_swd_weights_are_normalised_inverse_squares():
    w = swd_weights(np.array([1.0, 2.0, 4.0]))
    np.testing.assert_allclose(w, np.array([1, 1 / 4, 1 / 16]) / (1 + 1 / 4 + 1 / 16))
    assert w.sum() == pytest.approx(1.0)
    zero = swd_weights(np.array([0.0, 1.0]))  # an identical set dominates without dividing by zero
    assert zero[0] == pytest.approx(1.0) and np.isfinite(zero).all()
    with pytest.raises(ValueError, match="finite"):
        swd_weights(np.array([1.0, np.nan]))
    np.testing.assert_allclose(swd_weights(np.array([1.0, 2.0]), power=4.0), np.array([16, 1]) / 17)
    with pytest.raises(ValueError, match="power"):
        swd_weights(np.array([1.0, 2.0]), power=0.0)


def test_retention_keeps_the_shortest_prefix_whose_cumulative_weight_exceeds_the_threshold():
    np.testing.assert_array_equal(retain_top(np.array([0.05, 0.5, 0.15, 0.3]), 0.9), [1, 3, 2])  # 0.95 > 0.9
    np.testing.assert_array_equal(retain_top(np.array([0.95, 0.05]), 0.9), [0])
    # Reaching exactly 0.9 does not exceed it: one more descriptor is kept.
    np.testing.assert_array_equal(retain_top(np.array([0.5, 0.4, 0.1]), 0.9), [0, 1, 2])


def test_fast_swd_equals_pot_with_the_same_projections():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, (600, 8)), rng.normal(0.5, 2, (5000, 8))
    for seed in (0, 1):
        proj = swd_projections(8, 64, seed)
        fast = swd_sorted(sorted_projections(x, proj), sorted_projections(y, proj))
        assert fast == pytest.approx(swd_reference(x, y, 64, seed), rel=1e-9)
    # Unequal small sets exercise the merged quantile grid.
    a, b = rng.normal(0, 1, (7, 3)), rng.normal(1, 1, (11, 3))
    proj = swd_projections(3, 16, 5)
    assert swd_sorted(sorted_projections(a, proj), sorted_projections(b, proj)) == pytest.approx(
        swd_reference(a, b, 16, 5), rel=1e-9
    )
    assert swd_sorted(sorted_projections(a, proj), sorted_projections(a, proj)) == 0.0


def test_kmeans_picks_the_number_of_well_separated_blobs():
    desc, _, _, label, _ = _fit()
    assert desc.k == 4
    assert adjusted_rand_score(label, desc.arrays["labels"]) == pytest.approx(1.0)
    sil = dict(zip(desc.arrays["silhouette_k"].tolist(), desc.arrays["silhouette"].tolist(), strict=True))
    assert set(sil) == set(range(2, preset("quick").descriptors.k_max + 1)) and max(sil, key=sil.get) == 4
    assert desc.sizes.tolist() == [150] * 4
    comp = desc.composition()
    assert sum(sum(c["vehicles"].values()) for c in comp) == 600
    assert all(len(c["vehicles"]) == 1 and len(c["worlds"]) == 1 for c in comp)


def test_a_silhouette_still_rising_at_the_top_of_the_range_is_named():
    z_c, z_u, label, _ = _blobs(k=5)
    narrow = preset("quick").descriptors.model_copy(update={"k_max": 3})
    with pytest.warns(UserWarning, match=r"highest at K=3, the top of the range searched \[2, 3\]"):
        desc = Descriptors.fit(z_c, z_u, label % 2, label // 2, narrow, seed=0)
    assert desc.k == 3


def test_match_weights_the_nearest_descriptor_in_either_mode():
    desc, z_c, z_u, label, centres = _fit()
    rng = np.random.default_rng(1)
    query = centres[2] + rng.normal(0, 0.5, (40, D))
    cluster = int(np.bincount(desc.arrays["labels"][label == 2]).argmax())
    match = desc.match(query, conditional=True)
    assert match.swd.shape == match.weights.shape == (4,)
    assert match.weights.sum() == pytest.approx(1.0)
    assert match.retained[0] == cluster and match.weights[cluster] > 0.9
    # The unconditional query is compared with the members' unconditional embeddings.
    query_u = query + (z_u - z_c)[label == 2][0]
    match_u = desc.match(query_u, conditional=False)
    assert match_u.retained[0] == cluster and not match_u.conditional
    assert desc.match(query_u, conditional=True).swd[cluster] > match_u.swd[cluster]
    # The fast path equals POT on the stored PCA coordinates.
    coords = desc.project(query)
    members = desc.arrays["coords_c"][desc.arrays["labels"] == cluster]
    ref = swd_reference(coords, members, preset("quick").descriptors.swd_projections, 0)
    assert match.swd[cluster] == pytest.approx(ref, rel=1e-9)
    with pytest.raises(ValueError, match=r"\(n, 32\)"):
        desc.match(query[:, :8], conditional=True)


def test_round_trip_through_plain_arrays_and_json():
    desc, *_ = _fit()
    arrays, meta = desc.to_arrays()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in arrays.values())
    again = Descriptors.from_arrays({k: v.copy() for k, v in arrays.items()}, json.loads(json.dumps(meta)))
    query = np.random.default_rng(3).normal(0, 3, (25, D))
    a, b = desc.match(query, True), again.match(query, True)
    np.testing.assert_array_equal(a.swd, b.swd)
    np.testing.assert_array_equal(a.retained, b.retained)
    assert again.vehicle_names == ("a", "b")
    broken = dict(arrays)
    broken["centroids"] = arrays["centroids"][:, :3]
    with pytest.raises(ValueError, match="centroids"):
        Descriptors.from_arrays(broken, meta)
    with pytest.raises(ValueError, match="format_version"):
        Descriptors.from_arrays(arrays, {**meta, "format_version": 99})


@pytest.mark.slow
def test_ood_score_separates_fleet_like_sets_from_far_ones():
    desc, _, _, _, centres = _fit()
    rng = np.random.default_rng(4)
    inside = desc.ood(centres[1] + rng.normal(0, 0.5, (30, D)), conditional=True)
    far = desc.ood(centres[1] + 8.0 + rng.normal(0, 0.5, (30, D)), conditional=True)
    assert not inside.out_of_distribution and inside.score < 1.0
    assert far.out_of_distribution and far.score > 3.0
    assert inside.threshold == far.threshold  # calibrated once per set size and mode
    query = centres[1] + rng.normal(0, 0.5, (30, D))
    assert desc.score_ood(desc.match(query, True), len(query)) == desc.ood(query, conditional=True)
    assert desc.ood_reference(30, True).shape == (preset("quick").descriptors.ood_repeats,)
    no_heldout, *_ = _fit(heldout=False)
    with pytest.raises(ValueError, match="held-out"):
        no_heldout.ood(centres[1][None], conditional=True)


@pytest.mark.slow
def test_fast_path_answers_a_prior_request_quickly():
    # 600 query windows against descriptors holding 5000 windows in 8 PCA dimensions.
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.normal(c, 1.0, (1250, D)) for c in rng.normal(0, 5, (4, D))])
    desc = Descriptors.fit(
        z, z, np.zeros(5000, int), np.zeros(5000, int), preset("quick").descriptors, seed=0
    )
    query = rng.normal(0, 5, (600, D))
    desc.match(query, True)
    start = time.perf_counter()
    for _ in range(5):
        desc.match(query, True)
    per_call = (time.perf_counter() - start) / 5
    assert per_call < 0.1  # ~10 ms on an idle core; a loose bound for a shared machine
