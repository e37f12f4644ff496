import pytest
import torch

from vertiakd.config import TOKEN_DIM, preset
from vertiakd.mobility import Block, MobilityEncoder, cross_attention, sinusoidal_positions

DE = 12

pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture()
def model() -> MobilityEncoder:
    torch.manual_seed(0)
    m = MobilityEncoder(preset("quick").encoder, DE)
    m.eval()
    return m


def _inputs(b: int = 5, length: int = 9, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(b, length, TOKEN_DIM, generator=g)
    terrain = torch.randn(b, length, DE, generator=g)
    config = torch.rand(b, 3, generator=g)
    return tokens, terrain, config


def test_embedding_shapes_and_the_paired_pass(model):
    tokens, terrain, config = _inputs()
    z_c = model(tokens, terrain, config)
    z_u = model(tokens, terrain)
    assert z_c.shape == z_u.shape == (5, 32)
    pair_u, pair_c = model.forward_pair(tokens, terrain, config)
    torch.testing.assert_close(pair_u, z_u)
    torch.testing.assert_close(pair_c, z_c)
    # Any window length works (sinusoidal positions are computed per call).
    assert model(*_inputs(b=2, length=64)[:2]).shape == (2, 32)


def test_terrain_projected_per_row_gives_the_full_pass(model):
    tokens, terrain, config = _inputs()
    # Projected once per row of a flat (N, De) table, then gathered into the windows' shape.
    rows = model.terrain_tokens(terrain.reshape(-1, DE)).reshape(5, 9, model.d)
    for c in (config, None):
        torch.testing.assert_close(model.forward_tokens(tokens, rows, c), model(tokens, terrain, c))
    with pytest.raises(ValueError, match="terrain_tokens"):
        model.forward_tokens(tokens, terrain, config)
    with pytest.raises(ValueError, match="De=12"):
        model.terrain_tokens(terrain[..., :-1])


def test_null_embedding_equals_the_unconditional_path(model):
    tokens, terrain, config = _inputs()
    z_u = model(tokens, terrain, None)
    all_null = model(tokens, terrain, config, use_null=torch.ones(5, dtype=torch.bool))
    torch.testing.assert_close(all_null, z_u, rtol=0, atol=0)
    mask = torch.tensor([True, False, True, False, False])
    mixed = model(tokens, terrain, config, use_null=mask)
    z_c = model(tokens, terrain, config)
    torch.testing.assert_close(mixed[mask], z_u[mask], rtol=0, atol=0)
    torch.testing.assert_close(mixed[~mask], z_c[~mask], rtol=0, atol=0)


def test_configuration_changes_the_embedding(model):
    tokens, terrain, config = _inputs()
    z_c = model(tokens, terrain, config)
    z_u = model(tokens, terrain)
    assert (z_c - z_u).norm(dim=1).min() > 1e-3
    other = model(tokens, terrain, 1.0 - config)
    assert (other - z_c).norm(dim=1).min() > 1e-4


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t, e, c: (t[..., :14], e, c, None), r"\(B, L, 16\)"),
        (lambda t, e, c: (t, e[:, :-1], c, None), "terrain must be"),
        (lambda t, e, c: (t, e[..., :-1], c, None), "terrain must be"),
        (lambda t, e, c: (t[0], e, c, None), r"\(B, L, 16\)"),
        (lambda t, e, c: (t, e, c[:, :2], None), "config must be"),
        (lambda t, e, c: (t, e, c[:3], None), "config must be"),
        (lambda t, e, c: (t, e, c, torch.zeros(5)), "use_null must be"),
        (lambda t, e, c: (t, e, c, torch.zeros(4, dtype=torch.bool)), "use_null must be"),
        (lambda t, e, c: (t, e, c.fill_(float("nan")), None), "NaN"),
    ],
)
def test_wrong_inputs_are_refused_with_a_message(model, change, message):
    tokens, terrain, config, use_null = change(*_inputs())
    with pytest.raises(ValueError, match=message):
        model(tokens, terrain, config, use_null)


def test_inconsistent_architectures_are_refused():
    cfg = preset("quick").encoder
    with pytest.raises(ValueError, match="divisible"):
        MobilityEncoder(cfg.model_copy(update={"heads": 5}), DE)
    with pytest.raises(ValueError, match="config MLP"):
        MobilityEncoder(cfg.model_copy(update={"config_hidden": (3, 8, 16)}), DE)


