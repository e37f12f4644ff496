"""The mobility encoder E_psi (paper, Secs. III-B and IV-B).

A window of L transitions ``p_t = [x_t, u_t, x_{t+1}]`` (TOKEN_DIM = 16 entries: the paper's "R^18"
contradicts its own 8 + 2 + 6, see :mod:`vertiakd.config`) and the aligned terrain embeddings ``e_t``
become one embedding ``z`` (B, d):

1. ``P = Proj(p_t)`` (L, d) and the paired terrain tokens ``T = Proj(e_t)`` (L, d);
2. ``P~ = P + CrossAttn(P, T, T)`` (trajectory queries, terrain keys and values);
3. ``H0 = [h_cls, P~] + PE`` (learnable CLS token, sinusoidal positions);
4. N post-LN Transformer blocks; the final one is modulated by AdaLN from the vehicle configuration
   ``v_c = g_xi(c)`` or, for the unconditional pass, a learnable null embedding ``e_null``;
5. ``z`` is the final CLS representation: ``z^c`` with a configuration, ``z^u`` without.

Inputs are standardised by per-dimension statistics fitted on training data
(:meth:`MobilityEncoder.fit_normalization`) and stored as buffers, so a loaded model needs nothing else.
"""

from __future__ import annotations

import itertools
import math
from typing import cast

import torch
from torch import nn
from torch.nn import functional as F

from vertiakd.config import CONFIG_FIELDS, TOKEN_DIM, EncoderConfig

CONFIG_DIM = len(CONFIG_FIELDS)
_STD_FLOOR = 1e-6  # columns with a smaller spread (e.g. the zero x, y, z, yaw of x_t) are only centred


def sinusoidal_positions(n: int, d: int) -> torch.Tensor:
    """Sinusoidal positional embeddings PE (n, d) (Vaswani et al.; paper, Sec. III-B): even columns sin,
    odd columns cos, wavelengths 2 pi .. 10000 * 2 pi."""
    if d % 2:
        raise ValueError(f"sinusoidal positions need an even width, got d={d}")
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)
    return pe


