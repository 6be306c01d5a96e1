"""Clip quality metrics: PSNR and SSIM of generated clips against true ones, both in [0, 1].

Clips are [..., S, H, W, C] with C = 3 per view (a multi-view scene's views concatenated on
channels); both metrics average over every channel of every view."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _check_pair(a, b) -> None:
    if a.shape != b.shape:
        raise ValueError(f"clips must have equal shapes, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.ndim < 4 or a.shape[-1] % 3 or not a.shape[-1]:
        raise ValueError(f"expected clips [..., S, H, W, 3V] (3 per view), got {tuple(a.shape)}")
    for x in (a, b):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"clips must be float in [0, 1], got dtype {x.dtype}")


def psnr(a, b) -> jnp.ndarray:
    """Peak signal-to-noise ratio in dB of clips [..., S, H, W, C] in [0, 1] -> [...].

    The MSE is taken over the whole clip and floored at 1e-10 (identical clips give 100 dB).
    """
    _check_pair(a, b)
    mse = jnp.mean(jnp.square(a.astype(jnp.float32) - b.astype(jnp.float32)), axis=(-4, -3, -2, -1))
    return 10.0 * jnp.log10(1.0 / jnp.maximum(mse, 1e-10))


def ssim(a, b, filter_size: int = 11, filter_sigma: float = 1.5) -> jnp.ndarray:
    """Structural similarity of clips [..., S, H, W, C] in [0, 1] -> [...].

    Gaussian-window SSIM (Wang et al., 2004; constants K1 = 0.01, K2 = 0.03), computed per
    frame and channel over valid windows, then averaged over the clip.
    """
    _check_pair(a, b)
    height, width, channels = a.shape[-3:]
    if filter_size > min(height, width):
        raise ValueError(f"filter_size {filter_size} exceeds the frame size {height}x{width}")
    lead = a.shape[:-4]  # clip axes: everything before [S, H, W, 3]
    coords = jnp.arange(filter_size, dtype=jnp.float32) - (filter_size - 1) / 2
    g = jnp.exp(-0.5 * jnp.square(coords / filter_sigma))
    g = g / g.sum()
    kernel = (g[:, None] * g[None, :])[:, :, None, None]  # [k, k, 1, 1]

    def blur(x):  # [..., H, W, C] -> [M*C, H', W', 1], every channel of every frame alone
        x = jnp.moveaxis(x.reshape((-1, height, width, channels)), -1, 1)
        x = x.reshape(-1, height, width, 1)
        return jax.lax.conv_general_dilated(
            x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )

    a = a.astype(jnp.float32)
    b = b.astype(jnp.float32)
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    ssim_map = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / (
        (mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)
    )  # [M*3, H', W', 1]
    per_clip = ssim_map.reshape(lead + (-1,))  # frames, channels and pixels of each clip
    return per_clip.mean(axis=-1)