def test_adaln_block_without_modulation_is_the_plain_post_ln_block():
    torch.manual_seed(0)
    block = Block(32, 4, 64).eval()
    h = torch.randn(3, 7, 32)
    torch.testing.assert_close(block(h, torch.zeros(3, 128)), block(h))
    mod = torch.zeros(3, 128)
    mod[:, 32:64] = 0.5  # dg1: scales the attention input
    assert not torch.allclose(block(h, mod), block(h))
    # Post-LN: every output token is layer-normalised.
    out = block(h)
    ln = block.ln2
    torch.testing.assert_close(((out - ln.bias) / ln.weight).mean(-1), torch.zeros(3, 7), atol=1e-5, rtol=0)


def test_the_first_token_alone_equals_the_whole_block_in_value_and_gradient():
    torch.manual_seed(0)
    block = Block(32, 4, 64).double()
    h = torch.randn(3, 9, 32, dtype=torch.float64, requires_grad=True)
    mod = 0.5 * torch.randn(3, 128, dtype=torch.float64, requires_grad=True)
    ours, theirs = block.first(h, mod), block(h, mod)[:, 0]
    assert ours.shape == (3, 32)
    torch.testing.assert_close(ours, theirs, atol=1e-12, rtol=0)
    weights = [block.attn.in_proj_weight, block.ffn[0].weight, block.ln1.weight]
    grads = torch.autograd.grad(ours.square().sum(), [h, mod, *weights])
    want = torch.autograd.grad(theirs.square().sum(), [h, mod, *weights])
    for a, b in zip(grads, want, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


def test_cross_attention_equals_the_module_in_value_and_gradient():
    torch.manual_seed(0)
    attn = torch.nn.MultiheadAttention(32, 4, batch_first=True).double()
    query = torch.randn(3, 7, 32, dtype=torch.float64, requires_grad=True)
    memory = torch.randn(3, 11, 32, dtype=torch.float64, requires_grad=True)
    ours = cross_attention(attn, query, memory)
    theirs = attn(query, memory, memory, need_weights=False)[0]
    torch.testing.assert_close(ours, theirs, atol=1e-12, rtol=0)
    grads = torch.autograd.grad(ours.square().sum(), [query, memory, attn.in_proj_weight])
    want = torch.autograd.grad(theirs.square().sum(), [query, memory, attn.in_proj_weight])
    for a, b in zip(grads, want, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="Lk"):
        cross_attention(attn, query, memory[:2])
    with pytest.raises(ValueError, match="packed"):
        cross_attention(torch.nn.MultiheadAttention(32, 4, dropout=0.1, batch_first=True), query, memory)


def test_sinusoidal_positions():
    pe = sinusoidal_positions(65, 32)
    assert pe.shape == (65, 32)
    torch.testing.assert_close(pe[0, 0::2], torch.zeros(16))
    torch.testing.assert_close(pe[0, 1::2], torch.ones(16))
    torch.testing.assert_close(pe[:, 0], torch.sin(torch.arange(65.0)))
    with pytest.raises(ValueError, match="even"):
        sinusoidal_positions(4, 7)


def test_input_normalisation_makes_the_encoder_scale_invariant(model):
    tokens, terrain, config = _inputs(b=64)
    flat_t, flat_e = tokens.reshape(-1, TOKEN_DIM), terrain.reshape(-1, DE)
    model.fit_normalization(flat_t, flat_e)
    z = model(tokens, terrain, config)
    scale_t, scale_e = torch.linspace(0.1, 10, TOKEN_DIM), torch.linspace(5, 0.2, DE)
    model.fit_normalization(flat_t * scale_t + 3.0, flat_e * scale_e - 1.0)
    z_scaled = model(tokens * scale_t + 3.0, terrain * scale_e - 1.0, config)
    torch.testing.assert_close(z_scaled, z, atol=1e-4, rtol=1e-4)
    # Constant columns (x, y, z, yaw of x_t are always zero) are centred, not divided by zero.
    flat_t[:, 0] = 0.0
    model.fit_normalization(flat_t, flat_e)
    assert torch.isfinite(model(tokens, terrain, config)).all()
    with pytest.raises(ValueError, match="tokens must be"):
        model.fit_normalization(flat_e, flat_e)
