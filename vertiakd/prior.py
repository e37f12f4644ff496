"""The coefficient prior for a new vehicle's log: the serving path of the fleet server.

log -> terrain features (autoencoders) -> windows of L transitions -> mobility embeddings (conditional
when the configuration is given, unconditional when not) -> PCA -> SWD to every descriptor -> weights
(``w_k ~ SWD^-2``) -> retained set (cumulative weight > 0.9) -> ``alpha_prior = sum_k w_k alpha*_k``
over the retained descriptors (weights renormalised over that set, see
:func:`vertiakd.function_encoder.alpha_prior`).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.devices import on_device
from vertiakd.function_encoder import alpha_prior
from vertiakd.library import TrainedModels
from vertiakd.logs import Log
from vertiakd.mobility import MobilityEncoder
from vertiakd.tracing import trace
from vertiakd.windows import WindowDataset, encode_windows


class PriorInputError(ValueError):
    """The log cannot give a prior; ``field`` names the request field at fault."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


@dataclass(frozen=True)
class DescriptorScore:
    descriptor: int
    swd: float
    weight: float
    retained: bool


@dataclass(frozen=True)
class PriorResult:
    alpha_prior: np.ndarray  # (K_b,) float64
    descriptors: list[DescriptorScore]  # every descriptor, ranked by weight (descending)
    conditional: bool  # configuration given -> conditional embeddings
    windows: int  # embedding windows used
    ood_score: float
    ood_threshold: float
    out_of_distribution: bool
    warnings: list[str] = field(default_factory=list)
    embeddings: np.ndarray | None = None  # (windows, d) the mobility embeddings, for plots
    coords: np.ndarray | None = None  # (windows, p) their coordinates in the library's PCA space

    @property
    def retained(self) -> list[int]:
        return [d.descriptor for d in self.descriptors if d.retained]

    def record(self) -> dict[str, Any]:
        """JSON-able: everything but the embeddings and their coordinates."""
        return {
            "conditional": self.conditional,
            "windows": self.windows,
            "retained": self.retained,
            "descriptors": [asdict(d) for d in self.descriptors],
            "alpha_prior": self.alpha_prior.tolist(),
            "ood_score": self.ood_score,
            "out_of_distribution": self.out_of_distribution,
            "warnings": self.warnings,
        }


class _FromTokens(torch.nn.Module):
    """:meth:`MobilityEncoder.forward_tokens` as a module to trace: with a config tensor z^c, without z^u."""

    def __init__(self, encoder: MobilityEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, tokens: torch.Tensor, terrain: torch.Tensor, *config: torch.Tensor) -> torch.Tensor:
        return self.encoder.forward_tokens(tokens, terrain, *config)


class TracedEncoder:
    """The mobility encoder's inference pass through ``torch.jit.trace``, one graph for z^c and one for
    z^u, each traced on first use (thread-safe). The graphs take any batch size and give eager's
    embeddings to the bit (tests); a one-minute log's windows cost about a third less than eager on
    the CPU, where this pass of small ops is bound by per-op overhead. Inputs must already be valid
    (the trace keeps no shape checks): :class:`WindowDataset` batches are."""

    def __init__(self, encoder: MobilityEncoder):
        self.encoder = encoder.eval()
        self._graphs: dict[bool, Any] = {}
        self._lock = threading.Lock()

    def _graph(self, tokens: torch.Tensor, terrain: torch.Tensor, config: torch.Tensor | None) -> Any:
        conditional = config is not None
        with self._lock:
            if conditional not in self._graphs:
                inputs = (tokens, terrain) if config is None else (tokens, terrain, config)
                self._graphs[conditional] = trace(_FromTokens(self.encoder), inputs)
            return self._graphs[conditional]

    def __call__(
        self, tokens: torch.Tensor, terrain: torch.Tensor, config: torch.Tensor | None
    ) -> torch.Tensor:
        """z (B, d) from tokens (B, L, 16), terrain tokens (B, L, d) (:meth:`MobilityEncoder.terrain_tokens`)
        and config (B, 3) or None (z^u)."""
        graph = self._graph(tokens, terrain, config)
        return graph(tokens, terrain) if config is None else graph(tokens, terrain, config)


