"""The 2x super-resolution stage of the video model: low_height x low_width clips -> 2x clips.

The same network as the base stage (`vlp_jax.models.video_stage`), conditioned on the
bilinearly upsampled low-resolution clip (concatenated to every noisy frame along channels)
instead of the first frame, and on the text. Same sampler contract as `video.sample`; its FLOPs
come from `video.flops_per_sample` like the base stage's. Clips have C = `layers.channels(config)`
channels at both resolutions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections

from vlp_jax.models import layers, video_stage
from vlp_jax.models.layers import check_batch, check_clips, check_keys, check_tokens


def sr_init(config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
    """Float32 params of the super-resolution stage."""
    video_stage.require_stage(config, "superres")
    return video_stage.init(config, rng)


def sr_loss(params, config, batch, rng, train: bool = True):
    """Diffusion loss of the super-resolution stage -> (scalar, metrics dict).

    batch: "low_clip" f32 [B, S, h, w, C] in [0, 1] (h, w = config.low_height, low_width),
    "clip" f32 [B, S, H, W, C] in [0, 1] (the same frames at 2x), "text" int32 [B, L].
    """
    video_stage.require_stage(config, "superres")
    check_keys(batch, ("low_clip", "clip", "text"))
    low, clip, text = batch["low_clip"], batch["clip"], batch["text"]
    c = layers.channels(config)
    check_clips(low, config.frames, (config.low_height, config.low_width), "low_clip", c)
    check_clips(clip, config.frames, (config.height, config.width), "clip", c)
    check_tokens(text, config.text.max_len, "text")
    check_batch(low_clip=low, clip=clip, text=text)
    x0 = clip.astype(jnp.float32) * 2.0 - 1.0  # [B, S, H, W, C]
    return video_stage.loss(params, config, x0, _upsample(low, config), text, rng, train)


def sr_sample(params, config, rng, low_clips, text_tokens, num_steps: int, guidance: float):
    """Super-resolve low_clips f32 [N, S, h, w, C] in [0, 1] -> f32 [N, S, 2h, 2w, C] in [0, 1].

    Same sampler contract as `video.sample`.
    """
    video_stage.require_stage(config, "superres")
    low_size = (config.low_height, config.low_width)
    check_clips(low_clips, config.frames, low_size, "low_clips", layers.channels(config))
    check_tokens(text_tokens, config.text.max_len, "text_tokens")
    check_batch(low_clips=low_clips, text_tokens=text_tokens)
    cond = _upsample(low_clips, config)  # [N, S, H, W, C]
    x0 = video_stage.sample(params, config, rng, cond, text_tokens, num_steps, guidance)
    return jnp.clip((x0 + 1.0) * 0.5, 0.0, 1.0)


def _upsample(low_clips, config):
    # [B, S, h, w, C] in [0, 1] -> [B, S, H, W, C] in [-1, 1]
    shape = low_clips.shape[:2] + (config.height, config.width, low_clips.shape[-1])
    return jax.image.resize(low_clips.astype(jnp.float32), shape, "bilinear") * 2.0 - 1.0
