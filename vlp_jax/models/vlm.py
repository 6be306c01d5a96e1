"""The VLM of Video Language Planning: policy pi(x, g) -> short text action, value H(x, g).

One backbone encodes the current image (ImageEncoder tokens) and the long-horizon goal
(TextEncoder tokens) and fuses them with a few transformer layers. Two heads read the fused
tokens:
  * an autoregressive text decoder (causal self-attention + cross-attention), trained with teacher
    forcing to output the short-horizon instruction active at that step (the policy);
  * a value head regressing steps-to-go / `value_scale` (the planner ranks by its negation).

Public functions take float32 images [B, H, W, C] in [0, 1] (C = `layers.channels(config)`: the
views it reads, concatenated along channels; for a multi-view scene the top and side views, the
first channels of the frame, which `vlp_jax.bundle` hands it) and int32 tokens from
`vlp_jax.text.Tokenizer`, and are pure, so the planner can jit and vmap through them.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax

from vlp_jax.flops import compiled_flops
from vlp_jax.models import layers
from vlp_jax.text import BOS, EOS, PAD, UNK

# Ids the decoder may never emit.
_FORBIDDEN_OUTPUTS = (PAD, BOS, UNK)


# The config keys the VLM reads; each experiment's sizes are in `configs/` (models.vlm.model).
# `vocab_size` is set from the tokenizer before `init`.
CONFIG_KEYS = (
    "name", "vocab_size", "image_size", "goal_len", "action_len", "mlp_ratio", "dropout",
    "value_scale", "value_loss_weight", "width", "heads", "text_depth", "fusion_depth",
    "decoder_depth", "stage_channels", "blocks_per_stage",
)
OPTIONAL_KEYS = layers.OPTIONAL_KEYS  # keys a config may omit, and what omitting them means


def required_keys(config: ml_collections.ConfigDict) -> set[str]:
    """The dotted keys a VLM config must hold."""
    del config
    return set(CONFIG_KEYS)


class VLM(nn.Module):
    """Backbone + text decoder + value head; see the module docstring."""

    config: ml_collections.ConfigDict

    def setup(self):
        c = self.config
        self.image_encoder = layers.ImageEncoder(
            c.width, tuple(c.stage_channels), c.blocks_per_stage, channels=layers.channels(c)
        )
        self.goal_encoder = layers.TextEncoder(
            c.vocab_size, c.width, c.text_depth, c.heads, c.goal_len, c.mlp_ratio, c.dropout
        )
        # Tells the fusion layers which tokens are image and which are text.
        self.type_embedding = self.param(
            "type_embedding", nn.initializers.normal(0.02), (2, c.width)
        )
        self.fusion = [
            layers.TransformerBlock(c.width, c.heads, c.mlp_ratio, c.dropout)
            for _ in range(c.fusion_depth)
        ]
        self.fusion_norm = nn.LayerNorm()
        self.action_embedding = nn.Embed(c.vocab_size, c.width)
        self.action_pos = self.param(
            "action_pos_embedding", nn.initializers.normal(0.02), (c.action_len, c.width)
        )
        self.decoder = [
            layers.TransformerBlock(c.width, c.heads, c.mlp_ratio, c.dropout)
            for _ in range(c.decoder_depth)
        ]
        self.decoder_norm = nn.LayerNorm()
        self.logits_head = nn.Dense(c.vocab_size)
        self.value_hidden = nn.Dense(c.width)
        self.value_out = nn.Dense(1)

    def encode(self, images, goal_tokens, train: bool = False):
        """images [B, H, W, C] f32, goal [B, Lg] -> fused [B, N, D], mask [B, N] bool."""
        img_tokens, _ = self.image_encoder(images)  # [B, h*w, D]
        goal_emb, goal_mask = self.goal_encoder(goal_tokens, train)  # [B, Lg, D], [B, Lg]
        x = jnp.concatenate(
            [img_tokens + self.type_embedding[0], goal_emb + self.type_embedding[1]], axis=1
        )  # [B, N, D]
        mask = jnp.concatenate([jnp.ones(img_tokens.shape[:2], bool), goal_mask], axis=1)  # [B, N]
        for block in self.fusion:
            x = block(x, key_mask=mask, train=train)
        return self.fusion_norm(x), mask

    def action_logits(self, fused, fused_mask, action_in, train: bool = False):
        """Teacher-forced / buffered decoder: action_in [B, L] -> logits [B, L, V]; causal."""
        x = self.action_embedding(action_in) + self.action_pos[None, : action_in.shape[1]]
        for block in self.decoder:
            x = block(x, context=fused, context_mask=fused_mask, causal=True, train=train)
        return self.logits_head(self.decoder_norm(x))

    def value(self, fused, fused_mask):
        """Normalised steps-to-go [B] from the masked mean of the fused tokens."""
        w = fused_mask[..., None].astype(fused.dtype)  # [B, N, 1]
        pooled = (fused * w).sum(axis=1) / jnp.maximum(w.sum(axis=1), 1.0)  # [B, D]
        return self.value_out(nn.gelu(self.value_hidden(pooled)))[:, 0]

    def __call__(self, images, goal_tokens, action_in, train: bool = False):
        fused, mask = self.encode(images, goal_tokens, train)
        return self.action_logits(fused, mask, action_in, train), self.value(fused, mask)


def _check_config(config) -> None:
    if config.vocab_size <= max(EOS, UNK):
        raise ValueError(f"config.vocab_size must exceed the special ids, got {config.vocab_size}")
    if config.width % config.heads:
        raise ValueError(f"config.width {config.width} not divisible by heads {config.heads}")


def _check_inputs(config, images, goal_tokens) -> int:
    layers.check_images(images, config.image_size, "images", layers.channels(config))
    layers.check_tokens(goal_tokens, config.goal_len, "goal_tokens")
    return layers.check_batch(images=images, goal_tokens=goal_tokens)


def init(config, rng) -> dict:
    """Parameters of the VLM for `config` (a pytree)."""
    _check_config(config)
    h, w = config.image_size
    images = jnp.zeros((1, h, w, layers.channels(config)), jnp.float32)  # [1, H, W, C]
    goal = jnp.full((1, config.goal_len), BOS, jnp.int32)  # [1, Lg]
    action = jnp.full((1, config.action_len), BOS, jnp.int32)  # [1, La]
    # One compiled program instead of hundreds of eagerly dispatched ops.
    return jax.jit(lambda r: VLM(config).init(r, images, goal, action)["params"])(rng)


def loss(params, config, batch, rng, train: bool = True):
    """Token cross-entropy (teacher forcing) + value_loss_weight * MSE on steps_to_go/value_scale.

    batch: image f32 [B, H, W, C] in [0, 1], goal int32 [B, Lg], action_text int32 [B, La]
    (BOS ... EOS PAD), steps_to_go f32 [B]. Returns (scalar, metrics).
    """
    layers.check_keys(batch, ("image", "goal", "action_text", "steps_to_go"))
    _check_inputs(config, batch["image"], batch["goal"])
    layers.check_tokens(batch["action_text"], config.action_len, "action_text")
    if jnp.ndim(batch["steps_to_go"]) != 1:
        raise ValueError(f"steps_to_go: expected [B], got shape {jnp.shape(batch['steps_to_go'])}")
    layers.check_batch(
        image=batch["image"], action_text=batch["action_text"], steps=batch["steps_to_go"]
    )
    if batch["action_text"].shape[1] < 2:
        raise ValueError("action_text needs at least BOS and EOS (length >= 2)")

    action = batch["action_text"]
    action_in, target = action[:, :-1], action[:, 1:]  # [B, La-1] each
    logits, value = VLM(config).apply(
        {"params": params},
        batch["image"],
        batch["goal"],
        action_in,
        train=train,
        rngs={"dropout": rng} if train else {},
    )  # [B, La-1, V], [B]
    weight = (target != PAD).astype(jnp.float32)  # [B, La-1]; EOS is a target, PAD is not
    ce = optax.softmax_cross_entropy_with_integer_labels(logits.astype(jnp.float32), target)
    text_loss = (ce * weight).sum() / jnp.maximum(weight.sum(), 1.0)
    value_target = batch["steps_to_go"].astype(jnp.float32) / config.value_scale  # [B]
    value_loss = jnp.mean((value - value_target) ** 2)
    total = text_loss + config.value_loss_weight * value_loss
    correct = (logits.argmax(-1) == target).astype(jnp.float32) * weight
    metrics = {
        "loss": total,
        "text_loss": text_loss,
        "value_loss": value_loss,
        "teacher_forced_token_accuracy": correct.sum() / jnp.maximum(weight.sum(), 1.0),
        "value_mae_steps": jnp.mean(jnp.abs(value - value_target)) * config.value_scale,
    }
    return total, metrics


def sample_actions(params, config, rng, images, goal_tokens, temperature: float, max_len: int):
    """Samples one short text action per (image, goal): int32 [M, max_len].

    Rows are BOS, tokens, EOS, then PAD; a row that has not ended by the last position gets EOS
    there, so every row decodes like a tokenizer output. temperature 0 is greedy decoding
    (independent of `rng`); the result is deterministic for a given `rng`. `max_len` is static
    (at most config.action_len); the decoding loop is a `lax.scan` and the whole call jits.
    """
    m = _check_inputs(config, images, goal_tokens)
    if not 2 <= max_len <= config.action_len:
        raise ValueError(f"max_len must be in [2, {config.action_len}], got {max_len}")
    model = VLM(config)
    variables = {"params": params}
    fused, fused_mask = model.apply(variables, images, goal_tokens, method=VLM.encode)
    forbidden = jnp.zeros((config.vocab_size,), bool).at[jnp.array(_FORBIDDEN_OUTPUTS)].set(True)
    temperature = jnp.asarray(temperature, jnp.float32)

    def step(carry, xs):
        tokens, done = carry  # [M, max_len], [M]
        t, key = xs
        logits = model.apply(variables, fused, fused_mask, tokens, method=VLM.action_logits)
        logits = jnp.where(forbidden, -jnp.inf, logits[:, t].astype(jnp.float32))  # [M, V]
        greedy = jnp.argmax(logits, axis=-1)
        sampled = jax.random.categorical(key, logits / jnp.maximum(temperature, 1e-6), axis=-1)
        nxt = jnp.where(temperature > 0, sampled, greedy).astype(jnp.int32)  # [M]
        nxt = jnp.where(t + 1 == max_len - 1, EOS, nxt)  # last slot: end unfinished rows
        nxt = jnp.where(done, PAD, nxt)
        tokens = tokens.at[:, t + 1].set(nxt)
        return (tokens, done | (nxt == EOS)), None

    tokens = jnp.full((m, max_len), PAD, jnp.int32).at[:, 0].set(BOS)  # [M, max_len]
    steps = jnp.arange(max_len - 1)
    keys = jax.random.split(rng, max_len - 1)
    (tokens, _), _ = jax.lax.scan(step, (tokens, jnp.zeros((m,), bool)), (steps, keys))
    return tokens


def predict_steps_to_go(params, config, images, goal_tokens):
    """Predicted steps-to-go f32 [M] (in steps); the planner's value is its negation."""
    _check_inputs(config, images, goal_tokens)
    model = VLM(config)
    variables = {"params": params}
    fused, mask = model.apply(variables, images, goal_tokens, method=VLM.encode)
    return model.apply(variables, fused, mask, method=VLM.value) * config.value_scale


