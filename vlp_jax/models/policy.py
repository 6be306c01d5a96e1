"""Low-level policies that turn plans into actions of `config.action_dim` dimensions (on the
tabletop, 2-D end-effector motions in metres).

One module family, three kinds (`config.kind`):
  * "goal": goal-conditioned policy pi_c(x_t, x_goal) -> u_t that executes each plan frame
    (LAVA-like: a ResNet-style encoder for the observation, a second one for the goal image,
    tokens fused by transformer layers, MLP head);
  * "inverse": inverse dynamics (x_t, x_{t+1}) -> u_t, the same network with its own params;
  * "language": language-conditioned behaviour cloning (x_t, text) -> u_t, for the LAVA-style
    baseline (long-horizon goal) and the text-only-planner baseline (short-horizon instruction).

Actions are regressed in units of `config.action_scale` metres with a tanh-bounded head, so the
policy can never command more than `action_scale` per axis. Images (observation and goal) are
float32 [B, H, W, C] with C = `layers.channels(config)`: the views it reads, concatenated along
channels.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from vlp_jax.models import layers
from vlp_jax.text import BOS

KINDS = ("goal", "inverse", "language")


# The config keys a policy reads; each experiment's sizes are in `configs/` (models.<name>.model).
# For "language", `vocab_size` is set from the tokenizer before `init`.
CONFIG_KEYS = (
    "kind", "name", "image_size", "action_dim", "action_scale", "mlp_ratio", "dropout",
    "vocab_size", "text_len", "width", "heads", "depth", "text_depth", "stage_channels",
    "blocks_per_stage",
)
OPTIONAL_KEYS = layers.OPTIONAL_KEYS  # keys a config may omit, and what omitting them means


def required_keys(config: ml_collections.ConfigDict) -> set[str]:
    """The dotted keys a policy config must hold; raises ValueError for an unknown kind."""
    if config.get("kind") not in KINDS:
        raise ValueError(f"unknown policy kind {config.get('kind')!r}; expected one of {KINDS}")
    return set(CONFIG_KEYS)


class Policy(nn.Module):
    """(image, goal image or text tokens) -> normalised action in [-1, 1]^action_dim."""

    config: ml_collections.ConfigDict

    @nn.compact
    def __call__(self, images, condition, train: bool = False):
        c = self.config
        if c.kind == "language":
            obs, _ = layers.ImageEncoder(
                c.width,
                tuple(c.stage_channels),
                c.blocks_per_stage,
                channels=layers.channels(c),
                name="obs_encoder",
            )(images)  # [B, N, D]
            text, text_mask = layers.TextEncoder(
                c.vocab_size,
                c.width,
                c.text_depth,
                c.heads,
                c.text_len,
                c.mlp_ratio,
                c.dropout,
                name="text_encoder",
            )(condition, train)  # [B, L, D], [B, L]
            types = self.param("type_embedding", nn.initializers.normal(0.02), (2, c.width))
            x = jnp.concatenate([obs + types[0], text + types[1]], axis=1)  # [B, N + L, D]
            mask = jnp.concatenate([jnp.ones(obs.shape[:2], bool), text_mask], axis=1)
        else:
            # The pusher moves about a pixel per control step at 24x40. Full-resolution convs
            # over the stacked pair and its difference, averaged over the image, see that motion
            # wherever it happens; token encoders that downsample first (one per image, or one
            # over the pair) learned only the zero action in the same budget.
            x = jnp.concatenate(
                [images, condition, 0.5 + 0.5 * (condition - images)], axis=-1
            ) * 2.0 - 1.0  # [B, H, W, 3C]
            for channels in (*c.stage_channels, c.stage_channels[-1]):
                x = nn.relu(nn.Conv(channels, (3, 3))(x))  # [B, H, W, C]
            pooled = x.mean(axis=(1, 2))  # [B, C]
            h = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(pooled))
            return jnp.tanh(nn.Dense(c.action_dim)(h))  # [B, action_dim]
        for _ in range(c.depth):
            x = layers.TransformerBlock(c.width, c.heads, c.mlp_ratio, c.dropout)(
                x, key_mask=mask, train=train
            )
        w = mask[..., None].astype(x.dtype)
        pooled = nn.LayerNorm()((x * w).sum(axis=1) / w.sum(axis=1))  # [B, D]
        h = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(pooled))
        return jnp.tanh(nn.Dense(c.action_dim)(h))  # [B, action_dim]


def _condition_key(config) -> str:
    return "text" if config.kind == "language" else "goal_image"


def _check_inputs(config, images, condition) -> int:
    if config.kind not in KINDS:
        raise ValueError(f"config.kind must be one of {KINDS}, got {config.kind!r}")
    c = layers.channels(config)
    layers.check_images(images, config.image_size, "image", c)
    if config.kind == "language":
        layers.check_tokens(condition, config.text_len, "text")
    else:
        layers.check_images(condition, config.image_size, "goal_image", c)
    return layers.check_batch(image=images, condition=condition)


def init(config, rng) -> dict:
    """Parameters of the policy for `config` (a pytree)."""
    h, w = config.image_size
    images = jnp.zeros((1, h, w, layers.channels(config)), jnp.float32)  # [1, H, W, C]
    if config.kind == "language":
        condition = jnp.full((1, config.text_len), BOS, jnp.int32)  # [1, L]
    else:
        condition = images
    _check_inputs(config, images, condition)
    # One compiled program instead of hundreds of eagerly dispatched ops.
    return jax.jit(lambda r: Policy(config).init(r, images, condition)["params"])(rng)


def loss(params, config, batch, rng, train: bool = True):
    """MSE on normalised actions (action / action_scale, clipped to [-1, 1]).

    batch: image f32 [B, H, W, C] in [0, 1]; goal_image f32 [B, H, W, C] ("goal": the next plan
    frame, "inverse": x_{t+1}) or text int32 [B, L] ("language"); action f32 [B, action_dim] in
    metres. Returns (scalar, metrics).
    """
    cond_key = _condition_key(config)
    layers.check_keys(batch, ("image", cond_key, "action"), f"batch for a {config.kind!r} policy")
    _check_inputs(config, batch["image"], batch[cond_key])
    action = batch["action"]
    if jnp.shape(action) != (jnp.shape(batch["image"])[0], config.action_dim):
        raise ValueError(
            f"action: expected [B, {config.action_dim}], got shape {jnp.shape(action)}"
        )
    pred = Policy(config).apply(
        {"params": params},
        batch["image"],
        batch[cond_key],
        train=train,
        rngs={"dropout": rng} if train else {},
    )  # [B, action_dim]
    target = jnp.clip(action.astype(jnp.float32) / config.action_scale, -1.0, 1.0)
    mse = jnp.mean((pred - target) ** 2)
    metrics = {
        "loss": mse,
        "action_mae_m": jnp.mean(jnp.abs(pred - target)) * config.action_scale,
    }
    return mse, metrics


def act(params, config, image, goal_image_or_tokens) -> jax.Array:
    """Action f32 [M, action_dim] in metres for images [M, H, W, C] f32 and goal images / tokens."""
    _check_inputs(config, image, goal_image_or_tokens)
    pred = Policy(config).apply({"params": params}, image, goal_image_or_tokens)
    return pred * config.action_scale
