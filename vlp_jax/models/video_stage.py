"""What the two stages of the video model share: the config fields and their checks, the
denoiser network chosen by `config.arch` beside the text encoder, and the init, diffusion loss
and DDIM sampler on clips in model space ([-1, 1]).

The stages differ only in their conditioning frames, concatenated to every noisy frame along
channels: `vlp_jax.models.video` (the base stage) conditions on the first frame,
`vlp_jax.models.superres` on the bilinearly upsampled base clip. Their public functions check
inputs and convert pixels; nothing here does. Frames have `layers.channels(config)` channels C
(all views at once), the noise and the prediction too, so the denoiser reads 2C.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections

from vlp_jax import diffusion
from vlp_jax.models import layers
from vlp_jax.models.dit import VideoDiT
from vlp_jax.models.layers import TextEncoder
from vlp_jax.models.unet import VideoUNet

STAGES = ("video", "superres")


# The config keys each stage reads: the shared ones, its denoiser's, its stage's.
COMMON_KEYS = (
    "name", "stage", "text_source", "text.vocab_size", "text.max_len", "text.width", "text.depth",
    "text.heads", "cond_drop", "min_snr_gamma", "logsnr_min", "logsnr_max", "norm_groups",
    "cross_attention", "arch", "residual", "frames", "height", "width", "dtype", "sample_steps",
    "guidance",
)
ARCH_KEYS = {
    "unet": ("base_width", "channel_mult", "num_res_blocks", "heads"),
    "dit": ("dit.width", "dit.depth", "dit.heads", "dit.patch", "dit.mlp_ratio"),
}
STAGE_KEYS = {"video": (), "superres": ("low_height", "low_width")}


def required_keys(c: ml_collections.ConfigDict) -> set[str]:
    """The dotted keys a stage's config must hold (for its `arch` and `stage`)."""
    return set(COMMON_KEYS) | set(ARCH_KEYS.get(c.get("arch"), ())) | set(
        STAGE_KEYS.get(c.get("stage"), ())
    )


def check_config(c: ml_collections.ConfigDict) -> None:
    """Raises ValueError for a config whose sizes the networks cannot take."""
    if c.stage not in STAGES:
        raise ValueError(f"config.stage must be 'video' or 'superres', got {c.stage!r}")
    if c.text_source not in ("action", "goal"):
        raise ValueError(f"config.text_source must be 'action' or 'goal', got {c.text_source!r}")
    if c.dtype not in ("float32", "bfloat16"):
        raise ValueError(f"config.dtype must be 'float32' or 'bfloat16', got {c.dtype!r}")
    if c.arch == "dit":
        ph, pw = c.dit.patch
        if c.height % ph or c.width % pw:
            raise ValueError(
                f"height x width {c.height}x{c.width} must be divisible by the patch {ph}x{pw}"
            )
        if c.dit.width % c.dit.heads or c.dit.width % 2:
            raise ValueError(
                f"dit.width {c.dit.width} must be even and divisible by dit.heads {c.dit.heads}"
            )
        if c.residual and c.stage != "video":
            raise ValueError("residual clips apply to the base stage only")
        return
    if c.arch != "unet":
        raise ValueError(f"config.arch must be 'unet' or 'dit', got {c.arch!r}")
    factor = 2 ** (len(c.channel_mult) - 1)
    if c.height % factor or c.width % factor:
        raise ValueError(
            f"height x width {c.height}x{c.width} must be divisible by {factor} "
            f"for {len(c.channel_mult)} U-Net levels"
        )
    if c.base_width % c.norm_groups or c.base_width % c.heads:
        raise ValueError(
            f"base_width {c.base_width} must be divisible by norm_groups {c.norm_groups} "
            f"and heads {c.heads}"
        )
    if c.stage == "superres" and (c.height, c.width) != (2 * c.low_height, 2 * c.low_width):
        raise ValueError(
            f"superres output {c.height}x{c.width} must be twice the input "
            f"{c.low_height}x{c.low_width}"
        )


def require_stage(config: ml_collections.ConfigDict, stage: str) -> None:
    """Raises ValueError unless `config` was made for `stage`."""
    if config.stage != stage:
        section = "models.video.model" if stage == "video" else "superres"
        raise ValueError(
            f"expected a {stage!r} stage config (an experiment's {section}), got {config.stage!r}"
        )


