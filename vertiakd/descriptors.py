"""Distribution-aware descriptor identification (paper, Sec. III-C).

Training: PCA of the training fleet's mobility embeddings, then KMeans in the PCA space with K in
``[k_min, k_max]`` chosen by silhouette; each cluster is a *mobility descriptor*. Query: a new vehicle's
window embeddings (conditional when its configuration is given, unconditional when not) are projected
into the same PCA space and compared with every descriptor by the sliced Wasserstein distance (SWD);
``w_k ~ SWD^-2`` normalised, and the top-ranked descriptors whose cumulative weight exceeds
``retain_weight`` are retained.

PCA is fitted on the conditional and unconditional training embeddings together and KMeans on the
conditional ones. A descriptor is a set of training windows, and each window has both embeddings, so a
conditional query is compared with its members' z^c and an unconditional query with their z^u.

SWD: :func:`swd_reference` calls POT; the fast path (:func:`swd_sorted`) uses the same seeded
projections with each descriptor's projected members sorted once, so a query costs one sort of the
query and a quantile matching per descriptor, and equals POT's value to rounding.

Everything is plain arrays (:meth:`Descriptors.to_arrays` / :meth:`Descriptors.from_arrays`); no pickle.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rich.progress import Progress

from vertiakd.config import DescriptorConfig

DESCRIPTORS_FORMAT_VERSION = 1
_SWD_FLOOR = 1e-12  # an SWD of exactly zero (identical sets) gets a finite, dominant weight


def swd_reference(x: np.ndarray, y: np.ndarray, n_projections: int, seed: int) -> float:
    """Sliced Wasserstein distance (p = 2) between point sets x (n, p) and y (m, p) by POT."""
    import ot  # POT loads only where it is used: serving matches with swd_sorted

    return float(ot.sliced_wasserstein_distance(x, y, n_projections=n_projections, seed=seed))


def swd_projections(dim: int, n_projections: int, seed: int) -> np.ndarray:
    """(dim, n_projections) unit directions, the ones POT draws for the same seed."""
    import ot

    return np.asarray(ot.sliced.get_random_projections(dim, n_projections, seed=seed), dtype=np.float64)


def sorted_projections(x: np.ndarray, projections: np.ndarray) -> np.ndarray:
    """Points x (n, p) projected on (p, P) directions and sorted per direction -> (n, P)."""
    return np.sort(np.asarray(x, dtype=np.float64) @ projections, axis=0)


@functools.lru_cache(maxsize=256)
def _quantile_match(n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index pairs and interval lengths matching the quantile functions of n and m equal-weight points
    (the merged cumulative-weight grid of POT's ``wasserstein_1d``); (n + m,) each."""
    cw_x = np.cumsum(np.full(n, 1.0 / n))
    cw_y = np.cumsum(np.full(m, 1.0 / m))
    qs = np.sort(np.concatenate([cw_x, cw_y]))
    ix = np.clip(np.searchsorted(cw_x, qs), 0, n - 1)
    iy = np.clip(np.searchsorted(cw_y, qs), 0, m - 1)
    delta = np.diff(qs, prepend=0.0)
    return ix, iy, delta


def swd_sorted(xs: np.ndarray, ys: np.ndarray) -> float:
    """SWD (p = 2) from sorted projections xs (n, P) and ys (m, P) of two sets on the same P directions:
    ``sqrt(mean_theta W_2^2)``, each 1-D W_2^2 by exact quantile matching of the empirical distributions."""
    if xs.ndim != 2 or ys.ndim != 2 or xs.shape[1] != ys.shape[1] or not len(xs) or not len(ys):
        raise ValueError(f"need non-empty (n, P) and (m, P) projections, got {xs.shape} and {ys.shape}")
    ix, iy, delta = _quantile_match(len(xs), len(ys))
    w2 = delta @ (xs[ix] - ys[iy]) ** 2  # (P,)
    return float(np.sqrt(w2.mean()))


