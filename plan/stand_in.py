"""Deterministic stand-in models with known values, for tests and benchmarks.

The line world: an image's uniform pixel intensity is a 1-D position p in [0, 1]. A goal
"push the block to k" asks for p = k / 10. Actions "move left|right j" move p by j * STEP; the video
model interpolates from p to the moved position plus Gaussian noise drawn from its key; the value is
-steps_to_go = -STEPS_PER_UNIT * |p - k / 10|. The policy samples (direction, j) with logits that
prefer getting closer, at the given temperature. Every channel holds p, so a line bundle of any
`channels` (3 per view) makes the same plan in each view.

`conv_bundle` keeps that policy and value but replaces the video model by a tiny real denoiser
(two 3x3 convolutions of `width` channels, `num_steps` classifier-free-guided iterations) so a
benchmark exercises real convolutions with a known FLOP count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vlp_jax.bundle import Bundle

STEP = 0.05  # position change per unit of action magnitude
STEPS_PER_UNIT = 100.0  # value scale: steps to go per unit of distance
NOISE = 0.02  # std of a rollout's end position around the commanded one
MAGNITUDES = (1, 2, 3)
NUMBERS = tuple(str(i) for i in range(11))
WORDS = ("<pad>", "<unk>", "push", "the", "block", "to", "move", "left", "right") + NUMBERS
PAD, UNK = 0, 1
_ID = {w: i for i, w in enumerate(WORDS)}
_NUMBER0 = _ID["0"]
ACTION_LEN = 3  # ["move", "left"|"right", j]


class StandInTokenizer:
    """A word-level tokenizer with the interface of vlp_jax.text.Tokenizer."""

    def encode(self, texts: list[str], max_len: int) -> np.ndarray:
        """list[str] -> int32 [B, max_len], padded with 0 and truncated."""
        out = np.zeros((len(texts), max_len), np.int32)
        for i, text in enumerate(texts):
            ids = [_ID.get(w, UNK) for w in text.lower().split()][:max_len]
            out[i, : len(ids)] = ids
        return out

    def decode(self, tokens) -> list[str]:
        """int32 [B, L] -> list[str], padding dropped."""
        return [" ".join(WORDS[int(t)] for t in row if t != PAD) for row in np.asarray(tokens)]


def goal_text(target: int) -> str:
    """The goal asking for position target / 10 (target in 0..10)."""
    return f"push the block to {target}"


def render(position, image_shape=(24, 40), channels: int = 3) -> jax.Array:
    """positions [...] -> images f32 [..., H, W, C] of uniform intensity."""
    position = jnp.asarray(position, jnp.float32)
    return jnp.broadcast_to(
        position[..., None, None, None], position.shape + tuple(image_shape) + (channels,)
    )


def position_of(images) -> jax.Array:
    """images [..., H, W, C] -> positions [...]. Read from one pixel (line-world images are uniform)
    rather than a mean, so that values are bit-exact however candidates are batched or sharded."""
    return images[..., 0, 0, 0]


def target_of(goal_tokens) -> jax.Array:
    """goal_tokens [M, Lg] -> target positions [M] (last number in the goal / 10; 0 if none)."""
    number = goal_tokens - _NUMBER0
    is_number = (number >= 0) & (number < len(NUMBERS))
    return jnp.max(jnp.where(is_number, number, 0), axis=-1).astype(jnp.float32) / 10.0


def _moves() -> tuple[jax.Array, jax.Array]:
    """All (direction, magnitude) actions: tokens [6, 3] and their displacements [6]."""
    tokens, deltas = [], []
    for direction, sign in (("left", -1.0), ("right", 1.0)):
        for j in MAGNITUDES:
            tokens.append([_ID["move"], _ID[direction], _NUMBER0 + j])
            deltas.append(sign * j * STEP)
    return jnp.asarray(tokens, jnp.int32), jnp.asarray(deltas, jnp.float32)


def displacement_of(action_tokens) -> jax.Array:
    """action_tokens [M, 3] -> commanded displacement [M]."""
    sign = jnp.where(action_tokens[:, 1] == _ID["left"], -1.0, 1.0)
    return sign * (action_tokens[:, 2] - _NUMBER0).astype(jnp.float32) * STEP


def propose_fn(params, rng, images, goal_tokens, temperature):
    """[M, H, W, C], [M, Lg] -> action tokens [M, 3]; closer moves are likelier."""
    tokens, deltas = _moves()
    position, target = position_of(images), target_of(goal_tokens)  # [M], [M]
    distance = jnp.abs(position[:, None] + deltas[None] - target[:, None])  # [M, 6]
    logits = -distance / (STEP * jnp.maximum(temperature, 1e-3))
    choice = jax.random.categorical(rng, logits, axis=-1)  # [M]
    return tokens[choice]


def _interpolate(start, end, clip_len: int, image_shape, channels: int) -> jax.Array:
    """start, end [M] -> clips [M, S, H, W, C] moving linearly, ending at `end`."""
    frac = jnp.arange(1, clip_len + 1, dtype=jnp.float32) / clip_len  # [S]
    positions = start[:, None] + (end - start)[:, None] * frac[None]  # [M, S]
    return render(positions, image_shape, channels)


def make_line_video_fn(
    clip_len: int, image_shape=(24, 40), noise: float = NOISE, channels: int = 3
):
    def video_fn(params, rng, first_frames, action_tokens, num_steps, guidance):
        """[M, H, W, C], [M, 3] -> clips [M, S, H, W, C] f32 in [0, 1]."""
        start = position_of(first_frames)
        jitter = noise * jax.random.normal(rng, start.shape)
        end = jnp.clip(start + displacement_of(action_tokens) + jitter, 0.0, 1.0)
        return _interpolate(start, end, clip_len, image_shape, channels)

    return video_fn


def value_fn(params, images, goal_tokens):
    """[M, H, W, C], [M, Lg] -> -steps_to_go [M]."""
    return -STEPS_PER_UNIT * jnp.abs(position_of(images) - target_of(goal_tokens))


def line_bundle(
    clip_len: int = 4,
    image_shape=(24, 40),
    noise: float = NOISE,
    goal_len: int = 8,
    channels: int = 3,
    frame_stride: int = 1,
) -> Bundle:
    """The line world as a Bundle (no parameters) on frames of `channels` channels, whose clips'
    frames stand for `frame_stride` control steps each."""
    return Bundle(
        params={},
        propose_fn=propose_fn,
        video_fn=make_line_video_fn(clip_len, tuple(image_shape), noise, channels),
        value_fn=value_fn,
        tokenizer=StandInTokenizer(),
        goal_len=goal_len,
        image_shape=tuple(image_shape),
        clip_len=clip_len,
        configs={"stand_in": "line"},
        channels=channels,
        frame_stride=frame_stride,
    )


def _conv(x, kernel):
    """x [M, H, W, Cin], kernel [3, 3, Cin, Cout] -> [M, H, W, Cout] (same padding)."""
    return jax.lax.conv_general_dilated(
        x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def make_conv_video_fn(clip_len: int):
    def video_fn(params, rng, first_frames, action_tokens, num_steps, guidance):
        """A tiny guided denoiser: [M, H, W, 3], [M, 3] -> clips [M, S, H, W, 3] f32 in [0, 1]."""
        p = params["video"]
        m, h, w, _ = first_frames.shape
        move = displacement_of(action_tokens)  # [M]
        frames = jnp.repeat(first_frames[:, None], clip_len, axis=1).reshape(m * clip_len, h, w, 3)
        cond = jnp.repeat(move, clip_len)[:, None, None, None] * jnp.ones(
            (1, h, w, 1)
        )  # [M*S, H, W, 1]

        context = jnp.concatenate([frames, frames])  # [2*M*S, H, W, 3], conditional | unconditional
        guide = jnp.concatenate([cond, jnp.zeros_like(cond)])  # [2*M*S, H, W, 1]

        def denoise(x):  # x [2*M*S, H, W, 3] -> [2*M*S, H, W, 3]
            hidden = jax.nn.relu(_conv(jnp.concatenate([x, context, guide], -1), p["k1"]) + p["b1"])
            return _conv(hidden, p["k2"])

        def body(i, x):
            both = denoise(jnp.concatenate([x, x]))
            eps_cond, eps_uncond = jnp.split(both, 2)
            eps = eps_uncond + guidance * (eps_cond - eps_uncond)
            return x - eps / num_steps

        x = jax.random.normal(rng, frames.shape) * 0.1 + frames
        x = jax.lax.fori_loop(0, num_steps, body, x)
        return jax.nn.sigmoid(x).reshape(m, clip_len, h, w, 3)

    return video_fn


def conv_video_flops(width: int, clip_len: int, image_shape, num_steps: int) -> float:
    """Matmul FLOPs of one conv_bundle clip (both guidance passes, every step)."""
    h, w = image_shape
    per_frame = 2 * h * w * 9 * (7 * width + width * 3)
    return float(per_frame * clip_len * 2 * num_steps)


def conv_bundle(width: int = 32, clip_len: int = 16, image_shape=(24, 40), seed: int = 0) -> Bundle:
    """The line world's policy and value with a real (tiny, untrained) convolutional video model."""
    k1, k2 = jax.random.split(jax.random.key(seed))
    params = {
        "video": {
            "k1": jax.random.normal(k1, (3, 3, 7, width)) / np.sqrt(9 * 7),
            "b1": jnp.zeros((width,)),
            "k2": jax.random.normal(k2, (3, 3, width, 3)) / np.sqrt(9 * width),
        }
    }
    return Bundle(
        params=params,
        propose_fn=propose_fn,
        video_fn=make_conv_video_fn(clip_len),
        value_fn=value_fn,
        tokenizer=StandInTokenizer(),
        goal_len=8,
        image_shape=tuple(image_shape),
        clip_len=clip_len,
        configs={"stand_in": "conv", "width": width},
    )
