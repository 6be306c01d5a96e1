"""The factorised space-time U-Net denoiser of the video model (`config.arch = "unet"`).

2-D conv ResNet blocks applied per frame (GroupNorm per frame, FiLM from the timestep embedding
plus the pooled text embedding), temporal self-attention across the S frames after every block,
and spatial self-attention plus cross-attention to the text tokens at the lowest resolution. The
conditioning image is concatenated to every noisy frame along channels. The network predicts v
(see `vlp_jax.diffusion`); its output convolution starts at zero, so the untrained network
predicts v = 0.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vlp_jax.models.layers import Attention, sincos, text_condition


class FiLMResBlock(nn.Module):
    """GroupNorm-swish-conv twice, FiLM (scale, shift) from `cond` after the second norm."""

    channels: int
    groups: int
    dtype: Any

    @nn.compact
    def __call__(self, x: jnp.ndarray, cond: jnp.ndarray) -> jnp.ndarray:
        # x [N, H, W, C_in] (N = B*S, so GroupNorm is per frame), cond [N, E] -> [N, H, W, C]
        h = nn.GroupNorm(num_groups=self.groups, dtype=self.dtype)(x)
        h = nn.Conv(self.channels, (3, 3), dtype=self.dtype)(nn.swish(h))
        film = nn.Dense(2 * self.channels, dtype=self.dtype)(nn.swish(cond))  # [N, 2C]
        scale, shift = jnp.split(film[:, None, None, :], 2, axis=-1)  # [N, 1, 1, C] each
        h = nn.GroupNorm(num_groups=self.groups, dtype=self.dtype)(h) * (1.0 + scale) + shift
        h = nn.Conv(self.channels, (3, 3), dtype=self.dtype, kernel_init=nn.initializers.zeros)(
            nn.swish(h)
        )
        if x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), dtype=self.dtype)(x)
        return x + h


class SpaceTimeMix(nn.Module):
    """Temporal attention across frames; at the lowest resolution also spatial attention within
    each frame and cross-attention from the whole clip to the text tokens."""

    heads: int
    dtype: Any
    lowest: bool
    cross_attention: bool

    @nn.compact
    def __call__(self, h, frames: int, context, context_mask):
        # h [B*S, H, W, C], context [B, Lc, Dt], context_mask [B, Lc] -> [B*S, H, W, C]
        n, height, width, ch = h.shape
        b = n // frames
        attend = lambda: Attention(ch, self.heads, dtype=self.dtype, zero_init=True)  # noqa: E731
        if self.lowest:
            x = attend()(h.reshape(n, height * width, ch))
            h = x.reshape(n, height, width, ch)
            if self.cross_attention:
                x = h.reshape(b, frames * height * width, ch)  # [B, S*H*W, C]
                x = attend()(x, context, key_mask=context_mask)
                h = x.reshape(n, height, width, ch)
        x = h.reshape(b, frames, height, width, ch).transpose(0, 2, 3, 1, 4)
        x = x.reshape(b * height * width, frames, ch)  # [B*H*W, S, C]
        pos = sincos(jnp.arange(frames), ch)  # [S, C]
        x = attend()(x, pos=pos)
        x = x.reshape(b, height, width, frames, ch).transpose(0, 3, 1, 2, 4)
        return x.reshape(n, height, width, ch)


class VideoUNet(nn.Module):
    """v-prediction U-Net over clips, conditioned on images (channel concat), t and text."""

    base_width: int
    channel_mult: tuple[int, ...]
    num_res_blocks: int
    heads: int
    norm_groups: int
    cross_attention: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_t, cond_frames, t, text_emb, text_mask, cond_mask):
        # x_t [B, S, H, W, C], cond_frames [B, S, H, W, Cc], t [B] in [0, 1],
        # text_emb [B, L, Dt], text_mask [B, L] bool, cond_mask [B] bool -> v [B, S, H, W, C] f32
        b, frames, height, width, out_ch = x_t.shape
        emb_dim = 4 * self.base_width
        dense = lambda f: nn.Dense(f, dtype=self.dtype)  # noqa: E731
        block = lambda c: FiLMResBlock(c, self.norm_groups, self.dtype)  # noqa: E731
        mix = lambda lowest: SpaceTimeMix(  # noqa: E731
            self.heads, self.dtype, lowest, self.cross_attention
        )

        temb = sincos(t * 1000.0, self.base_width)  # [B, base_width]
        temb = dense(emb_dim)(nn.swish(dense(emb_dim)(temb)))  # [B, E]

        pooled, context, context_mask = text_condition(self, text_emb, text_mask, cond_mask)
        cond = temb + dense(emb_dim)(pooled)  # [B, E]
        cond = jnp.repeat(cond, frames, axis=0)  # [B*S, E], frame-major within each clip

        h = jnp.concatenate([x_t, cond_frames], axis=-1)  # [B, S, H, W, C+Cc]
        h = h.reshape(b * frames, height, width, -1).astype(self.dtype)  # [B*S, H, W, C+Cc]
        h = nn.Conv(self.base_width, (3, 3), dtype=self.dtype)(h)
        skips = [h]
        levels = len(self.channel_mult)
        for level, mult in enumerate(self.channel_mult):
            lowest = level == levels - 1
            for _ in range(self.num_res_blocks):
                h = block(self.base_width * mult)(h, cond)
                h = mix(lowest)(h, frames, context, context_mask)
                skips.append(h)
            if not lowest:
                h = nn.Conv(h.shape[-1], (3, 3), strides=(2, 2), dtype=self.dtype)(h)
                skips.append(h)

        h = block(h.shape[-1])(h, cond)
        h = mix(True)(h, frames, context, context_mask)
        h = block(h.shape[-1])(h, cond)

        for level, mult in reversed(list(enumerate(self.channel_mult))):
            for _ in range(self.num_res_blocks + 1):
                h = jnp.concatenate([h, skips.pop()], axis=-1)
                h = block(self.base_width * mult)(h, cond)
                h = mix(level == levels - 1)(h, frames, context, context_mask)
            if level > 0:
                n, hh, ww, ch = h.shape
                h = jax.image.resize(h, (n, 2 * hh, 2 * ww, ch), "nearest")
                h = nn.Conv(ch, (3, 3), dtype=self.dtype)(h)

        h = nn.swish(nn.GroupNorm(num_groups=self.norm_groups, dtype=self.dtype)(h))
        h = nn.Conv(out_ch, (3, 3), dtype=self.dtype, kernel_init=nn.initializers.zeros)(h)
        return h.astype(jnp.float32).reshape(b, frames, height, width, out_ch)