def _canonical(tokens, length: int):
    """int tokens [B, L] -> [B, length]: everything after the first EOS set to PAD, then padded."""
    tokens = jnp.asarray(tokens)
    after_eos = jnp.cumsum(tokens == EOS, axis=1) - (tokens == EOS) > 0  # [B, L]
    tokens = jnp.where(after_eos, PAD, tokens)
    if tokens.shape[1] < length:
        tokens = jnp.pad(tokens, ((0, 0), (0, length - tokens.shape[1])), constant_values=PAD)
    return tokens[:, :length]


def _aligned(predicted, labels):
    predicted, labels = jnp.asarray(predicted), jnp.asarray(labels)
    if predicted.ndim != 2 or labels.ndim != 2 or predicted.shape[0] != labels.shape[0]:
        raise ValueError(
            f"expected predicted and label tokens [B, L] with equal B, "
            f"got {predicted.shape} and {labels.shape}"
        )
    length = max(predicted.shape[1], labels.shape[1])
    return _canonical(predicted, length), _canonical(labels, length)


def exact_match(predicted, labels) -> jnp.ndarray:
    """Fraction of rows whose tokens up to EOS equal the label's (lengths may differ)."""
    p, t = _aligned(predicted, labels)
    return jnp.mean(jnp.all(p == t, axis=1).astype(jnp.float32))