def cross_attention(attn: nn.MultiheadAttention, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """``attn(query, memory, memory, need_weights=False)[0]`` computed as explicit softmax attention with
    ``attn``'s own parameters: query (B, Lq, d), memory (B, Lk, d) -> (B, Lq, d).

    Why not the module: with distinct queries and keys it calls PyTorch's CPU flash-attention kernel, which
    with this encoder's 8-wide heads cost about 2 ms of a 5 ms encoder pass for a one-minute log's windows;
    the explicit form is ~1 ms faster per served prior and ~10% faster per training step (side by side),
    and equal within float rounding (tests). Only the module's plain configuration is supported.
    """
    if not (
        attn.batch_first
        and attn._qkv_same_embed_dim
        and attn.in_proj_bias is not None
        and attn.bias_k is None
        and not attn.add_zero_attn
        and attn.dropout == 0.0
    ):
        raise ValueError(
            "cross_attention supports batch-first attention with packed, biased projections only"
        )
    if query.ndim != 3 or memory.ndim != 3 or query.shape[0] != memory.shape[0]:
        raise ValueError(
            f"need (B, Lq, d) and (B, Lk, d), got {tuple(query.shape)} and {tuple(memory.shape)}"
        )
    b, lq, d = query.shape
    heads = attn.num_heads
    w, bias = attn.in_proj_weight, attn.in_proj_bias
    q = F.linear(query, w[:d], bias[:d]).view(b, lq, heads, d // heads).transpose(1, 2)
    k, v = (
        F.linear(memory, w[d:], bias[d:])
        .view(b, memory.shape[1], 2, heads, d // heads)
        .permute(2, 0, 3, 1, 4)
    )
    scores = (q * (d // heads) ** -0.5) @ k.transpose(-1, -2)  # (B, heads, Lq, Lk)
    out = torch.softmax(scores, dim=-1) @ v
    return attn.out_proj(out.transpose(1, 2).reshape(b, lq, d))


class Block(nn.Module):
    """Post-LN Transformer block, optionally modulated by AdaLN (paper, Sec. III-B).

    With modulation ``mod = [db1, dg1, db2, dg2]`` (B, 4d):
    ``H <- LN(H + Attn(H * (1 + dg1) + db1))`` and ``H <- LN(H + FFN(H * (1 + dg2) + db2))``;
    without it, the plain post-LN block (``dg = db = 0``).
    """

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.GELU(), nn.Linear(ffn, d))
        self.ln1 = nn.LayerNorm(d)
        self.ln2 = nn.LayerNorm(d)

    def forward(self, h: torch.Tensor, mod: torch.Tensor | None = None) -> torch.Tensor:
        """h (B, S, d), mod (B, 4d) or None -> (B, S, d)."""
        if mod is None:
            x = h
        else:
            db1, dg1, db2, dg2 = (m[:, None, :] for m in mod.chunk(4, dim=-1))
            x = h * (1 + dg1) + db1
        h = self.ln1(h + self.attn(x, x, x, need_weights=False)[0])
        x = h if mod is None else h * (1 + dg2) + db2
        return self.ln2(h + self.ffn(x))

    def first(self, h: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """``forward(h, mod)[:, 0]`` (B, d) for h (B, S, d) and mod (B, 4d), computing only that output.

        Attention and LayerNorm act per query and the FFN per position, so the first token's output needs
        its own query against every key, and nothing of the other S - 1 outputs: the encoder's final
        block yields only the CLS embedding, and this cuts its attention and FFN work S-fold.
        """
        db1, dg1, db2, dg2 = (m[:, None, :] for m in mod.chunk(4, dim=-1))
        x = h * (1 + dg1) + db1
        h0 = self.ln1(h[:, :1] + cross_attention(self.attn, x[:, :1], x))
        return self.ln2(h0 + self.ffn(h0 * (1 + dg2) + db2))[:, 0]


class MobilityEncoder(nn.Module):
    """E_psi: (tokens, terrain, configuration or none) -> CLS embedding z (B, d).

    Args:
        cfg: the preset's ``encoder`` section (blocks, d, heads, ffn, config_hidden, adaln_scale).
        terrain_dim: De, the length of a timestep's terrain embedding e_t
            (:attr:`vertiakd.autoencoder.TerrainEncoder.vector_dim`).
    """

    token_mean: torch.Tensor
    token_std: torch.Tensor
    terrain_mean: torch.Tensor
    terrain_std: torch.Tensor

    def __init__(self, cfg: EncoderConfig, terrain_dim: int):
        super().__init__()
        d = cfg.d
        if d % cfg.heads:
            raise ValueError(f"encoder width d={d} must be divisible by heads={cfg.heads}")
        if cfg.config_hidden[0] != CONFIG_DIM or cfg.config_hidden[-1] != d:
            raise ValueError(f"config MLP sizes must run from {CONFIG_DIM} to d={d}, got {cfg.config_hidden}")
        if cfg.blocks < 1:
            raise ValueError("the encoder needs at least one Transformer block (the AdaLN block)")
        if terrain_dim < 1:
            raise ValueError(f"terrain_dim must be positive, got {terrain_dim}")
        self.d = d
        self.terrain_dim = terrain_dim
        self.adaln_scale = cfg.adaln_scale
        self.proj_p = nn.Linear(TOKEN_DIM, d)
        self.proj_t = nn.Linear(terrain_dim, d)
        self.cross = nn.MultiheadAttention(d, cfg.heads, batch_first=True)
        self.cls = nn.Parameter(0.02 * torch.randn(1, 1, d))
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.ffn) for _ in range(cfg.blocks))
        sizes = cfg.config_hidden
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), nn.Tanh()]
        self.config_mlp = nn.Sequential(*layers)  # g_xi: {3, 8, 32} with Tanh
        self.null = nn.Parameter(0.02 * torch.randn(d))  # e_null, replaces v_c in the unconditional pass
        self.phi = nn.Linear(d, 4 * d)  # Phi: v_c -> [db1, dg1, db2, dg2]
        self.register_buffer("token_mean", torch.zeros(TOKEN_DIM))
        self.register_buffer("token_std", torch.ones(TOKEN_DIM))
        self.register_buffer("terrain_mean", torch.zeros(terrain_dim))
        self.register_buffer("terrain_std", torch.ones(terrain_dim))

    @torch.no_grad()
    def fit_normalization(self, tokens: torch.Tensor, terrain: torch.Tensor) -> None:
        """Set the input standardisation from training rows: tokens (N, 16), terrain (N, De)."""
        if tokens.ndim != 2 or tokens.shape[1] != TOKEN_DIM:
            raise ValueError(f"tokens must be (N, {TOKEN_DIM}), got {tuple(tokens.shape)}")
        if terrain.ndim != 2 or terrain.shape[1] != self.terrain_dim:
            raise ValueError(f"terrain must be (N, {self.terrain_dim}), got {tuple(terrain.shape)}")
        for name, x in (("token", tokens), ("terrain", terrain)):
            x = x.to(torch.float32)
            std = x.std(dim=0, unbiased=False)
            getattr(self, f"{name}_mean").copy_(x.mean(dim=0))
            getattr(self, f"{name}_std").copy_(torch.where(std > _STD_FLOOR, std, torch.ones_like(std)))

    def _check_inputs(
        self, tokens: torch.Tensor, terrain: torch.Tensor, width: int, what: str, dims: str
    ) -> None:
        if tokens.ndim != 3 or tokens.shape[-1] != TOKEN_DIM:
            raise ValueError(
                f"tokens must be (B, L, {TOKEN_DIM}) transitions [x_t, u_t, x_t+1], got {tuple(tokens.shape)}"
            )
        if tokens.shape[1] < 1:
            raise ValueError("windows must hold at least one transition")
        want = (*tokens.shape[:2], width)
        if tuple(terrain.shape) != want:
            raise ValueError(
                f"{what} must be {dims} = {want} to match the tokens, got {tuple(terrain.shape)}"
            )

    def terrain_tokens(self, terrain: torch.Tensor) -> torch.Tensor:
        """The paired terrain tokens ``T = Proj(e_t)`` of standardised embeddings: (..., De) -> (..., d).

        Each timestep on its own, so a caller whose windows overlap projects every row once and gathers the
        tokens (:func:`vertiakd.triplets.encode_windows`) instead of projecting each row once per window.
        """
        if terrain.ndim < 1 or terrain.shape[-1] != self.terrain_dim:
            raise ValueError(f"terrain must be (..., De={self.terrain_dim}), got {tuple(terrain.shape)}")
        # Standardisation folded into the projection: (De,) scaling of the weights instead of two passes
        # over the terrain, which dominate this layer's cost when De is large.
        w = self.proj_t.weight / self.terrain_std
        return F.linear(terrain, w, self.proj_t.bias - w @ self.terrain_mean)

    def trunk(self, tokens: torch.Tensor, terrain: torch.Tensor) -> torch.Tensor:
        """Configuration-independent part: (B, L, 16), (B, L, De) -> H before the final block (B, L+1, d)."""
        self._check_inputs(tokens, terrain, self.terrain_dim, "terrain", "(B, L, De)")
        return self._trunk(tokens, self.terrain_tokens(terrain))

    def _trunk(self, tokens: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        p = self.proj_p((tokens - self.token_mean) / self.token_std)
        p = p + cross_attention(self.cross, p, t)  # P~ = P + CrossAttn(P, T, T)
        h = torch.cat([self.cls.expand(p.shape[0], -1, -1), p], dim=1)
        h = h + sinusoidal_positions(h.shape[1], self.d).to(h)
        for block in self.blocks[:-1]:
            h = block(h)
        return h

    def condition(
        self, config: torch.Tensor | None, batch: int, use_null: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The modulating embedding (B, d): v_c = g_xi(c) per row, or e_null where ``use_null`` is True
        (every row when ``config`` is None).

        Args:
            config: (B, 3) min-max normalised configurations (:meth:`VehicleConfig.normalized`) or None.
            use_null: optional (B,) bool; True rows take the null embedding even with a configuration.
        """
        null = self.null.expand(batch, -1)
        if config is None:
            return null
        if config.shape != (batch, CONFIG_DIM):
            raise ValueError(
                f"config must be (B, {CONFIG_DIM}) = ({batch}, {CONFIG_DIM}) normalised {CONFIG_FIELDS}, "
                f"got {tuple(config.shape)}"
            )
        if not torch.isfinite(config).all():
            raise ValueError("config contains NaN or Inf")
        v = self.config_mlp(config.to(null.dtype))
        if use_null is None:
            return v
        if use_null.shape != (batch,) or use_null.dtype != torch.bool:
            raise ValueError(
                f"use_null must be a ({batch},) bool tensor, got {tuple(use_null.shape)} {use_null.dtype}"
            )
        return torch.where(use_null[:, None], null, v)

    def head(self, h: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Final AdaLN block on trunk output h (B, L+1, d) with embedding v (B, d) -> z (B, d)."""
        mod = self.adaln_scale * self.phi(v)
        final = cast(Block, self.blocks[-1])
        return final.first(h, mod)

    def forward(
        self,
        tokens: torch.Tensor,
        terrain: torch.Tensor,
        config: torch.Tensor | None = None,
        use_null: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z (B, d): conditional where a configuration is given and not masked, unconditional elsewhere.

        Args:
            tokens: (B, L, 16) transitions ``[x_t, u_t, x_{t+1}]``.
            terrain: (B, L, De) terrain embeddings e_t aligned with the tokens.
            config: (B, 3) min-max normalised configurations, or None for z^u.
            use_null: optional (B,) bool mask forcing the null embedding on some rows.
        """
        h = self.trunk(tokens, terrain)
        return self.head(h, self.condition(config, h.shape[0], use_null))

    def forward_tokens(
        self, tokens: torch.Tensor, terrain_tokens: torch.Tensor, config: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:meth:`forward` from terrain tokens already projected (:meth:`terrain_tokens`): tokens
        (B, L, 16), terrain_tokens (B, L, d), config (B, 3) or None (z^u) -> z (B, d)."""
        self._check_inputs(tokens, terrain_tokens, self.d, "terrain_tokens", "(B, L, d)")
        h = self._trunk(tokens, terrain_tokens)
        return self.head(h, self.condition(config, h.shape[0]))

    def forward_pair(
        self,
        tokens: torch.Tensor,
        terrain: torch.Tensor,
        config: torch.Tensor,
        use_null: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z^u, z^c), each (B, d), sharing the configuration-independent trunk (half the compute of two
        calls). ``use_null`` applies to the conditional pass only (training replaces c by e_null)."""
        h = self.trunk(tokens, terrain)
        b = h.shape[0]
        return self.head(h, self.condition(None, b)), self.head(h, self.condition(config, b, use_null))
