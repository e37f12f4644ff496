import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from tests.tiny import TINY_VEHICLES, tiny_preset
from vertiakd.bundle import Bundle
from vertiakd.config import with_overrides
from vertiakd.dataset import Dataset
from vertiakd.fe_training import refine_coefficients
from vertiakd.function_encoder import with_history
from vertiakd.library import TrainedModels
from vertiakd.patches import GridMap
from vertiakd.pipeline import train
from vertiakd.prior import PriorEngine, TracedEncoder
from vertiakd.training_data import MapTerrain, Rows, chunk_starts, log_features, refine_on_windows
from vertiakd.windows import WindowDataset, encode_windows

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow


def test_chunks_tile_each_window():
    assert chunk_starts(np.array([0, 100]), 64, 16).tolist() == [0, 16, 32, 48, 100, 116, 132, 148]


def test_bundle_round_trip_gives_identical_predictions(tiny_library):
    data, bundle_dir = tiny_library
    bundle = Bundle.open(bundle_dir)
    a = TrainedModels.from_bundle(bundle)
    b = TrainedModels.from_bundle(Bundle.open(bundle_dir))
    assert a.version == bundle.version
    ds = Dataset.load(data)
    log = ds.logs[0]
    fa = a.terrain.embed_raw(log.elev_patch[:50], log.rgb_patch[:50])
    fb = b.terrain.embed_raw(log.elev_patch[:50], log.rgb_patch[:50])
    assert torch.equal(fa.elev, fb.elev)
    # Loaded for inference: no module is left in training mode, before or after an embedding.
    for module in (a.terrain, a.encoder, a.basis):
        assert not any(m.training for m in module.modules())
    x = with_history(torch.from_numpy(log.x), torch.from_numpy(log.episode), a.basis.history)[:50]
    u = torch.from_numpy(log.u[:50])
    with torch.no_grad():
        assert torch.equal(a.basis(x, u, fa.elev, fa.sem), b.basis(x, u, fb.elev, fb.sem))
    assert a.alphas.shape == (a.descriptors.k, a.preset.function_encoder.n_basis)
    assert torch.isfinite(a.alphas).all()
    meta = bundle.manifest
    assert meta.preset == "quick" and meta.config_digest == tiny_preset().digest
    assert set(meta.provenance["vehicles"]) == {v for v, _ in TINY_VEHICLES}
    assert set(meta.metrics["stage_seconds"]) >= {
        "autoencoders",
        "encoder",
        "descriptors",
        "function_encoder",
        "coefficients",
    }
    refinement = meta.metrics["coefficients"]
    assert sorted(refinement) == [str(k) for k in range(a.descriptors.k)]
    for rec in refinement.values():
        assert 1 <= rec["windows"] <= 8 and rec["pose_mse_refined"] <= rec["pose_mse_eqn2"]
        assert rec["segments"] == rec["windows"] * (64 // a.preset.coefficients.refine_horizon)
    table = bundle.document("descriptors")
    assert table["k"] == a.descriptors.k and sum(c["size"] for c in table["clusters"]) == int(
        a.descriptors.sizes.sum()
    )


def test_map_terrain_encodes_every_world_in_one_call_and_keeps_rows_in_place(tiny_library):
    data, bundle_dir = tiny_library
    models = TrainedModels.from_bundle(Bundle.open(bundle_dir))
    ds = Dataset.load(data)
    patch = models.preset.patch
    (name, grid), log = next(iter(ds.maps.items())), ds.logs[0]
    # A second world: the same map mirrored, so the same poses see other terrain.
    elevation = grid.data[0].numpy()[::-1].copy()
    rgb = grid.data[1:4].permute(1, 2, 0).numpy()[::-1].round().astype(np.uint8)
    maps = {name: grid, "mirrored": GridMap.from_arrays(elevation, rgb, grid.origin, grid.resolution)}
    terrain = MapTerrain(models.terrain, maps, patch.size, patch.resolution)
    poses = torch.from_numpy(log.pose[:10]).float()
    ids = [name, "mirrored"] * 5  # interleaved rows
    elev, sem = terrain(ids, poses)
    for world in maps:
        rows = [i for i, w in enumerate(ids) if w == world]
        alone_elev, alone_sem = terrain([world] * len(rows), poses[rows])
        torch.testing.assert_close(elev[rows], alone_elev, rtol=0, atol=1e-5)
        torch.testing.assert_close(sem[rows], alone_sem, rtol=0, atol=1e-5)
    other_elev, _ = terrain(["mirrored"] * 10, poses)
    assert not torch.allclose(elev[0], other_elev[0], atol=1e-3)  # the worlds differ under the same pose
    with pytest.raises(KeyError, match="no terrain map"):
        terrain(["nowhere"], poses[:1])


def test_refinement_rolls_out_segments_of_its_horizon_cut_from_the_windows(tiny_library):
    data, bundle_dir = tiny_library
    models = TrainedModels.from_bundle(Bundle.open(bundle_dir))
    ds = Dataset.load(data)
    rows = Rows.build(ds.logs, log_features(models.terrain, ds.logs), models.basis.history)
    patch = models.preset.patch
    terrain = MapTerrain(models.terrain, ds.maps, patch.size, patch.resolution)
    first_rows = np.cumsum([0] + [len(log) for log in ds.logs[:-1]])
    starts = first_rows[[len(log) >= 64 for log in ds.logs]][:3]
    cfg = models.preset.coefficients.model_copy(update={"refine_horizon": 16, "refine_steps": 2})

    def refine(horizon: int):
        settings = cfg.model_copy(update={"refine_horizon": horizon})
        rng = np.random.default_rng(0)
        return refine_on_windows(models.basis, models.alphas[0], rows, starts, 64, terrain, settings, rng)

    alpha, meta = refine(16)
    assert meta["windows"] == len(starts) and meta["segments"] == 4 * len(starts)
    expected, losses = refine_coefficients(
        models.basis,
        models.alphas[0],
        rows.segments(chunk_starts(starts, 64, 16), 16),
        terrain,
        cfg.refine_steps,
        cfg.refine_lr,
        cfg.refine_terrain_every,
    )
    assert torch.equal(alpha, expected) and meta["pose_mse_eqn2"] == losses[0]
    assert not torch.equal(refine(64)[0], alpha)
    with pytest.raises(ValueError, match="refine_horizon"):
        refine(65)


def test_rerun_reuses_every_stage_and_reproduces_the_bundle(tiny_library, tmp_path):
    data, bundle_dir = tiny_library
    train_dir = bundle_dir.parent
    again = train(data, train_dir, tiny_preset())
    assert again.reused == ["autoencoders", "encoder", "descriptors", "function_encoder", "coefficients"]
    assert again.manifest.version == Bundle.open(bundle_dir).version


def test_coefficient_settings_rerun_only_the_library_and_no_refinement_is_eqn2(tiny_library, tmp_path):
    data, bundle_dir = tiny_library
    shutil.copytree(bundle_dir.parent / "stages", tmp_path / "stages")
    cfg = tiny_preset()
    cfg = cfg.model_copy(update={"coefficients": cfg.coefficients.model_copy(update={"refine_steps": 0})})
    report = train(data, tmp_path, cfg)
    assert report.reused == ["autoencoders", "encoder", "descriptors", "function_encoder"]
    eqn2 = load_file(tmp_path / "stages" / "function_encoder.safetensors")["alphas"]
    plain = TrainedModels.from_bundle(Bundle.open(report.bundle)).alphas
    torch.testing.assert_close(plain.to(eqn2), eqn2, rtol=0, atol=0)
    refined = TrainedModels.from_bundle(Bundle.open(bundle_dir)).alphas
    assert not torch.equal(refined.to(eqn2), eqn2)


def test_descriptor_settings_refit_the_descriptors_on_the_same_encoder(tiny_library, tmp_path):
    data, bundle_dir = tiny_library
    shutil.copytree(bundle_dir.parent / "stages", tmp_path / "stages")
    cfg = tiny_preset()
    projections = with_overrides(cfg, [f"descriptors.swd_projections={cfg.descriptors.swd_projections + 1}"])
    assert train(data, tmp_path, projections).reused == ["autoencoders", "encoder"]
    # The window stride changes the encoder's training windows: everything after the autoencoders.
    stride = with_overrides(cfg, [f"descriptors.window_stride={cfg.descriptors.window_stride + 1}"])
    assert train(data, tmp_path, stride).reused == ["autoencoders"]


def test_a_bundle_seeds_the_stages_it_holds_and_only_the_function_encoder_trains(tiny_library, tmp_path):
    """``train(reuse=bundle)`` in an empty folder keeps the bundle's autoencoders, encoder and descriptors
    bit for bit and trains the function encoder anew (here: the paper's state, history 0)."""
    data, bundle_dir = tiny_library
    earlier = Bundle.open(bundle_dir)
    cfg = tiny_preset()
    paper_state = cfg.model_copy(
        update={"function_encoder": cfg.function_encoder.model_copy(update={"history": 0})}
    )
    report = train(data, tmp_path / "h0", paper_state, reuse=earlier)
    assert report.reused == ["autoencoders", "encoder", "descriptors"]
    assert report.manifest.provenance["stages_from"]["encoder"] == earlier.version
    new = Bundle.open(report.bundle)
    for name in ("autoencoder_elevation", "autoencoder_rgb", "mobility_encoder", "descriptor_arrays"):
        old_t, new_t = earlier.tensors(name), new.tensors(name)
        assert old_t.keys() == new_t.keys() and all(torch.equal(old_t[k], new_t[k]) for k in old_t), name
    models = TrainedModels.from_bundle(new)
    assert models.basis.history == 0 and models.preset.function_encoder.history == 0
    assert TrainedModels.from_bundle(earlier).basis.history == cfg.function_encoder.history
    # A function-encoder seed offset is not another pipeline seed: the same descriptors, another basis.
    offset = with_overrides(paper_state, ["function_encoder.seed_offset=1"])
    other_seed = train(data, tmp_path / "h0_offset1", offset, reuse=earlier)
    assert other_seed.reused == report.reused
    a, b = new.tensors("function_encoder"), Bundle.open(other_seed.bundle).tensors("function_encoder")
    assert a.keys() == b.keys() and not all(torch.equal(a[k], b[k]) for k in a)
    # Another seed (or dataset, or encoder setting) would make other stages: refused, nothing written.
    with pytest.raises(ValueError, match=r"its seed \(0 != 1\) differ"):
        train(data, tmp_path / "seed1", cfg.model_copy(update={"seed": 1}), reuse=earlier)
    assert not (tmp_path / "seed1" / "bundle").exists()
    other = cfg.model_copy(update={"encoder": cfg.encoder.model_copy(update={"max_iters": 21})})
    with pytest.raises(ValueError, match="its encoder settings differ"):
        train(data, tmp_path / "enc", other, reuse=earlier)


def test_prior_weights_and_retention(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    log = Dataset.load(data).logs[1]
    config = TINY_VEHICLES[1][1]
    res = engine.prior(log, config)
    weights = np.array([d.weight for d in res.descriptors])
    assert abs(weights.sum() - 1) < 1e-9 and np.all(np.diff(weights) <= 0)
    retained = [d for d in res.descriptors if d.retained]
    assert retained and retained == res.descriptors[: len(retained)]
    assert weights[: len(retained)].sum() > engine.models.preset.descriptors.retain_weight - 1e-9 or len(
        retained
    ) == len(weights)
    # The prior is the retained alphas weighted by their renormalised weights.
    idx = [d.descriptor for d in retained]
    w = torch.tensor([d.weight for d in retained], dtype=torch.float64)
    expected = (w[:, None] / w.sum() * engine.models.alphas[idx].double()).sum(0)
    np.testing.assert_allclose(res.alpha_prior, expected.numpy(), rtol=1e-12, atol=1e-12)
    assert res.conditional and not engine.prior(log, None).conditional
    assert res.windows > 0 and np.isfinite(res.ood_score)


def test_the_engines_traced_encoder_gives_eagers_embeddings_for_any_batch(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    log = Dataset.load(data).logs[1]
    config = TINY_VEHICLES[1][1]
    for given in (config, None):
        z = engine.embed(log, given)
        windows = engine.windows(log, given)
        with torch.inference_mode():
            eager = encode_windows(engine.models.encoder, windows, given is not None).numpy()
        np.testing.assert_array_equal(z, eager)
        # One graph per mode, traced on the first batch (here of one window), then reused for others.
        tokens, terrain, cfg = windows.gather(np.arange(min(5, len(windows))))
        cond = cfg if given is not None else None
        encoder = engine.models.encoder
        fresh = TracedEncoder(encoder)
        with torch.inference_mode():
            projected = encoder.terrain_tokens(terrain)
            for rows in (slice(0, 1), slice(None)):
                c = None if cond is None else cond[rows]
                expected = encoder.forward_tokens(tokens[rows], projected[rows], c)
                np.testing.assert_array_equal(fresh(tokens[rows], projected[rows], c), expected)
                # Projecting each row's terrain first is the full pass up to float rounding.
                full = encoder(tokens[rows], terrain[rows], c)
                np.testing.assert_allclose(expected, full, rtol=1e-5, atol=1e-6)
        assert len(tokens) > 1 and list(fresh._graphs) == [given is not None]


def test_the_engine_encodes_only_the_patches_of_rows_some_window_holds(tiny_library):
    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    log = Dataset.load(data).logs[1]
    episode = log.episode.copy()
    episode[:3] = episode.max() + 1  # an episode shorter than L, as a rollover leaves
    log = replace(log, episode=episode)
    used = log.window_rows(engine.window, engine.stride)
    assert not used[:3].any() and used.sum() > 3
    windows = engine.windows(log, None)
    every_row = engine.models.terrain.embed_raw(log.elev_patch, log.rgb_patch).vector()
    np.testing.assert_allclose(windows.terrain[used], every_row[used], rtol=1e-6, atol=1e-6)
    assert not windows.terrain[~used].any()
    reference = WindowDataset.from_logs([log], [every_row], engine.window, engine.stride)
    with torch.inference_mode():
        expected = encode_windows(engine.models.encoder, reference, False).numpy()
    np.testing.assert_allclose(engine.embed(log, None), expected, rtol=1e-5, atol=1e-6)


def test_the_traced_encoder_is_traced_once_per_mode_under_concurrent_first_calls(tiny_library):
    from concurrent.futures import ThreadPoolExecutor

    data, bundle_dir = tiny_library
    engine = PriorEngine.from_bundle(Bundle.open(bundle_dir))
    log = Dataset.load(data).logs[0]
    config = TINY_VEHICLES[0][1]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda i: engine.embed(log, config if i % 2 else None), range(8)))
    for i, z in enumerate(results):
        np.testing.assert_array_equal(z, results[i % 2])
    assert set(engine._encoder._graphs) == {True, False}


def test_train_cli_refuses_a_bundle_that_cannot_seed_the_stages(tiny_library, tmp_path):
    """Before any stage runs: another seed than the bundle's, no bundle at all, or an override the preset
    does not hold, exits 2 naming it."""
    from typer.testing import CliRunner

    from vertiakd.cli import app

    data, bundle_dir = tiny_library
    runner = CliRunner(env={"COLUMNS": "200"})  # the error box on one line
    out = tmp_path / "out"
    args = ["train", "--data", str(data), "--out", str(out), "--seed", "1"]
    result = runner.invoke(app, [*args, "--reuse", str(bundle_dir)])
    assert result.exit_code == 2 and "its seed (0 != 1) differ" in " ".join(result.output.split())
    result = runner.invoke(app, [*args, "--reuse", str(tmp_path / "missing")])
    assert result.exit_code == 2 and not (out / "bundle").exists()
    result = runner.invoke(app, [*args, "--set", "function_encoder.histroy=0"])
    assert result.exit_code == 2 and "the preset has no function_encoder.histroy" in " ".join(
        result.output.split()
    )
    assert not (out / "bundle").exists()


def test_train_cli_refuses_a_dataset_of_another_physics(tiny_library, tmp_path):
    """Data recorded by another simulator version is named and refused, not mixed into a library."""
    import shutil

    from typer.testing import CliRunner

    from vertiakd.cli import app
    from vertiakd.dataset import read_manifest, write_manifest

    data, _ = tiny_library
    old = tmp_path / "old"
    shutil.copytree(data, old)
    write_manifest(old, read_manifest(old).model_copy(update={"simulator": None}))
    out = tmp_path / "out"
    result = CliRunner(env={"COLUMNS": "200"}).invoke(app, ["train", "--data", str(old), "--out", str(out)])
    assert result.exit_code == 2 and "recorded by simulator unknown (older)" in " ".join(
        result.output.split()
    )
    assert not out.exists()
