"""A space-time patch transformer denoiser (DiT-style) for the video model.

The same contract as `unet.VideoUNet` (v-prediction over clips, conditioned on images by channel
concatenation, on the diffusion time and on text), built from the matmuls a CPU runs near its
peak: each frame is cut into `patch` patches, every patch of every frame is one token, and a
stack of transformer blocks attends over the whole clip at once (space and time jointly). The
time step and the pooled text condition every block through adaptive LayerNorm (scale, shift);
cross-attention reads the text tokens. Every residual branch and the output layer start at zero,
so the untrained network predicts v = 0.

Positions are fixed sin-cos features of (frame, row, column), so the params depend on neither
the clip length nor the frame size.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from vlp_jax.models.layers import MLP, Attention, film, sincos, text_condition


def clip_positions(frames: int, rows: int, cols: int, dim: int) -> jnp.ndarray:
    """[frames * rows * cols, dim] position features, frame-major then row-major."""
    third = 2 * (dim // 6)
    f, r, c = jnp.meshgrid(jnp.arange(frames), jnp.arange(rows), jnp.arange(cols), indexing="ij")
    parts = [sincos(a.reshape(-1), third) for a in (f, r, c)]
    pos = jnp.concatenate(parts, axis=-1)  # [N, 3 * third]
    return jnp.pad(pos, ((0, 0), (0, dim - pos.shape[-1])))  # [N, dim]


def patchify(x: jnp.ndarray, ph: int, pw: int) -> jnp.ndarray:
    """[B, S, H, W, C] -> [B, S * (H/ph) * (W/pw), ph * pw * C]."""
    b, s, h, w, c = x.shape
    x = x.reshape(b, s, h // ph, ph, w // pw, pw, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, s * (h // ph) * (w // pw), ph * pw * c)


def unpatchify(tokens: jnp.ndarray, s: int, h: int, w: int, ph: int, pw: int) -> jnp.ndarray:
    """Inverse of `patchify`: [B, S * (H/ph) * (W/pw), ph * pw * C] -> [B, S, H, W, C]."""
    b = tokens.shape[0]
    c = tokens.shape[-1] // (ph * pw)
    x = tokens.reshape(b, s, h // ph, w // pw, ph, pw, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, s, h, w, c)


class VideoDiT(nn.Module):
    """v-prediction transformer over clip patches; see the module docstring."""

    width: int
    depth: int
    heads: int
    patch: tuple[int, int]
    mlp_ratio: int = 4
    cross_attention: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_t, cond_frames, t, text_emb, text_mask, cond_mask):
        # x_t [B, S, H, W, C], cond_frames [B, S, H, W, Cc], t [B] in [0, 1],
        # text_emb [B, L, Dt], text_mask [B, L] bool, cond_mask [B] bool -> v [B, S, H, W, C] f32
        b, frames, height, width, out_ch = x_t.shape
        ph, pw = self.patch
        d = self.width
        dense = lambda f, **kw: nn.Dense(f, dtype=self.dtype, **kw)  # noqa: E731

        temb = sincos(t * 1000.0, d)  # [B, D]
        temb = dense(d)(nn.swish(dense(d)(temb)))  # [B, D]
        pooled, context, context_mask = text_condition(self, text_emb, text_mask, cond_mask)
        cond = nn.swish(temb + dense(d)(pooled))  # [B, D]

        x = jnp.concatenate([x_t, cond_frames], axis=-1).astype(self.dtype)  # [B, S, H, W, C+Cc]
        x = dense(d)(patchify(x, ph, pw))  # [B, N, D], N = S * (H/ph) * (W/pw)
        x = x + clip_positions(frames, height // ph, width // pw, d).astype(self.dtype)[None]

        zeros = nn.initializers.zeros
        for _ in range(self.depth):
            mod = dense(4 * d, kernel_init=zeros)(cond)  # [B, 4D]: attention and MLP (scale, shift)
            x = Attention(d, self.heads, dtype=self.dtype, zero_init=True)(
                x, modulation=mod[:, : 2 * d]
            )
            if self.cross_attention:
                x = Attention(d, self.heads, dtype=self.dtype, zero_init=True)(
                    x, context, key_mask=context_mask
                )
            x = MLP(d, self.mlp_ratio, dtype=self.dtype, zero_init=True)(
                x, modulation=mod[:, 2 * d :]
            )
        mod = dense(2 * d, kernel_init=zeros)(cond)  # [B, 2D]
        x = film(nn.LayerNorm(dtype=self.dtype)(x), mod)
        x = dense(ph * pw * out_ch, kernel_init=zeros)(x)  # [B, N, ph*pw*C]
        return unpatchify(x.astype(jnp.float32), frames, height, width, ph, pw)
