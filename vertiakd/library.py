"""The fleet library as live objects: what a bundle holds, loaded for serving, the client and evaluation.

:class:`TrainedModels` writes a bundle (:meth:`TrainedModels.write`, at the end of
:func:`vertiakd.pipeline.train`) and loads one (:meth:`TrainedModels.from_bundle`); the fleet server's
prior, the vehicle client's MPPI model and the evaluations all start from it. Nothing here trains.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder
from vertiakd.bundle import DESCRIPTOR_DOCUMENT, Bundle, BundleManifest, BundleWriter
from vertiakd.config import Preset
from vertiakd.descriptors import Descriptors
from vertiakd.function_encoder import TerrainConditionedBasis
from vertiakd.mobility import MobilityEncoder


@dataclass
class TrainedModels:
    """Everything a bundle holds, as live objects."""

    preset: Preset
    terrain: TerrainEncoder
    autoencoders: tuple[ConvAutoencoder, ConvAutoencoder]
    encoder: MobilityEncoder
    descriptors: Descriptors
    basis: TerrainConditionedBasis
    alphas: torch.Tensor  # (K, K_b) float64, alpha*_k of every descriptor
    fleet_alpha: torch.Tensor  # (K_b,) float64, size-weighted mean of the alphas (fallback prior)
    version: str = ""

    def write(
        self, directory: str | os.PathLike[str], provenance: dict[str, Any], metrics: dict[str, Any]
    ) -> BundleManifest:
        w = BundleWriter()
        elev_ae, rgb_ae = self.autoencoders
        w.add_tensors("autoencoder_elevation", elev_ae.state_dict())
        w.add_tensors("autoencoder_rgb", rgb_ae.state_dict())
        w.add_tensors("mobility_encoder", self.encoder.state_dict())
        w.add_tensors("function_encoder", self.basis.state_dict())
        arrays, meta = self.descriptors.to_arrays()
        w.add_tensors("descriptor_arrays", arrays)
        w.add_tensors("coefficients", {"alphas": self.alphas, "fleet_alpha": self.fleet_alpha})
        w.add_document(
            "model",
            {
                "preset": self.preset.model_dump(mode="json"),
                "terrain_dim": self.terrain.vector_dim,
                "basis": self.basis.spec,
                "descriptor_meta": meta,
            },
        )
        w.add_document(DESCRIPTOR_DOCUMENT, descriptor_table(self.descriptors, self.alphas))
        manifest = w.write(
            directory,
            preset=self.preset.name,
            config_digest=self.preset.digest,
            provenance=provenance,
            metrics=metrics,
        )
        self.version = manifest.version
        return manifest

    @classmethod
    def from_bundle(cls, bundle: Bundle) -> TrainedModels:
        doc = bundle.document("model")
        # Bundles written before the history setting existed hold a basis of the paper's state.
        fe_doc = {"history": 0, **doc["preset"]["function_encoder"]}
        preset_doc = {**doc["preset"], "function_encoder": fe_doc}
        cfg = Preset.model_validate(preset_doc)
        elev_ae = ConvAutoencoder("elevation", cfg.patch.size, cfg.autoencoder)
        rgb_ae = ConvAutoencoder("rgb", cfg.patch.size, cfg.autoencoder)
        elev_ae.load_state_dict(bundle.tensors("autoencoder_elevation"))
        rgb_ae.load_state_dict(bundle.tensors("autoencoder_rgb"))
        encoder = MobilityEncoder(cfg.encoder, int(doc["terrain_dim"]))
        encoder.load_state_dict(bundle.tensors("mobility_encoder"))
        spec = dict(doc["basis"])
        basis = TerrainConditionedBasis(tuple(spec.pop("feature_shape")), **spec)
        basis.load_state_dict(bundle.tensors("function_encoder"))
        arrays = {k: v.numpy() for k, v in bundle.tensors("descriptor_arrays").items()}
        coefficients = bundle.tensors("coefficients")
        models = cls(
            preset=cfg,
            terrain=TerrainEncoder(elev_ae, rgb_ae, cfg.patch.elevation_scale),
            autoencoders=(elev_ae, rgb_ae),
            encoder=encoder,
            descriptors=Descriptors.from_arrays(arrays, doc["descriptor_meta"]),
            basis=basis,
            alphas=coefficients["alphas"],
            fleet_alpha=coefficients["fleet_alpha"],
            version=bundle.version,
        )
        # The terrain wrapper too: embed_raw would otherwise switch its encoders to eval and back to
        # train on every call, and concurrent served priors would flip each other's modules.
        for module in (models.terrain, elev_ae, rgb_ae, encoder, basis):
            module.eval()
        return models


def descriptor_table(descriptors: Descriptors, alphas: torch.Tensor) -> dict[str, Any]:
    """The registry's descriptor document: sizes, PCA centroids, member vehicles and worlds, alpha*_k."""
    centroids = descriptors.arrays["centroids"]
    clusters = []
    for entry in descriptors.composition():
        k = entry["descriptor"]
        clusters.append(
            {**entry, "centroid": [float(v) for v in centroids[k]], "alpha": [float(v) for v in alphas[k]]}
        )
    return {
        "k": descriptors.k,
        "pca_dims": int(centroids.shape[1]),
        "silhouette": {
            str(int(k)): float(s)
            for k, s in zip(descriptors.arrays["silhouette_k"], descriptors.arrays["silhouette"], strict=True)
        },
        "clusters": clusters,
    }
