"""The video model f(x, a) -> x_{1:S}: text- and first-frame-conditioned video diffusion.

The public functions of the base stage: `video_config`, `init`, `loss`, `sample`, and
`flops_per_sample` (either stage). The first frame is concatenated to every noisy frame along
channels; the denoiser is the space-time U-Net of `vlp_jax.models.unet`, or for the `cpu` config
the patch transformer of `vlp_jax.models.dit` (config.arch), same contract. The 2x
super-resolution stage is `vlp_jax.models.superres`; what the stages share is
`vlp_jax.models.video_stage`. Networks predict v (see `vlp_jax.diffusion`); pixels are in
[-1, 1] inside, [0, 1] at the public functions.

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
from vlp_jax.models import video_stage
from vlp_jax.models.layers import check_batch, check_clips, check_images, check_keys, check_tokens

CONFIG_NAMES = ("tiny", "cpu", "small", "paper")


def video_config(name: str) -> ml_collections.ConfigDict:
    """Base-stage config: S frames after the first, at height x width.

    tiny:  CPU tests, 4 frames at 24x40, float32.
    cpu:   the shipped `cpu` bundle (2 CPU cores): a patch transformer (4x4 patches, width 192,
           depth 4), residual clips, 8 DDIM steps; sized by `python -m train.bench --config cpu`.
    small: one GPU, 8 frames at 24x40, base width 64, bfloat16 compute.
    paper: the paper's clip length, 16 frames at 24x40 (super-resolved to 48x80 by the
           `superres.superres_config("paper")` stage), base width 128.
    """
    c = video_stage.base_config(name, "video")
    if name == "tiny":
        c.frames, c.height, c.width = 4, 24, 40
        c.base_width, c.channel_mult, c.num_res_blocks, c.heads = 16, (1, 2), 1, 2
        c.text.width, c.text.depth, c.text.heads = 32, 1, 2
        c.dtype = "float32"
        c.sample_steps, c.guidance = 16, 2.0
    elif name == "cpu":
        c.frames, c.height, c.width = 4, 24, 40
        c.arch, c.residual = "dit", True
        c.dit = ml_collections.ConfigDict(
            dict(width=192, depth=4, heads=4, patch=(4, 4), mlp_ratio=4)
        )
        c.text.width, c.text.depth, c.text.heads = 64, 1, 2
        c.dtype = "float32"  # bfloat16 is not faster through XLA on a CPU
        c.sample_steps, c.guidance = 8, 2.0
    elif name == "small":
        c.frames, c.height, c.width = 8, 24, 40
        c.base_width, c.channel_mult, c.num_res_blocks, c.heads = 64, (1, 2, 3), 2, 4
        c.text.width, c.text.depth, c.text.heads = 128, 2, 4
        c.dtype = "bfloat16"
        c.sample_steps, c.guidance = 32, 3.0
    elif name == "paper":
        c.frames, c.height, c.width = 16, 24, 40
        c.base_width, c.channel_mult, c.num_res_blocks, c.heads = 128, (1, 2, 4), 3, 8
        c.text.width, c.text.depth, c.text.heads = 256, 4, 8
        c.dtype = "bfloat16"
        c.sample_steps, c.guidance = 64, 5.0  # the paper's DDIM steps and CFG scale
    else:
        raise ValueError(f"unknown video config {name!r}; expected one of {CONFIG_NAMES}")
    video_stage.check_config(c)
    return c


def init(config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
    """Float32 params {"text_encoder": ..., "denoiser": ...} of the base video model."""
    video_stage.require_stage(config, "video")
    return video_stage.init(config, rng)


def loss(params, config, batch, rng, train: bool = True):
    """Diffusion loss of the base stage -> (scalar, metrics dict).

    batch: "first_frame" f32 [B, H, W, 3] in [0, 1], "clip" f32 [B, S, H, W, 3] in [0, 1] (the
    S frames after the first), "text" int32 [B, L]. With train=True the text is dropped (null
    text) with probability config.cond_drop.
    """
    video_stage.require_stage(config, "video")
    check_keys(batch, ("first_frame", "clip", "text"))
    first, clip, text = batch["first_frame"], batch["clip"], batch["text"]
    size = (config.height, config.width)
    check_images(first, size, "first_frame")
    check_clips(clip, config.frames, size, "clip")
    check_tokens(text, config.text.max_len, "text")
    check_batch(first_frame=first, clip=clip, text=text)
    x0 = _to_model_space(config, clip, first)  # [B, S, H, W, 3]
    cond = jnp.broadcast_to((first.astype(jnp.float32) * 2.0 - 1.0)[:, None], x0.shape)
    return video_stage.loss(params, config, x0, cond, text, rng, train)


def sample(params, config, rng, first_frames, text_tokens, num_steps: int, guidance: float):
    """DDIM-sample clips f32 [N, S, H, W, 3] in [0, 1] following first_frames f32 [N, H, W, 3].

    text_tokens int32 [N, L]. Deterministic for a key; jit-able with config and num_steps static
    (close over them); guidance 1.0 is a conditional-only sampler, > 1 is classifier-free
    guidance with both passes in one batched call.
    """
    video_stage.require_stage(config, "video")
    s, h, w = config.frames, config.height, config.width
    check_images(first_frames, (h, w), "first_frames")
    check_tokens(text_tokens, config.text.max_len, "text_tokens")
    n = check_batch(first_frames=first_frames, text_tokens=text_tokens)
    cond = (first_frames.astype(jnp.float32) * 2.0 - 1.0)[:, None]  # [N, 1, H, W, 3]
    cond = jnp.broadcast_to(cond, (n, s, h, w, 3))  # [N, S, H, W, 3]
    x0 = video_stage.sample(params, config, rng, cond, text_tokens, num_steps, guidance)
    return _from_model_space(config, x0, first_frames)


def _to_model_space(config, clip, first):
    """clip [B, S, H, W, 3], first [B, H, W, 3] in [0, 1] -> the diffused x0 [B, S, H, W, 3]."""
    x0 = clip.astype(jnp.float32) * 2.0 - 1.0
    if config.residual:  # the difference from the first frame, in the same [-1, 1] units
        x0 = x0 - (first.astype(jnp.float32) * 2.0 - 1.0)[:, None]
    return x0


def _from_model_space(config, x0, first):
    """Inverse of `_to_model_space`, clipped to [0, 1]."""
    if config.residual:
        x0 = x0 + (first.astype(jnp.float32) * 2.0 - 1.0)[:, None]
    return jnp.clip((x0 + 1.0) * 0.5, 0.0, 1.0)


def flops_per_sample(config: ml_collections.ConfigDict) -> float:
    """Compiled FLOPs of one denoiser forward pass (one denoising step) for one clip, either stage.

    The text encoder runs once per sample, not per step, and is not counted.
    """
    _, unet = video_stage.networks(config)
    params = jax.eval_shape(lambda: video_stage.init(config, jax.random.key(0)))
    f32 = jnp.float32
    x = jax.ShapeDtypeStruct((1, config.frames, config.height, config.width, 3), f32)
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
