"""A stand-in for ``vertiakd.prior`` with the same interface, used by the server and SDK tests only
while the real engine is absent (``fleet_server_fixtures`` installs it then). Its prior is a simple
deterministic function of the log: the mean next-state increment of each window, compared with a
centroid per descriptor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vertiakd.bundle import Bundle, BundleError
from vertiakd.config import VehicleConfig
from vertiakd.logs import Log

DOCUMENT = "fake_prior"


class PriorInputError(ValueError):
    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


@dataclass(frozen=True)
class DescriptorScore:
    descriptor: int
    swd: float
    weight: float
    retained: bool


@dataclass(frozen=True)
class PriorResult:
    alpha_prior: np.ndarray
    descriptors: list[DescriptorScore]
    conditional: bool
    windows: int
    ood_score: float
    ood_threshold: float
    out_of_distribution: bool
    warnings: list[str]


class PriorEngine:
    def __init__(
        self, version: str, window: int, centroids: np.ndarray, alphas: np.ndarray, threshold: float
    ):
        self.version = version
        self.window = window
        self._centroids = centroids
        self._alphas = alphas
        self._threshold = threshold

    @classmethod
    def from_bundle(cls, bundle: Bundle) -> PriorEngine:
        if not bundle.has(DOCUMENT):
            raise BundleError(f"{DOCUMENT}.json: missing, this bundle cannot serve priors")
        doc = bundle.document(DOCUMENT)
        arrays = bundle.tensors(DOCUMENT)
        return cls(
            bundle.version,
            int(doc["window"]),
            arrays["centroids"].double().numpy(),
            arrays["alphas"].double().numpy(),
            float(doc["ood_threshold"]),
        )

    def prior(self, log: Log, config: VehicleConfig | None = None) -> PriorResult:
        starts = log.window_starts(self.window, self.window)
        if not len(starts):
            raise PriorInputError("log", f"no episode holds one window of {self.window} transitions")
        feats = np.stack([log.x_next[s : s + self.window].astype(np.float64).mean(0) for s in starts])
        if config is not None:
            feats = feats + 0.01 * config.normalized().sum()
        dist = np.linalg.norm(feats.mean(0) - self._centroids, axis=1) + 1e-9
        weights = dist**-2 / (dist**-2).sum()
        order = np.argsort(-weights, kind="stable")
        cum = np.cumsum(weights[order])
        keep = order[: int(np.searchsorted(cum, 0.9, side="right")) + 1]
        w = weights[keep] / weights[keep].sum()
        score = float(dist.min()) / self._threshold
        return PriorResult(
            alpha_prior=w @ self._alphas[keep],
            descriptors=[
                DescriptorScore(int(k), float(dist[k]), float(weights[k]), bool(k in keep)) for k in order
            ],
            conditional=config is not None,
            windows=len(starts),
            ood_score=score,
            ood_threshold=self._threshold,
            out_of_distribution=score > 1.0,
            warnings=[],
        )
