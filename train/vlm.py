"""Trains the VLM: policy pi(x, g) -> short text action and value H(x, g) -> steps to go.

    python -m train --model vlm --config small --workdir workdirs/small

Examples are single steps: the image, the episode's long-horizon goal, the instruction active at
that step (the policy's label) and the steps left in the episode (the value's label). Held-out
metrics on a fixed set of `eval.num_examples` validation steps, with the EMA params: exact match
and token accuracy of greedily decoded actions (temperature 0), the value's mean absolute error
in steps, and the teacher-forced loss.
"""

from __future__ import annotations

import jax
import ml_collections
import numpy as np

from train import common, loop
from vlp_jax import data
from vlp_jax.models import layers, vlm

_IMAGE_KEYS = ("image",)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    """Trains the VLM (config.model_name "vlm") in `workdir`; returns the final metrics."""
    if config.model_name != "vlm":
        raise ValueError(f"train.vlm trains 'vlm', got model_name {config.model_name!r}")
    config, train, val, tokenizer = common.prepare(config)
    model_config = config.model
    channels = layers.channels(model_config)

    def sample_batch(ds: data.FlatDataset, rng: np.random.Generator, batch_size: int) -> dict:
        b = data.sample_vlm(ds, rng, batch_size)
        return {
            # uint8 [B, H, W, C]: the first views the VLM reads (all of a single-view scene)
            "image": b["image"][..., :channels],
            "goal": tokenizer.encode(b["goal"], model_config.goal_len),  # int32 [B, Lg]
            "action_text": tokenizer.encode(b["action_text"], model_config.action_len),
            "steps_to_go": b["steps_to_go"].astype(np.float32),  # [B]
        }

    def loss_fn(params, batch, rng):
        return vlm.loss(params, model_config, common.to_float(batch, _IMAGE_KEYS), rng)

    @jax.jit
    def evaluate_chunk(params, batch):
        batch = common.to_float(batch, _IMAGE_KEYS)
        actions = vlm.sample_actions(
            params, model_config, jax.random.key(0), batch["image"], batch["goal"], 0.0,
            model_config.action_len,
        )  # [b, La]; temperature 0 ignores the key
        steps = vlm.predict_steps_to_go(params, model_config, batch["image"], batch["goal"])
        loss = vlm.loss(params, model_config, batch, None, train=False)[0]
        return actions, steps, loss

    held = common.held_out(lambda r, n: sample_batch(val, r, n), config.eval.num_examples,
                           config.seed)

    # Trivial baselines on the same held-out examples: always the training set's most frequent
    # instruction, and always its mean steps-to-go.
    majority = train.instructions[np.bincount(train.instruction_id).argmax()]
    majority_tokens = tokenizer.encode([majority], model_config.action_len)  # [1, La]
    baselines = {
        "majority_exact_match": float(
            vlm.exact_match(np.repeat(majority_tokens, len(held["goal"]), 0), held["action_text"])
        ),
        "constant_value_mae_steps": float(
            np.mean(np.abs(train.steps_to_go_episode.mean() - held["steps_to_go"]))
        ),
    }

    @jax.jit
    def scores(actions, labels, steps, steps_to_go):
        return {
            "exact_match": vlm.exact_match(actions, labels),
            "token_accuracy": vlm.token_accuracy(actions, labels),
            "value_mae_steps": vlm.value_mae(steps, steps_to_go),
        }

    def eval_fn(params, ema_params, step):
        del params, step
        outs = [evaluate_chunk(ema_params, c) for c in common.chunks(held, config.eval.batch_size)]
        actions = np.concatenate([o[0] for o in outs])  # [N, La]
        steps = np.concatenate([o[1] for o in outs])  # [N]
        sizes = [len(o[1]) for o in outs]
        metrics = scores(actions, held["action_text"], steps, held["steps_to_go"])
        metrics["loss"] = np.average([o[2] for o in outs], weights=sizes)
        metrics.update(baselines)
        return {k: float(v) for k, v in metrics.items()}

    return loop.train_and_evaluate(
        config,
        workdir,
        init_fn=lambda rng: vlm.init(model_config, rng),
        loss_fn=loss_fn,
        batch_fn=lambda rng, batch_size: sample_batch(train, rng, batch_size),
        eval_fn=eval_fn,
        extras=common.extras(tokenizer),
    )
