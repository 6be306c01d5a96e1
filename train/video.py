"""Trains the video model f(x, a) -> x_{1:S}; with `data.text = "goal"` the UniPi baseline.

    python -m train --model video --config small --workdir workdirs/small
    python -m train --model unipi --config small --workdir workdirs/small

Examples are (first frame, the S = model.frames frames after it, data.frame_stride steps apart,
the text): the instruction active at the first frame (clips stop at that instruction's end), or
the long-horizon goal for UniPi (clips stop at the episode's end). Held-out metrics, on a fixed
set of `eval.num_clips` validation clips sampled with the EMA params (DDIM `eval.ddim_steps`,
guidance `eval.guidance`): PSNR and SSIM against the true clips next to those of the trivial
baseline that holds the first frame, and the diffusion loss.
`samples.gif` in the workdir shows the true clips (top row) above the sampled ones.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from train import common, loop
from vlp_jax import data, metrics, registry, viz
from vlp_jax.models import video
from vlp_jax.models.layers import to_float_images

MODEL_NAMES = registry.names(trainer="train.video")  # the planner's video model and UniPi
_IMAGE_KEYS = ("first_frame", "clip")
_GIF_CLIPS = 8  # clips shown in samples.gif


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    """Trains config.model_name ("video" or "unipi") in `workdir`; returns the final metrics."""
    if config.model_name not in MODEL_NAMES:
        raise ValueError(f"train.video trains {MODEL_NAMES}, got model_name {config.model_name!r}")
    if config.data.text not in ("instruction", "goal"):
        raise ValueError(f"data.text must be 'instruction' or 'goal', got {config.data.text!r}")
    config, train, val, tokenizer = common.prepare(config)
    model_config = config.model
    frames, stride, text = model_config.frames, config.data.frame_stride, config.data.text

    def sample_batch(ds: data.FlatDataset, rng: np.random.Generator, batch_size: int) -> dict:
        b = data.sample_video_clips(ds, rng, batch_size, frames, stride, text)
        return {
            "first_frame": b["first_frame"],  # uint8 [B, H, W, 3]
            "clip": b["clip"],  # uint8 [B, S, H, W, 3]
            "text": tokenizer.encode(b["text"], model_config.text.max_len),  # int32 [B, L]
        }

    def loss_fn(params, batch, rng):
        return video.loss(params, model_config, common.to_float(batch, _IMAGE_KEYS), rng)

    held = common.held_out(lambda r, n: sample_batch(val, r, n), config.eval.num_clips, config.seed)
    held_texts = tokenizer.decode(held["text"])

    @jax.jit
    def evaluate(params, batch, rng):
        # One program: eager metric ops would each compile on their own.
        truth = to_float_images(batch["clip"])  # [N, S, H, W, 3]
        clips = video.sample(
            params, model_config, rng, to_float_images(batch["first_frame"]), batch["text"],
            config.eval.ddim_steps, config.eval.guidance,
        )  # [N, S, H, W, 3]
        loss = video.loss(
            params, model_config, common.to_float(batch, _IMAGE_KEYS), rng, train=False
        )[0]
        # The trivial baseline: the first frame held for the whole clip.
        copy = jnp.broadcast_to(to_float_images(batch["first_frame"])[:, None], truth.shape)
        scores = {
            "psnr": metrics.psnr(clips, truth).mean(),
            "ssim": metrics.ssim(clips, truth).mean(),
            "copy_first_psnr": metrics.psnr(copy, truth).mean(),
            "copy_first_ssim": metrics.ssim(copy, truth).mean(),
            "loss": loss,
        }
        return clips, scores

    def eval_fn(params, ema_params, step):
        del params
        clips, scores = evaluate(ema_params, held, jax.random.key(config.seed))
        _write_samples(os.path.join(workdir, "samples.gif"), held, clips, held_texts, step)
        return {k: float(v) for k, v in scores.items()}

    return loop.train_and_evaluate(
        config,
        workdir,
        init_fn=lambda rng: video.init(model_config, rng),
        loss_fn=loss_fn,
        batch_fn=lambda rng, batch_size: sample_batch(train, rng, batch_size),
        eval_fn=eval_fn,
        extras=common.extras(tokenizer),
    )


def _write_samples(path: str, held: dict, clips, texts: list[str], step: int) -> None:
    """GIF of the first clips: true clips (top row) over sampled ones, first frame included."""
    n = min(_GIF_CLIPS, len(texts))
    first = held["first_frame"][:n, None]  # uint8 [n, 1, H, W, 3]
    truth = np.concatenate([first, held["clip"][:n]], axis=1)  # [n, 1 + S, H, W, 3]
    sampled = np.concatenate([first, viz.to_uint8(np.asarray(clips[:n]))], axis=1)
    rows = np.concatenate([truth, sampled], axis=0)  # [2n, 1 + S, H, W, 3]
    frames = np.stack([viz.grid(rows[:, t], cols=n) for t in range(rows.shape[1])])
    caption = f"step {step}: data (top), samples (bottom); 1st: {texts[0]}"
    viz.write_gif(path, frames, captions=[caption] * len(frames), fps=4.0, scale=2)