def token_accuracy(predicted, labels) -> jnp.ndarray:
    """Fraction of the labels' non-PAD tokens after BOS (EOS included) that the prediction hits."""
    p, t = _aligned(predicted, labels)
    weight = (t[:, 1:] != PAD).astype(jnp.float32)
    hits = (p[:, 1:] == t[:, 1:]).astype(jnp.float32) * weight
    return hits.sum() / jnp.maximum(weight.sum(), 1.0)


def value_mae(predicted_steps, steps_to_go) -> jnp.ndarray:
    """Mean absolute error in steps between predicted and true steps-to-go, both [B]."""
    predicted_steps, steps_to_go = jnp.asarray(predicted_steps), jnp.asarray(steps_to_go)
    if predicted_steps.shape != steps_to_go.shape or predicted_steps.ndim != 1:
        raise ValueError(
            f"expected two [B] arrays, got {predicted_steps.shape} and {steps_to_go.shape}"
        )
    return jnp.mean(jnp.abs(predicted_steps - steps_to_go))


def _compiled_flops(fn, *args) -> float:
    return compiled_flops(jax.jit(fn).lower(*args).compile())


def flops_per_sample(config, mode: str = "train", batch_size: int = 8) -> float:
    """Compiler-estimated FLOPs per sample of one call, from XLA's cost analysis.

    mode: "train" (loss + gradient), "value" (predict_steps_to_go) or "sample" (decoding
    config.action_len tokens). XLA counts a loop body once, so "sample" is computed as
    value-pass + (action_len - 1) * one decoding step. Nothing is run; params are abstract.
    """
    if mode not in ("train", "value", "sample"):
        raise ValueError(f"mode must be 'train', 'value' or 'sample', got {mode!r}")
    h, w = config.image_size
    params = jax.eval_shape(lambda: init(config, jax.random.key(0)))
    images = jax.ShapeDtypeStruct((batch_size, h, w, layers.channels(config)), jnp.float32)
    goal = jax.ShapeDtypeStruct((batch_size, config.goal_len), jnp.int32)
    key = jax.eval_shape(lambda: jax.random.key(0))
    if mode == "train":
        batch = {
            "image": images,
            "goal": goal,
            "action_text": jax.ShapeDtypeStruct((batch_size, config.action_len), jnp.int32),
            "steps_to_go": jax.ShapeDtypeStruct((batch_size,), jnp.float32),
        }
        grad = jax.grad(lambda p, b, r: loss(p, config, b, r)[0])
        return _compiled_flops(grad, params, batch, key) / batch_size
    value = _compiled_flops(
        lambda p, x, g: predict_steps_to_go(p, config, x, g), params, images, goal
    )
    if mode == "value":
        return value / batch_size
    one_step = _compiled_flops(
        lambda p, r, x, g: sample_actions(p, config, r, x, g, 0.3, config.action_len),
        params,
        key,
        images,
        goal,
    )
    return (value + (config.action_len - 1) * (one_step - value)) / batch_size
