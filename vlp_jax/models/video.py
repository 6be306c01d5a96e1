"""The video model f(x, a) -> x_{1:S}: text- and first-frame-conditioned video diffusion.

The public functions of the base stage: `required_keys`, `init`, `loss`, `sample`, and
`flops_per_sample` (either stage). The first frame is concatenated to every noisy frame along
channels; the denoiser is the space-time U-Net of `vlp_jax.models.unet`, or for the `cpu` config
the patch transformer of `vlp_jax.models.dit` (config.arch), same contract. The 2x
super-resolution stage is `vlp_jax.models.superres`; what the stages share is
`vlp_jax.models.video_stage`. Networks predict v (see `vlp_jax.diffusion`); pixels are in
[-1, 1] inside, [0, 1] at the public functions. Frames have C = `layers.channels(config)`
channels (3 per camera view, default 3): a multi-view scene generates all its views at once,
concatenated along channels, as in the paper.

Params are a plain pytree {"text_encoder": ..., "denoiser": ...}, float32; compute runs in
`config.dtype`. Text is only ever dropped as a whole (cond_mask False -> learned null text), so
classifier-free guidance never removes the image conditioning. Nothing here assumes the text is
short: the UniPi baseline sets `config.text_source = "goal"` and feeds long-horizon goals.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections

from vlp_jax.flops import compiled_flops
from vlp_jax.models import layers, video_stage
from vlp_jax.models.layers import check_batch, check_clips, check_images, check_keys, check_tokens

# Keys a config may omit, and what omitting them means. `residual_threshold` (residual clips
# only): a sampled pixel whose residual from the first frame is below it on all three channels
# of its view ([-1, 1] units; a block moving onto the board's grey is a residual of about 1) is
# the first frame's pixel: what the model leaves alone stays exactly put instead of drifting
# into speckle. `moving_weight` w: in the loss, a pixel that changes from the first frame (by more
# than MOVING_RESIDUAL on some channel, in [-1, 1] units) weighs 1 + w, the rest 1: the pusher
# and the pushed block are ~2% of a clip's pixels, so with w = 0 the loss is mostly the board.
OPTIONAL_KEYS = layers.OPTIONAL_KEYS | {"residual_threshold": 0.0, "moving_weight": 0.0}
MOVING_RESIDUAL = 0.1


def required_keys(config: ml_collections.ConfigDict) -> set[str]:
    """The dotted config keys the base stage reads (its architecture's among them); the sizes of
    each experiment are in `configs/`."""
    return video_stage.required_keys(config)


def init(config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
    """Float32 params {"text_encoder": ..., "denoiser": ...} of the base video model."""
    video_stage.require_stage(config, "video")
    return video_stage.init(config, rng)


def loss(params, config, batch, rng, train: bool = True):
    """Diffusion loss of the base stage -> (scalar, metrics dict).

    batch: "first_frame" f32 [B, H, W, C] in [0, 1], "clip" f32 [B, S, H, W, C] in [0, 1] (the
    S frames after the first), "text" int32 [B, L]. With train=True the text is dropped (null
    text) with probability config.cond_drop.
    """
    video_stage.require_stage(config, "video")
    check_keys(batch, ("first_frame", "clip", "text"))
    first, clip, text = batch["first_frame"], batch["clip"], batch["text"]
    size, c = (config.height, config.width), layers.channels(config)
    check_images(first, size, "first_frame", c)
    check_clips(clip, config.frames, size, "clip", c)
    check_tokens(text, config.text.max_len, "text")
    check_batch(first_frame=first, clip=clip, text=text)
    x0 = _to_model_space(config, clip, first)  # [B, S, H, W, C]
    cond = jnp.broadcast_to((first.astype(jnp.float32) * 2.0 - 1.0)[:, None], x0.shape)
    weight = None
    moving_weight = float(config.get("moving_weight", OPTIONAL_KEYS["moving_weight"]))
    if moving_weight < 0:
        raise ValueError(f"config.moving_weight must be >= 0, got {moving_weight}")
    if moving_weight > 0:
        change = jnp.abs(clip.astype(jnp.float32) - first.astype(jnp.float32)[:, None]) * 2.0
        views = change.reshape(change.shape[:-1] + (c // 3, 3)).max(-1)  # [B, S, H, W, V]
        moving = jnp.repeat(views > MOVING_RESIDUAL, 3, axis=-1)  # each view decides alone
        weight = 1.0 + moving_weight * moving
    return video_stage.loss(params, config, x0, cond, text, rng, train, weight)


def sample(params, config, rng, first_frames, text_tokens, num_steps: int, guidance: float):
    """DDIM-sample clips f32 [N, S, H, W, C] in [0, 1] following first_frames f32 [N, H, W, C].

    text_tokens int32 [N, L]. Deterministic for a key; jit-able with config and num_steps static
    (close over them); guidance 1.0 is a conditional-only sampler, > 1 is classifier-free
    guidance with both passes in one batched call.
    """
    video_stage.require_stage(config, "video")
    s, h, w, c = config.frames, config.height, config.width, layers.channels(config)
    check_images(first_frames, (h, w), "first_frames", c)
    check_tokens(text_tokens, config.text.max_len, "text_tokens")
    n = check_batch(first_frames=first_frames, text_tokens=text_tokens)
    cond = (first_frames.astype(jnp.float32) * 2.0 - 1.0)[:, None]  # [N, 1, H, W, C]
    cond = jnp.broadcast_to(cond, (n, s, h, w, c))  # [N, S, H, W, C]
    x0 = video_stage.sample(params, config, rng, cond, text_tokens, num_steps, guidance)
    return _from_model_space(config, x0, first_frames)


def _to_model_space(config, clip, first):
    """clip [B, S, H, W, C], first [B, H, W, C] in [0, 1] -> the diffused x0 [B, S, H, W, C]."""
    x0 = clip.astype(jnp.float32) * 2.0 - 1.0
    if config.residual:  # the difference from the first frame, in the same [-1, 1] units
        x0 = x0 - (first.astype(jnp.float32) * 2.0 - 1.0)[:, None]
    return x0


def _from_model_space(config, x0, first):
    """Inverse of `_to_model_space`, clipped to [0, 1] (residuals below `residual_threshold`
    dropped)."""
    if config.residual:
        threshold = float(config.get("residual_threshold", OPTIONAL_KEYS["residual_threshold"]))
        if threshold > 0:
            views = x0.reshape(*x0.shape[:-1], -1, 3)  # [N, S, H, W, V, 3]: each view alone
            moved = jnp.max(jnp.abs(views), axis=-1, keepdims=True) >= threshold
            x0 = jnp.where(moved, views, 0.0).reshape(x0.shape)
        x0 = x0 + (first.astype(jnp.float32) * 2.0 - 1.0)[:, None]
    return jnp.clip((x0 + 1.0) * 0.5, 0.0, 1.0)


def flops_per_sample(config: ml_collections.ConfigDict) -> float:
    """Compiled FLOPs of one denoiser forward pass (one denoising step) for one clip, either stage.

    The text encoder runs once per sample, not per step, and is not counted.
    """
    _, unet = video_stage.networks(config)
    params = jax.eval_shape(lambda: video_stage.init(config, jax.random.key(0)))
    f32 = jnp.float32
    clip = (1, config.frames, config.height, config.width, layers.channels(config))
    x = jax.ShapeDtypeStruct(clip, f32)  # [1, S, H, W, C], the noisy clip and its conditioning
    emb = jax.ShapeDtypeStruct((1, config.text.max_len, config.text.width), f32)
    compiled = (
        jax.jit(unet.apply)
        .lower(
            {"params": params["denoiser"]},
            x,
            x,
            jax.ShapeDtypeStruct((1,), f32),
            emb,
            jax.ShapeDtypeStruct((1, config.text.max_len), bool),
            jax.ShapeDtypeStruct((1,), bool),
        )
        .compile()
    )
    return compiled_flops(compiled)
