"""Building blocks shared by every model: transformer blocks, the text encoder, the image encoder,
and the input checks every model's public functions make.

All modules are Flax linen and take float inputs; converting uint8 images to float32 in [0, 1]
happens in each model's public functions, not here. Key masks are bool [B, L] with True = attend.

Images have C channels, 3 per camera view: a frame of V views is the views' RGB images
concatenated along channels ([H, W, 3V], views in observation order), so every model reads a
multi-view frame as one image. `channels(config)` is the C of a network config.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from vlp_jax.text import PAD

# Network-config keys a config may omit, with the value an omitted key means. Every model family
# reads them (each module's OPTIONAL_KEYS), and the bundle loader accepts a saved config with or
# without them, so a model saved before a key existed loads and behaves as it did.
OPTIONAL_KEYS = {"channels": 3}  # image channels per frame: 3 per RGB view


def channels(config) -> int:
    """The image channels C per frame of a network config (3 where the config has no `channels`);
    raises ValueError unless C is a positive multiple of 3 (whole RGB views)."""
    c = config.get("channels", OPTIONAL_KEYS["channels"])
    if isinstance(c, bool) or not isinstance(c, int) or c < 3 or c % 3:
        raise ValueError(f"config.channels must be 3 per view (3, 6, ...), got {c!r}")
    return c


def attention_mask(
    query_len: int, key_mask: jnp.ndarray | None, causal: bool, batch: int
) -> jnp.ndarray | None:
    """bool [B, 1, Lq, Lk] from a key mask [B, Lk] and/or a causal constraint (Lq == Lk)."""
    mask = None
    if key_mask is not None:
        mask = jnp.broadcast_to(
            key_mask[:, None, None, :], (batch, 1, query_len, key_mask.shape[-1])
        )
    if causal:
        causal_mask = nn.make_causal_mask(jnp.ones((batch, query_len), jnp.int32)).astype(bool)
        mask = causal_mask if mask is None else mask & causal_mask
    return mask


def sincos(positions: jnp.ndarray, dim: int) -> jnp.ndarray:
    """[N] positions -> [N, dim] sin/cos features at geometric frequencies (dim even)."""
    half = dim // 2
    freqs = jnp.exp(-jnp.log(10_000.0) * jnp.arange(half, dtype=jnp.float32) / half)  # [half]
    args = positions.astype(jnp.float32)[:, None] * freqs[None]  # [N, half]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)  # [N, dim]


def film(h: jnp.ndarray, scale_shift: jnp.ndarray | None) -> jnp.ndarray:
    """h * (1 + scale) + shift with scale_shift [B, 2D] (or [B, L, 2D]) split on the last axis."""
    if scale_shift is None:
        return h
    if scale_shift.ndim == 2:
        scale_shift = scale_shift[:, None, :]  # [B, 1, 2D]: the same modulation for every token
    scale, shift = jnp.split(scale_shift.astype(h.dtype), 2, axis=-1)
    return h * (1.0 + scale) + shift


def text_condition(module: nn.Module, text_emb, text_mask, cond_mask):
    """The two text conditions of a denoiser, with classifier-free dropping of whole texts.

    Called from `module`'s compact `__call__`, it declares the learned null texts there as the
    params `null_text_pooled` and `null_text_token` [Dt]. text_emb [B, L, Dt], text_mask [B, L]
    bool, cond_mask [B] bool (False: text dropped) -> pooled [B, Dt] (masked mean of the real
    tokens, null_text_pooled where dropped), context [B, L + 1, Dt] and its mask [B, L + 1]: the
    null token first and always attendable, so a dropped text is a valid empty context.
    """
    b, _, text_dim = text_emb.shape
    null_pooled = module.param("null_text_pooled", nn.initializers.normal(0.02), (text_dim,))
    null_token = module.param("null_text_token", nn.initializers.normal(0.02), (text_dim,))
    keep = text_mask & cond_mask[:, None]  # [B, L]: real tokens of conditioned rows
    counts = jnp.maximum(keep.sum(axis=1, keepdims=True), 1)  # [B, 1]
    pooled = (text_emb * keep[..., None]).sum(axis=1) / counts  # [B, Dt]
    pooled = jnp.where(cond_mask[:, None], pooled, null_pooled[None])  # [B, Dt]
    context = jnp.concatenate(
        [jnp.broadcast_to(null_token, (b, 1, text_dim)), text_emb], axis=1
    )  # [B, L+1, Dt]
    context_mask = jnp.concatenate([jnp.ones((b, 1), bool), keep], axis=1)  # [B, L+1]
    return pooled, context, context_mask


class MLP(nn.Module):
    """Pre-LN residual feed-forward block: x + W2 gelu(W1 film(LN(x))).

    `modulation` [B, 2D] (scale, shift) conditions the normalised input (adaptive LayerNorm);
    `zero_init` starts the block as the identity.
    """

    width: int
    mlp_ratio: int = 4
    dropout: float = 0.0
    dtype: Any = jnp.float32
    zero_init: bool = False

    @nn.compact
    def __call__(
        self, x: jnp.ndarray, train: bool = False, modulation: jnp.ndarray | None = None
    ) -> jnp.ndarray:  # [B, L, D]
        h = film(nn.LayerNorm(dtype=self.dtype)(x), modulation)
        h = nn.gelu(nn.Dense(self.width * self.mlp_ratio, dtype=self.dtype)(h))
        out_init = nn.initializers.zeros if self.zero_init else nn.initializers.lecun_normal()
        h = nn.Dense(self.width, dtype=self.dtype, kernel_init=out_init)(h)
        return x + nn.Dropout(self.dropout, deterministic=not train)(h)


class Attention(nn.Module):
    """Pre-LN residual multi-head attention: the one attention block of every model.

    Self-attention when `context` is None, else cross-attention from x to `context` (normalised
    by its own LayerNorm). `key_mask` [B, Lk] hides keys (PAD tokens), `causal` the future
    (self-attention only). `pos` [Lq, D] is added to the normalised queries and keys only, so
    positions inform attention without entering the residual stream. `modulation` [B, 2D]
    (scale, shift) conditions the normalised queries (adaptive LayerNorm). `zero_init` zeroes
    the output projection, so the block starts as the identity.
    """

    width: int
    heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32
    zero_init: bool = False

    @nn.compact
    def __call__(
        self,
        x: jnp.ndarray,  # [B, Lq, D]
        context: jnp.ndarray | None = None,  # [B, Lc, Dc]
        key_mask: jnp.ndarray | None = None,  # [B, Lk] bool
        causal: bool = False,
        train: bool = False,
        pos: jnp.ndarray | None = None,  # [Lq, D]
        modulation: jnp.ndarray | None = None,  # [B, 2D]
    ) -> jnp.ndarray:  # [B, Lq, D]
        if causal and context is not None:
            raise ValueError("causal masking applies to self-attention only")
        mask = attention_mask(x.shape[1], key_mask, causal, x.shape[0])
        h = film(nn.LayerNorm(dtype=self.dtype)(x), modulation)
        if pos is not None:
            h = h + pos.astype(h.dtype)
        kv = h if context is None else nn.LayerNorm(dtype=self.dtype)(context)
        h = nn.MultiHeadDotProductAttention(
            num_heads=self.heads,
            qkv_features=self.width,
            out_features=self.width,
            dropout_rate=self.dropout,
            deterministic=not train,
            dtype=self.dtype,
            out_kernel_init=nn.initializers.zeros if self.zero_init else None,
        )(h, kv, mask=mask)
        return x + h


class TransformerBlock(nn.Module):
    """Self-attention (key mask, optional causal), cross-attention when a context is given, MLP.

    With `context=None` it is an encoder block; with `causal=True` and a context it is a decoder
    block. The cross-attention parameters exist only in blocks that are called with a context.
    """

    width: int
    heads: int
    mlp_ratio: int = 4
    dropout: float = 0.0

    @nn.compact
    def __call__(
        self,
        x: jnp.ndarray,  # [B, L, D]
        key_mask: jnp.ndarray | None = None,  # [B, L] bool
        context: jnp.ndarray | None = None,  # [B, Lc, Dc]
        context_mask: jnp.ndarray | None = None,  # [B, Lc] bool
        causal: bool = False,
        train: bool = False,
    ) -> jnp.ndarray:  # [B, L, D]
        x = Attention(self.width, self.heads, self.dropout)(
            x, key_mask=key_mask, causal=causal, train=train
        )
        if context is not None:
            x = Attention(self.width, self.heads, self.dropout)(
                x, context, key_mask=context_mask, train=train
            )
        return MLP(self.width, self.mlp_ratio, self.dropout)(x, train)


class TextEncoder(nn.Module):
    """Small pre-LN transformer encoder over word tokens with learned positions.

    `__call__(tokens [B, L] int32, train=False) -> (emb [B, L, width], mask [B, L] bool)` with
    mask = tokens != PAD; L may be anything up to `max_len`.
    """

    vocab_size: int
    width: int
    depth: int
    heads: int
    max_len: int
    mlp_ratio: int = 4
    dropout: float = 0.0

    @nn.compact
    def __call__(self, tokens: jnp.ndarray, train: bool = False):
        if tokens.ndim != 2 or not jnp.issubdtype(tokens.dtype, jnp.integer):
            raise ValueError(f"expected int tokens [B, L], got {tokens.dtype} {tokens.shape}")
        length = tokens.shape[1]
        if length > self.max_len:
            raise ValueError(f"text length {length} exceeds the encoder's max_len {self.max_len}")
        mask = tokens != PAD  # [B, L]
        x = nn.Embed(self.vocab_size, self.width)(tokens)  # [B, L, D]
        pos = self.param(
            "pos_embedding", nn.initializers.normal(0.02), (self.max_len, self.width)
        )  # [max_len, D]
        x = x + pos[None, :length]
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
        for _ in range(self.depth):
            x = TransformerBlock(self.width, self.heads, self.mlp_ratio, self.dropout)(
                x, key_mask=mask, train=train
            )
        return nn.LayerNorm()(x), mask


def _groups(channels: int, groups: int) -> int:
    """Largest group count <= `groups` that divides `channels`."""
    g = min(groups, channels)
    while channels % g:
        g -= 1
    return g


class ResBlock(nn.Module):
    """GroupNorm-swish-conv twice, with a 1x1 projection on the skip when channels change."""

    channels: int
    groups: int = 8

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:  # [B, H, W, C_in] -> [B, H, W, C]
        h = nn.GroupNorm(num_groups=_groups(x.shape[-1], self.groups))(x)
        h = nn.Conv(self.channels, (3, 3))(nn.swish(h))
        h = nn.GroupNorm(num_groups=_groups(self.channels, self.groups))(h)
        h = nn.Conv(self.channels, (3, 3), kernel_init=nn.initializers.zeros)(nn.swish(h))
        if x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1))(x)
        return x + h


class ImageEncoder(nn.Module):
    """ResNet-style conv encoder: images [B, H, W, C] -> (tokens [B, h*w, D], pooled [B, D]).

    Each entry of `stage_channels` is one stage of `blocks_per_stage` ResBlocks followed by a
    stride-2 downsampling, so h = H / 2**len(stage_channels) (rounded up), likewise w. Tokens carry
    a learned position embedding; `pooled` is the LayerNormed mean of the tokens.
    """

    width: int
    stage_channels: Sequence[int] = (32, 64)
    blocks_per_stage: int = 1
    groups: int = 8
    channels: int = 3  # C of the input images

    @nn.compact
    def __call__(self, images: jnp.ndarray):
        if images.ndim != 4 or images.shape[-1] != self.channels:
            raise ValueError(
                f"expected images [B, H, W, {self.channels}], got shape {images.shape}"
            )
        if not jnp.issubdtype(images.dtype, jnp.floating):
            raise ValueError(f"expected float images in [0, 1], got dtype {images.dtype}")
        x = nn.Conv(self.stage_channels[0], (3, 3))(images * 2.0 - 1.0)  # [B, H, W, C0]
        for channels in self.stage_channels:
            for _ in range(self.blocks_per_stage):
                x = ResBlock(channels, self.groups)(x)
            x = nn.Conv(channels, (3, 3), strides=(2, 2))(x)  # [B, H/2, W/2, C]
        x = nn.GroupNorm(num_groups=_groups(x.shape[-1], self.groups))(x)
        x = nn.Dense(self.width)(nn.swish(x))  # [B, h, w, D]
        b, h, w, d = x.shape
        tokens = x.reshape(b, h * w, d)  # [B, h*w, D]
        pos = self.param("pos_embedding", nn.initializers.normal(0.02), (h * w, d))
        tokens = tokens + pos[None]
        pooled = nn.LayerNorm()(tokens.mean(axis=1))  # [B, D]
        return tokens, pooled


def to_float_images(images) -> jnp.ndarray:
    """uint8 images [..., H, W, C] (environment/dataset side) -> float32 in [0, 1] (model side)."""
    images = jnp.asarray(images)
    if images.dtype != jnp.uint8:
        raise ValueError(f"expected uint8 images, got dtype {images.dtype}")
    return images.astype(jnp.float32) / 255.0


def check_images(
    images, image_size: Sequence[int], name: str = "images", channels: int = 3
) -> None:
    """Raises ValueError unless `images` is float [B, H, W, C] with (H, W) == image_size and
    C == channels."""
    h, w = image_size
    _check_float(images, (None, h, w, channels), name)


def check_clips(
    clips, frames: int, image_size: Sequence[int], name: str = "clips", channels: int = 3
) -> None:
    """Raises ValueError unless `clips` is float [B, S, H, W, C] with S == frames, (H, W) ==
    image_size and C == channels."""
    h, w = image_size
    _check_float(clips, (None, frames, h, w, channels), name)


def _check_float(x, shape: tuple[int | None, ...], name: str) -> None:
    """x must be floating with the given shape (None: any size on that axis, written B)."""
    got, dtype = tuple(jnp.shape(x)), jnp.result_type(x)
    if dtype == jnp.uint8:
        raise ValueError(
            f"{name}: expected float32 images in [0, 1], got uint8; convert with to_float_images"
        )
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{name}: expected float32 images in [0, 1], got dtype {dtype}")
    if len(got) != len(shape) or any(
        want is not None and want != size for want, size in zip(shape, got, strict=False)
    ):
        expected = ", ".join("B" if want is None else str(want) for want in shape)
        raise ValueError(f"{name}: expected shape [{expected}], got {got}")


def check_tokens(tokens, max_len: int, name: str = "tokens") -> None:
    """Raises ValueError unless `tokens` is integer [B, L] with 1 <= L <= max_len."""
    shape, dtype = jnp.shape(tokens), jnp.result_type(tokens)
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name}: expected int32 tokens [B, L], got dtype {dtype}")
    if len(shape) != 2 or not 1 <= shape[1] <= max_len:
        raise ValueError(f"{name}: expected shape [B, L] with 1 <= L <= {max_len}, got {shape}")


def check_batch(**arrays) -> int:
    """Raises ValueError unless every array has the same leading (batch) size; returns it."""
    sizes = {k: jnp.shape(v)[0] for k, v in arrays.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"batch sizes differ: {sizes}")
    return next(iter(sizes.values()))


def check_keys(batch, keys, name: str = "batch") -> None:
    """Raises ValueError naming the `keys` that the dict `batch` lacks."""
    missing = set(keys) - set(batch)
    if missing:
        raise ValueError(f"{name} lacks {sorted(missing)}; got keys {sorted(batch)}")