def swd_weights(swd: np.ndarray, power: float = 2.0) -> np.ndarray:
    """Paper, Sec. III-C: relevance weights ``w_k = SWD_k^-2 / sum_j SWD_j^-2`` (K,) from distances (K,).

    ``power`` replaces the paper's 2 only in ``vertiakd study transfer``, which asks whether sharper
    weights would transfer better; the served prior always uses 2."""
    d = np.maximum(np.asarray(swd, dtype=np.float64), _SWD_FLOOR)
    if d.ndim != 1 or not len(d) or not np.isfinite(d).all():
        raise ValueError(f"SWD must be a non-empty finite (K,) array, got {swd}")
    if not (math.isfinite(power) and power > 0):
        raise ValueError(f"the SWD weights' power must be finite and > 0, got {power}")
    w = d**-power
    return w / w.sum()


def retain_top(weights: np.ndarray, threshold: float) -> np.ndarray:
    """Paper, Sec. III-C: descriptors ranked by weight (ties by index), the shortest top-ranked prefix
    whose cumulative weight exceeds ``threshold`` -> its indices (R,), best first. All are kept if rounding
    leaves the total at or below the threshold."""
    order = np.argsort(-np.asarray(weights), kind="stable")
    cum = np.cumsum(np.asarray(weights)[order])
    above = np.flatnonzero(cum > threshold)
    return order[: above[0] + 1] if len(above) else order


@dataclass(frozen=True)
class DescriptorMatch:
    """A new set's distances and weights to every descriptor, and the retained set."""

    conditional: bool  # whether conditional embeddings were compared
    swd: np.ndarray  # (K,)
    weights: np.ndarray  # (K,), sum 1
    retained: np.ndarray  # (R,) descriptor indices, best first
    coords: np.ndarray  # (n, p) the set's PCA coordinates, what the distances were measured on


@dataclass(frozen=True)
class OODScore:
    """Out-of-distribution evidence for a new set (see :meth:`Descriptors.ood`)."""

    nearest: int  # descriptor with the smallest SWD
    nearest_swd: float
    threshold: float  # quantile of the nearest-descriptor SWD of held-out fleet subsets of the same size
    score: float  # nearest_swd / threshold
    out_of_distribution: bool  # score > 1