class PriorEngine:
    """A loaded library that answers prior requests; thread-safe (torch modules are used read-only).

    ``device``: where the terrain autoencoders and the mobility encoder compute (the served path's
    tensor work). Off the CPU the engine holds its own copies of them there; :attr:`models` stays on the
    CPU, and the descriptors' PCA, SWD and weights are computed there, from the embeddings.
    """

    def __init__(self, models: TrainedModels, device: torch.device | str = "cpu"):
        self.models = models
        self.device = torch.device(device)
        self.version = models.version
        self.window = models.preset.encoder.window
        self.stride = models.preset.descriptors.window_stride
        self._lock = threading.Lock()  # guards the descriptors' lazily filled OOD calibration cache
        self._terrain = on_device(models.terrain, self.device)
        self._mobility = on_device(models.encoder, self.device)
        self._encoder = TracedEncoder(self._mobility)

    @classmethod
    def from_bundle(cls, bundle: Bundle, device: torch.device | str = "cpu") -> PriorEngine:
        return cls(TrainedModels.from_bundle(bundle), device)

    def windows(self, logs: Log | Sequence[Log], config: VehicleConfig | None) -> WindowDataset:
        """The embedding windows (stride from the preset) of a log, or of one log per world the vehicle
        drove, with ``config`` (or none) attached."""
        cfg = self.models.preset
        logs = [logs] if isinstance(logs, Log) else list(logs)
        if not logs:
            raise PriorInputError("log", "no log given")
        for log in logs:
            if log.meta.patch_size != cfg.patch.size:
                raise PriorInputError(
                    "log.elev_patch",
                    f"patches are {log.meta.patch_size} px but this library uses {cfg.patch.size} px",
                )
            if abs(log.meta.patch_resolution - cfg.patch.resolution) > 1e-9:
                raise PriorInputError(
                    "log.metadata.patch_resolution",
                    f"{log.meta.patch_resolution:g} m/px but this library uses {cfg.patch.resolution:g} m/px",
                )
        logs = [log.with_vehicle_config(config) for log in logs]
        used = [log.window_rows(self.window, self.stride) for log in logs]
        if not any(rows.any() for rows in used):
            longest = max((s.stop - s.start for log in logs for s in log.episode_slices()), default=0)
            raise PriorInputError(
                "log",
                f"no episode holds one window of {self.window} consecutive transitions "
                f"(longest episode: {longest})",
            )
        vectors = [self._terrain_vectors(log, rows) for log, rows in zip(logs, used, strict=True)]
        return WindowDataset.from_logs(logs, vectors, self.window, self.stride)

    def _terrain_vectors(self, log: Log, used: np.ndarray) -> torch.Tensor:
        """e_t (N, De) of the rows ``used`` marks (:meth:`Log.window_rows`); zeros in the rest, which no
        window reads. Episodes shorter than L and the tails after an episode's last window are skipped:
        the patch encoders are most of a prior's time, and a one-minute log with early episode ends holds
        ~20% such rows."""
        if used.all():
            return self._terrain.embed_raw(log.elev_patch, log.rgb_patch).vector()
        features = self._terrain.embed_raw(log.elev_patch[used], log.rgb_patch[used]).vector()
        vectors = features.new_zeros(len(log), features.shape[1])
        return vectors.index_copy_(0, torch.from_numpy(np.flatnonzero(used)), features)

    def embed(self, logs: Log | Sequence[Log], config: VehicleConfig | None) -> np.ndarray:
        """Mobility embeddings (n_windows, d) of the log(s): z^c with a configuration, z^u without."""
        data = self.windows(logs, config)
        with torch.inference_mode():
            z = encode_windows(self._mobility, data, config is not None, forward=self._encoder)
        return z.numpy()

    def prior(self, logs: Log | Sequence[Log], config: VehicleConfig | None = None) -> PriorResult:
        """alpha_prior for the vehicle that drove ``logs`` (one per world; paper, Secs. III-C and III-D)."""
        warnings = []
        if config is not None and config.out_of_range():
            warnings.append(
                "configuration outside the training ranges (" + "; ".join(config.out_of_range()) + "): "
                "conditional embeddings extrapolate"
            )
        z = self.embed(logs, config)
        conditional = config is not None
        descriptors = self.models.descriptors
        match = descriptors.match(z, conditional)
        with self._lock:
            ood = descriptors.score_ood(match, len(z))
        retained = [int(k) for k in match.retained]
        alpha = alpha_prior(
            torch.from_numpy(match.weights[match.retained]), self.models.alphas[match.retained].double()
        )
        order = np.argsort(-match.weights, kind="stable")
        scores = [
            DescriptorScore(int(k), float(match.swd[k]), float(match.weights[k]), int(k) in retained)
            for k in order
        ]
        if ood.out_of_distribution:
            warnings.append(
                f"embeddings lie farther from every descriptor than the fleet's own data "
                f"(score {ood.score:.2f} > 1): the prior is an extrapolation"
            )
        return PriorResult(
            alpha_prior=alpha.detach().double().numpy(),
            descriptors=scores,
            conditional=conditional,
            windows=len(z),
            ood_score=float(ood.score),
            ood_threshold=float(ood.threshold),
            out_of_distribution=bool(ood.out_of_distribution),
            warnings=warnings,
            embeddings=z,
            coords=match.coords,
        )
