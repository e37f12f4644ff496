import numpy as np
import pytest
import torch

from vertiakd.autoencoder import ConvAutoencoder, TerrainEncoder, normalize_patches, train_autoencoder
from vertiakd.config import preset

pytestmark = pytest.mark.usefixtures("torch_single_thread")


def _patches(n: int, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random slopes (metres, float16) and two-colour RGB halves (uint8), as stored in logs."""
    rng = np.random.default_rng(seed)
    ticks = np.linspace(-1, 1, size)
    a, b = np.meshgrid(ticks, ticks, indexing="ij")
    slope = rng.normal(0, 0.3, (n, 2))
    elev = (slope[:, :1, None] * a + slope[:, 1:, None] * b).astype(np.float16)
    colours = rng.integers(0, 256, (n, 2, 3))
    rgb = np.where(
        (a > rng.uniform(-0.5, 0.5, (n, 1, 1)))[..., None],
        colours[:, None, None, 0],
        colours[:, None, None, 1],
    )
    return elev, rgb.astype(np.uint8)


@pytest.mark.parametrize(("name", "features"), [("quick", (4, 8, 8)), ("paper", (18, 16, 16))])
def test_feature_maps_have_the_preset_shape(name, features):
    cfg = preset(name)
    size = cfg.patch.size
    elev, rgb = _patches(2, size)
    for kind, raw in (("elevation", elev), ("rgb", rgb)):
        model = ConvAutoencoder(kind, size, cfg.autoencoder)
        x = normalize_patches(raw, kind, cfg.patch.elevation_scale)
        assert model.encode(x).shape == (2, *features)
        assert model(x).shape == x.shape


def test_elevation_and_rgb_encoders_share_their_architecture():
    cfg = preset("quick")
    elev = ConvAutoencoder("elevation", 32, cfg.autoencoder)
    rgb = ConvAutoencoder("rgb", 32, cfg.autoencoder)
    shapes_e = [tuple(p.shape) for p in elev.encoder.parameters()]
    shapes_r = [tuple(p.shape) for p in rgb.encoder.parameters()]
    assert [type(m) for m in elev.encoder] == [type(m) for m in rgb.encoder]
    # Identical except the input channels of the first convolution.
    hid = cfg.autoencoder.hidden
    assert shapes_e[0] == (hid, 1, 4, 4) and shapes_r[0] == (hid, 3, 4, 4)
    assert shapes_e[1:] == shapes_r[1:]


def test_bad_sizes_and_inputs_are_refused():
    cfg = preset("quick").autoencoder
    with pytest.raises(ValueError, match="power-of-two multiple"):
        ConvAutoencoder("elevation", 48, cfg)
    with pytest.raises(ValueError, match="square"):
        ConvAutoencoder("elevation", 32, cfg.model_copy(update={"feature_shape": (8, 8, 4)}))
    with pytest.raises(ValueError, match="patch kind"):
        ConvAutoencoder("lidar", 32, cfg)  # type: ignore[arg-type]
    model = ConvAutoencoder("rgb", 32, cfg)
    with pytest.raises(ValueError, match=r"\(N, 3, 32, 32\)"):
        model.encode(torch.zeros(2, 1, 32, 32))
    with pytest.raises(ValueError, match="RGB patches must be"):
        normalize_patches(np.zeros((2, 32, 32)), "rgb", 1.0)
    with pytest.raises(ValueError, match="patch size"):
        train_autoencoder(np.zeros((4, 16, 16)), "elevation", cfg, preset("quick").patch, seed=0)


@pytest.mark.slow
def test_training_reduces_the_reconstruction_loss_and_is_deterministic():
    p = preset("quick")
    cfg = p.autoencoder.model_copy(update={"steps": 50, "batch": 16, "lr": 3e-3})
    elev, rgb = _patches(64, p.patch.size)
    model, history = train_autoencoder(elev, "elevation", cfg, p.patch, seed=0)
    assert len(history) == 50
    assert np.mean(history[-5:]) < 0.3 * np.mean(history[:5])
    again, history_again = train_autoencoder(elev, "elevation", cfg, p.patch, seed=0)
    assert history == history_again
    for a, b in zip(model.parameters(), again.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    _, rgb_history = train_autoencoder(rgb, "rgb", cfg, p.patch, seed=0)
    assert np.mean(rgb_history[-5:]) < 0.8 * np.mean(rgb_history[:5])


def test_terrain_embedding_from_raw_patches():
    p = preset("quick")
    torch.manual_seed(0)
    elev_ae = ConvAutoencoder("elevation", 32, p.autoencoder)
    rgb_ae = ConvAutoencoder("rgb", 32, p.autoencoder)
    encoder = TerrainEncoder(elev_ae, rgb_ae, p.patch.elevation_scale)
    elev, rgb = _patches(7, 32)
    feats = encoder.embed_raw(elev, rgb, batch=3)
    c, h, w = p.autoencoder.feature_shape
    assert feats.elev.shape == feats.sem.shape == (7, c, h, w)
    assert encoder.vector_dim == 2 * c * h * w == 512
    vec = feats.vector()
    assert vec.shape == (7, 512)
    torch.testing.assert_close(vec[:, : c * h * w], feats.elev.flatten(1))
    torch.testing.assert_close(vec[:, c * h * w :], feats.sem.flatten(1))
    elev_tokens, sem_tokens = feats.tokens()
    assert elev_tokens.shape == sem_tokens.shape == (7, h * w, c)
    torch.testing.assert_close(elev_tokens[:, 0], feats.elev[:, :, 0, 0])
    # Batched without gradients equals the differentiable path on normalised inputs.
    direct = encoder(normalize_patches(elev, "elevation", 1.0), normalize_patches(rgb, "rgb", 1.0))
    torch.testing.assert_close(direct.elev, feats.elev)
    torch.testing.assert_close(direct.sem, feats.sem)
    with pytest.raises(ValueError, match="elevation patches but"):
        encoder.embed_raw(elev, rgb[:3])
    with pytest.raises(ValueError, match="need an elevation and an rgb"):
        TerrainEncoder(rgb_ae, elev_ae, 1.0)