class Descriptors:
    """PCA, KMeans descriptors and everything needed to match and score new window embeddings.

    Arrays (M training windows, p PCA dimensions, d embedding width, K descriptors, P projections):
    ``pca_mean`` (d,), ``pca_components`` (p, d), ``centroids`` (K, p) (conditional PCA space),
    ``labels`` (M,), ``coords_c`` / ``coords_u`` (M, p) members' conditional / unconditional PCA
    coordinates, ``vehicle`` / ``world`` (M,) indices into the name tuples, ``projections`` (p, P),
    ``silhouette_k`` / ``silhouette`` (the K tried and their scores), and optionally the held-out
    calibration windows ``heldout_c`` / ``heldout_u`` (H, p) with ``heldout_group`` (H,) (each group's
    rows in time order).
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]):
        a = {k: np.asarray(v) for k, v in arrays.items()}
        missing = sorted(set(_REQUIRED) - set(a))
        if missing:
            raise ValueError(f"descriptor arrays miss {missing}")
        m, p = a["coords_c"].shape
        k = a["centroids"].shape[0]
        checks = {
            "pca_components": a["pca_components"].ndim == 2 and a["pca_components"].shape[0] == p,
            "pca_mean": a["pca_mean"].shape == a["pca_components"].shape[1:],
            "centroids": a["centroids"].shape == (k, p),
            "coords_u": a["coords_u"].shape == (m, p),
            "labels": a["labels"].shape == (m,) and set(np.unique(a["labels"]).tolist()) == set(range(k)),
            "vehicle": a["vehicle"].shape == (m,),
            "world": a["world"].shape == (m,),
            "projections": a["projections"].ndim == 2 and a["projections"].shape[0] == p,
        }
        if "heldout_group" in a:
            h = a["heldout_group"].shape[0]
            checks["heldout_c"] = a["heldout_c"].shape == (h, p) and h > 0
            checks["heldout_u"] = a["heldout_u"].shape == (h, p)
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"descriptor arrays have inconsistent shapes: {bad}")
        if meta.get("format_version") != DESCRIPTORS_FORMAT_VERSION:
            raise ValueError(f"descriptor format_version {meta.get('format_version')!r} is not supported")
        self.arrays = a
        self.meta = dict(meta)
        self.vehicle_names: tuple[str, ...] = tuple(meta.get("vehicle_names", ()))
        self.world_names: tuple[str, ...] = tuple(meta.get("world_names", ()))
        self.retain_weight = float(meta["retain_weight"])
        proj = a["projections"].astype(np.float64)
        self._sorted = {
            mode: [sorted_projections(a[f"coords_{mode}"][a["labels"] == j], proj) for j in range(k)]
            for mode in ("c", "u")
        }
        self._ood_cache: dict[tuple[int, bool], np.ndarray] = {}

    # --- construction and storage ------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        z_c: np.ndarray,
        z_u: np.ndarray,
        vehicle: np.ndarray,
        world: np.ndarray,
        cfg: DescriptorConfig,
        *,
        seed: int,
        vehicle_names: Sequence[str] = (),
        world_names: Sequence[str] = (),
        heldout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        progress: Progress | None = None,
    ) -> Descriptors:
        """Fit PCA and the descriptors on training embeddings.

        Args:
            z_c, z_u: (M, d) conditional and unconditional embeddings of the same training windows.
            vehicle, world: (M,) indices of each window's vehicle and world (into the name tuples).
            heldout: optional ``(z_c, z_u, group)`` of held-out windows, (H, d), (H, d), (H,), each
                group's windows (e.g. an episode) in time order; they calibrate :meth:`ood`.
            progress: optional rich progress display; one task advances per K tried.
        """
        # scikit-learn loads only where descriptors are fitted: serving and the client never fit.
        from sklearn.cluster import KMeans
        from sklearn.decomposition import PCA
        from sklearn.metrics import silhouette_score

        z_c, z_u = np.asarray(z_c, dtype=np.float64), np.asarray(z_u, dtype=np.float64)
        if z_c.ndim != 2 or z_c.shape != z_u.shape:
            raise ValueError(f"z_c and z_u must both be (M, d), got {z_c.shape} and {z_u.shape}")
        m = len(z_c)
        if np.shape(vehicle) != (m,) or np.shape(world) != (m,):
            raise ValueError(
                f"vehicle and world must be (M={m},), got {np.shape(vehicle)} and {np.shape(world)}"
            )
        ks = list(range(cfg.k_min, min(cfg.k_max, m - 1) + 1))
        if not ks:
            raise ValueError(f"{m} embeddings are too few for K in [{cfg.k_min}, {cfg.k_max}]")
        pca = PCA(n_components=min(cfg.pca_dims, z_c.shape[1], 2 * m), svd_solver="full")
        pca.fit(np.concatenate([z_c, z_u]))
        coords_c, coords_u = pca.transform(z_c), pca.transform(z_u)
        task = progress.add_task("descriptors (KMeans)", total=len(ks)) if progress is not None else None
        scores, fits = [], []
        for k in ks:
            km = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(coords_c)
            scores.append(
                float(
                    silhouette_score(
                        coords_c, km.labels_, sample_size=min(cfg.silhouette_sample, m), random_state=seed
                    )
                )
            )
            fits.append(km)
            if progress is not None and task is not None:
                progress.update(task, advance=1, description=f"descriptors K={k} silhouette {scores[-1]:.3f}")
        chosen = int(np.argmax(scores))  # first maximum: the smallest K among ties
        if len(ks) > 1 and chosen == len(ks) - 1 and ks[-1] == cfg.k_max:
            warnings.warn(
                f"the silhouette is highest at K={cfg.k_max}, the top of the range searched "
                f"[{cfg.k_min}, {cfg.k_max}], and may rise beyond it: widen descriptors.k_max",
                stacklevel=2,
            )
        best = fits[chosen]
        arrays = {
            "pca_mean": pca.mean_,
            "pca_components": pca.components_,
            "pca_explained_variance_ratio": pca.explained_variance_ratio_,
            "centroids": best.cluster_centers_,
            "labels": best.labels_.astype(np.int64),
            "coords_c": coords_c,
            "coords_u": coords_u,
            "vehicle": np.asarray(vehicle, dtype=np.int64),
            "world": np.asarray(world, dtype=np.int64),
            "projections": swd_projections(coords_c.shape[1], cfg.swd_projections, seed),
            "silhouette_k": np.asarray(ks, dtype=np.int64),
            "silhouette": np.asarray(scores),
        }
        if heldout is not None:
            hc, hu, hg = (np.asarray(x) for x in heldout)
            if hc.ndim != 2 or hc.shape != hu.shape or hc.shape[1] != z_c.shape[1] or hg.shape != (len(hc),):
                raise ValueError(
                    f"heldout must be (H, {z_c.shape[1]}), (H, {z_c.shape[1]}), (H,); "
                    f"got {hc.shape}, {hu.shape}, {hg.shape}"
                )
            arrays |= {
                "heldout_c": pca.transform(hc),
                "heldout_u": pca.transform(hu),
                "heldout_group": hg.astype(np.int64),
            }
        meta = {
            "format_version": DESCRIPTORS_FORMAT_VERSION,
            "vehicle_names": list(vehicle_names),
            "world_names": list(world_names),
            "retain_weight": cfg.retain_weight,
            "ood_quantile": cfg.ood_quantile,
            "ood_repeats": cfg.ood_repeats,
            "seed": seed,
        }
        return cls(arrays, meta)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """(arrays for safetensors, JSON-able metadata); :meth:`from_arrays` restores the same object."""
        return dict(self.arrays), dict(self.meta)

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Descriptors:
        return cls(arrays, meta)

    # --- queries -----------------------------------------------------------------------------------

    @property
    def k(self) -> int:
        return int(self.arrays["centroids"].shape[0])

    @property
    def sizes(self) -> np.ndarray:
        """(K,) training windows per descriptor."""
        return np.bincount(self.arrays["labels"], minlength=self.k)

    def composition(self) -> list[dict[str, Any]]:
        """Per descriptor: size and window counts by vehicle and by world (names where known)."""
        out = []
        for j in range(self.k):
            member = self.arrays["labels"] == j
            out.append(
                {
                    "descriptor": j,
                    "size": int(member.sum()),
                    "vehicles": self._counts(self.arrays["vehicle"][member], self.vehicle_names),
                    "worlds": self._counts(self.arrays["world"][member], self.world_names),
                }
            )
        return out

    @staticmethod
    def _counts(index: np.ndarray, names: tuple[str, ...]) -> dict[str, int]:
        values, counts = np.unique(index, return_counts=True)
        return {(names[v] if v < len(names) else str(v)): int(c) for v, c in zip(values, counts, strict=True)}

    def project(self, z: np.ndarray) -> np.ndarray:
        """Embeddings (n, d) -> PCA coordinates (n, p)."""
        z = np.asarray(z, dtype=np.float64)
        d = self.arrays["pca_mean"].shape[0]
        if z.ndim != 2 or z.shape[1] != d or not len(z):
            raise ValueError(f"embeddings must be a non-empty (n, {d}) array, got {z.shape}")
        if not np.isfinite(z).all():
            raise ValueError("embeddings contain NaN or Inf")
        return (z - self.arrays["pca_mean"]) @ self.arrays["pca_components"].T

    def plane(self, coords: np.ndarray, max_points: int | None = None) -> np.ndarray:
        """The first two of PCA coordinates (n, p) -> (m, 2), what a scatter plot of the latent space
        shows (a second coordinate of 0 when p is 1); with ``max_points``, at most that many rows, evenly
        spaced over the n in order."""
        coords = np.asarray(coords, dtype=np.float64)
        if coords.ndim != 2 or coords.shape[1] != self.arrays["pca_components"].shape[0]:
            raise ValueError(
                f"coordinates must be (n, {self.arrays['pca_components'].shape[0]}), got {coords.shape}"
            )
        if max_points is not None and len(coords) > max_points:
            coords = coords[np.unique(np.linspace(0, len(coords) - 1, max_points).round().astype(np.int64))]
        flat = np.zeros((len(coords), 2))
        flat[:, : min(2, coords.shape[1])] = coords[:, :2]
        return flat

    def swd_to_descriptors(self, coords: np.ndarray, conditional: bool) -> np.ndarray:
        """Fast SWD (K,) from PCA coordinates (n, p) to every descriptor's members."""
        xs = sorted_projections(coords, self.arrays["projections"])
        return np.array([swd_sorted(xs, ys) for ys in self._sorted["c" if conditional else "u"]])

    def match(self, z: np.ndarray, conditional: bool) -> DescriptorMatch:
        """Paper, Sec. III-C for a new set: embeddings z (n, d) (z^c if ``conditional`` else z^u) ->
        SWD to each descriptor, weights, and the retained set."""
        coords = self.project(z)
        swd = self.swd_to_descriptors(coords, conditional)
        weights = swd_weights(swd)
        return DescriptorMatch(conditional, swd, weights, retain_top(weights, self.retain_weight), coords)

    def ood_reference(self, n: int, conditional: bool) -> np.ndarray:
        """(R,) nearest-descriptor SWDs of ``ood_repeats`` held-out fleet subsets of ``n`` windows (a run
        of consecutive windows of one randomly chosen group, shorter when the group is), seeded; cached."""
        key = (n, conditional)
        if key not in self._ood_cache:
            if "heldout_group" not in self.arrays:
                raise ValueError(
                    "these descriptors were fitted without held-out windows; OOD is not calibrated"
                )
            rng = np.random.default_rng(int(self.meta["seed"]))
            coords = self.arrays["heldout_c" if conditional else "heldout_u"]
            group = self.arrays["heldout_group"]
            groups = np.unique(group)
            ref = []
            for _ in range(int(self.meta["ood_repeats"])):
                rows = np.flatnonzero(group == rng.choice(groups))
                size = min(n, len(rows))
                start = int(rng.integers(len(rows) - size + 1))
                ref.append(self.swd_to_descriptors(coords[rows[start : start + size]], conditional).min())
            self._ood_cache[key] = np.asarray(ref)
        return self._ood_cache[key]

    def ood(self, z: np.ndarray, conditional: bool) -> OODScore:
        """Out-of-distribution score of a new set z (n, d): its SWD to the nearest descriptor divided by
        the ``ood_quantile`` quantile of the same quantity for held-out training-fleet subsets of the same
        size (:meth:`ood_reference`); above 1, the set lies further from every descriptor than
        that fraction of the fleet's own held-out data does."""
        return self.score_ood(self.match(z, conditional), len(z))

    def score_ood(self, match: DescriptorMatch, n: int) -> OODScore:
        """:meth:`ood` of a set of ``n`` windows already matched: its SWDs are reused, not recomputed."""
        swd = match.swd
        nearest = int(np.argmin(swd))
        threshold = float(
            np.quantile(self.ood_reference(n, match.conditional), float(self.meta["ood_quantile"]))
        )
        score = float(swd[nearest]) / max(threshold, _SWD_FLOOR)
        return OODScore(nearest, float(swd[nearest]), threshold, score, score > 1.0)


_REQUIRED = (
    "pca_mean",
    "pca_components",
    "centroids",
    "labels",
    "coords_c",
    "coords_u",
    "vehicle",
    "world",
    "projections",
)