def networks(config: ml_collections.ConfigDict) -> tuple[TextEncoder, VideoUNet | VideoDiT]:
    """The text encoder and the denoiser of `config`."""
    text = TextEncoder(
        config.text.vocab_size,
        config.text.width,
        config.text.depth,
        config.text.heads,
        config.text.max_len,
    )
    if config.arch == "dit":
        return text, VideoDiT(
            width=config.dit.width,
            depth=config.dit.depth,
            heads=config.dit.heads,
            patch=tuple(config.dit.patch),
            mlp_ratio=config.dit.mlp_ratio,
            cross_attention=config.cross_attention,
            dtype=jnp.dtype(config.dtype),
        )
    unet = VideoUNet(
        base_width=config.base_width,
        channel_mult=tuple(config.channel_mult),
        num_res_blocks=config.num_res_blocks,
        heads=config.heads,
        norm_groups=config.norm_groups,
        cross_attention=config.cross_attention,
        dtype=jnp.dtype(config.dtype),
    )
    return text, unet


def init(config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
    """Float32 params {"text_encoder": ..., "denoiser": ...} of either stage."""
    check_config(config)
    text, unet = networks(config)
    k_text, k_unet = jax.random.split(rng)
    tokens = jnp.ones((1, config.text.max_len), jnp.int32)  # [1, L]
    text_params = jax.jit(text.init)(k_text, tokens)["params"]
    emb, mask = text.apply({"params": text_params}, tokens)
    # Param shapes depend on neither frame count nor frame size, so init traces the smallest clip
    # the network accepts: compiling the initialisers dominates init time on CPU, and equal
    # architectures then share one compiled init.
    if config.arch == "dit":
        side_h, side_w = config.dit.patch
    else:
        side_h = side_w = 2 ** (len(config.channel_mult) - 1)
    # [1, S=1, side_h, side_w, C]: the input and output convolutions depend on C.
    x = jnp.zeros((1, 1, side_h, side_w, layers.channels(config)), jnp.float32)
    t = jnp.zeros((1,), jnp.float32)
    net_params = jax.jit(unet.init)(k_unet, x, x, t, emb, mask, jnp.ones((1,), bool))["params"]
    return {"text_encoder": text_params, "denoiser": net_params}


def loss(params, config, x0, cond_frames, text, rng, train: bool, weight=None):
    """v-prediction loss -> (scalar, metrics dict) of x0 and cond_frames [B, S, H, W, C] in
    [-1, 1] with text int32 [B, L]; with train=True the text is dropped with probability
    config.cond_drop. `weight` (broadcastable to x0) weighs each element's squared error."""
    text_enc, unet = networks(config)
    k_t, k_noise, k_drop, k_dropout = jax.random.split(rng, 4)
    b = x0.shape[0]
    # Stratified t (one draw per 1/B slice) lowers the variance of the batch loss.
    t = jnp.mod(jax.random.uniform(k_t, ()) + jnp.arange(b) / b, 1.0)  # [B]
    noise = jax.random.normal(k_noise, x0.shape, jnp.float32)  # [B, S, H, W, C]
    x_t = diffusion.q_sample(x0, t, noise, config.logsnr_min, config.logsnr_max)
    if train:
        cond_mask = jax.random.uniform(k_drop, (b,)) >= config.cond_drop  # [B]
    else:
        cond_mask = jnp.ones((b,), bool)
    emb, mask = text_enc.apply(
        {"params": params["text_encoder"]}, text, train=train, rngs={"dropout": k_dropout}
    )
    v = unet.apply({"params": params["denoiser"]}, x_t, cond_frames, t, emb, mask, cond_mask)
    value, mse = diffusion.v_loss(
        v, x0, noise, t, config.min_snr_gamma, config.logsnr_min, config.logsnr_max, weight
    )
    return value, {"loss": value, "v_mse": mse.mean(), "cond_rate": cond_mask.mean()}


def sample(params, config, rng, cond_frames, text, num_steps: int, guidance: float):
    """DDIM with classifier-free guidance: cond_frames [N, S, H, W, C] in [-1, 1], text int32
    [N, L] -> x0 [N, S, H, W, C] in model space."""
    text_enc, unet = networks(config)
    emb, mask = text_enc.apply({"params": params["text_encoder"]}, text)  # once, not per step
    n = cond_frames.shape[0]

    def denoise_fn(x_t, t, cond_mask):
        # x_t [R*N, ...]: R = 2 with guidance (cond rows, then uncond rows), else 1.
        reps = x_t.shape[0] // n
        tile = lambda a: jnp.tile(a, (reps,) + (1,) * (a.ndim - 1))  # noqa: E731
        return unet.apply(
            {"params": params["denoiser"]},
            x_t,
            tile(cond_frames),
            t,
            tile(emb),
            tile(mask),
            cond_mask,
        )

    k_noise, k_steps = jax.random.split(rng)
    x_T = jax.random.normal(k_noise, cond_frames.shape, jnp.float32)  # [N, S, H, W, C]
    x0 = diffusion.ddim_sample(
        denoise_fn,
        x_T,
        k_steps,
        num_steps,
        guidance,
        logsnr_min=config.logsnr_min,
        logsnr_max=config.logsnr_max,
    )
    return x0
