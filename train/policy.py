"""Trains the low-level policies that turn plans and texts into end-effector actions.

    python -m train --model policy --config small --workdir workdirs/small   # goal + inverse

  goal_policy        pi_c(x_t, x_{t+h}) -> u_t, h uniform in [1, data.max_horizon]: executes
                     each frame of a video plan;
  inverse            (x_t, x_{t+k}) -> mean of u_t .. u_{t+k-1}, inverse dynamics on frames k =
                     data.inverse_spacing steps apart (default data.frame_stride, the spacing of
                     plan frames, so it is trained on the spacing it is applied to; recorded in
                     the checkpoint's config for the evaluation to check); with model.chunk =
                     k, the k actions themselves (an action chunk, executed in order);
  lang_policy        (x_t, goal text) -> u_t, the LAVA-style baseline;
  lang_policy_short  (x_t, instruction text) -> u_t, for the text-only planner baseline.

Held-out metrics on a fixed set of `eval.num_examples` validation steps with the EMA params:
the action MSE in normalised units (action / action_scale, the training loss) and the mean
absolute action error in metres.
"""

from __future__ import annotations

import functools
import os

import jax
import ml_collections
import numpy as np

from train import common, loop
from vlp_jax import data, registry
from vlp_jax.models import layers, policy

MODEL_NAMES = registry.names(trainer="train.policy")


def _sampler(config: ml_collections.ConfigDict, tokenizer):
    """(ds, rng, batch_size) -> batch for the policy kind: image, condition, action, and the
    state arrays the policy reads (`state_keys`)."""
    kind = config.model.kind
    state_keys = policy.option(config.model, "state_keys")

    aux = bool(policy.option(config.model, "aux_keys"))

    def state(b, steps=None):  # the proprioception the policy reads, the auxiliary target
        out = {k: b["state"][k] for k in state_keys if k != policy.GOAL_STEPS}
        if policy.GOAL_STEPS in state_keys:  # the control steps left to the goal frame
            out[policy.GOAL_STEPS] = np.asarray(steps, np.float32)
        if aux:
            out["aux_target"] = policy.aux_targets(config.model, b)
        return out

    if kind != "inverse" and policy.option(config.model, "chunk") > 1:
        raise ValueError(f"chunk > 1 is for the inverse kind, not {kind!r}")
    if kind == "goal":
        def sample(ds, rng, batch_size):
            b = data.sample_goal_policy(ds, rng, batch_size, config.data.max_horizon)
            return {
                "image": b["image"], "goal_image": b["goal_image"], "action": b["action"],
                "index": b["index"], "goal_index": b["index"] + b["horizon"],
                **state(b, b["horizon"]),
            }
    elif kind == "inverse":
        spacing = config.data.inverse_spacing
        chunk = policy.option(config.model, "chunk")
        if chunk not in (1, spacing):
            raise ValueError(
                f"an inverse model's chunk is the actions between its frames: chunk must be 1 "
                f"(their mean) or inverse_spacing={spacing}, got {chunk}"
            )
        target = "actions" if chunk > 1 else "action"

        def sample(ds, rng, batch_size):
            b = data.sample_inverse(ds, rng, batch_size, spacing)
            return {
                "image": b["image"], "goal_image": b["next_image"], "action": b[target],
                "index": b["index"], "goal_index": b["index"] + spacing, **state(b),
            }
    elif kind == "language":
        if config.data.text not in ("instruction", "goal"):
            raise ValueError(
                f"data.text must be 'instruction' or 'goal', got {config.data.text!r}"
            )

        def sample(ds, rng, batch_size):
            b = data.sample_language_policy(ds, rng, batch_size, config.data.text)
            text = tokenizer.encode(b["text"], config.model.text_len)  # int32 [B, L]
            return {"image": b["image"], "text": text, "action": b["action"],
                    "index": b["index"], **state(b)}
    else:
        raise ValueError(f"config.model.kind must be one of {policy.KINDS}, got {kind!r}")
    return sample


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    """Trains config.model_name (one of MODEL_NAMES) in `workdir`; returns the final metrics."""
    if config.model_name not in MODEL_NAMES:
        raise ValueError(
            f"train.policy trains {MODEL_NAMES}, got model_name {config.model_name!r}"
        )
    config, train, val, tokenizer = common.prepare(config)
    _default_spacing(config)
    model_config = config.model
    state_keys = policy.option(model_config, "state_keys")
    if policy.option(model_config, "aux_keys") and not policy.option(model_config, "aux_mean"):
        _measure_aux(config, train)
    if policy.reads_values(model_config) and not policy.option(model_config, "reader_mean"):
        _measure_reader_values(config, train)
    sample = _sampler(config, tokenizer)
    image_keys = ("image",) if model_config.kind == "language" else ("image", "goal_image")
    condition = "text" if model_config.kind == "language" else "goal_image"

    def loss_fn(params, batch, rng):
        return policy.loss(params, model_config, common.to_float(batch, image_keys), rng)

    @jax.jit
    def act(params, batch):
        batch = common.to_float(batch, image_keys)
        state = policy.stack_state(model_config, batch)
        return policy.act_chunk(params, model_config, batch["image"], batch[condition], state)

    held, mean_offset = _held_and_mean(config, sample, train, val)
    inputs = ("image", condition, *state_keys)
    _, target = expressible(model_config, held)
    fixed = baselines(model_config, held, mean_offset)  # the same at every evaluation

    def eval_fn(params, ema_params, step):
        del params, step
        chunks = common.chunks({k: held[k] for k in inputs}, config.eval.batch_size)
        pred = np.concatenate([np.asarray(act(ema_params, c)) for c in chunks])  # [N, (K,) A]
        scale = model_config.action_scale
        return {
            "action_mse": float(np.mean(((pred - target) / scale) ** 2)),
            "action_mae_m": float(np.mean(np.abs(pred - target))),
            **fixed,
        }

    if policy.option(model_config, "aux_keys"):
        def aux_eval(params, ema_params, step):
            out = eval_fn(params, ema_params, step)
            mean = np.asarray(policy.option(model_config, "aux_mean"))
            std = np.asarray(policy.option(model_config, "aux_std"))
            errs = []
            for c in common.chunks({k: held[k] for k in (*inputs, "action", "aux_target")},
                                   config.eval.batch_size):
                _, aux_pred = aux_apply(ema_params, c)
                errs.append(np.abs(np.asarray(aux_pred) * std + mean - c["aux_target"]))
            err = np.concatenate(errs)  # [N, aux_dim], unstandardised
            base = np.abs(held["aux_target"] - mean)  # the trivial baseline: the training mean
            start = 0
            for frame in policy.aux_frames(model_config):
                for key in policy.option(model_config, "aux_keys"):
                    width = int(np.prod(np.shape(val.state[key])[1:]))
                    cols = slice(start, start + width)
                    out[f"aux_mae_{frame}_{key}"] = float(err[:, cols].mean())
                    out[f"aux_baseline_mae_{frame}_{key}"] = float(base[:, cols].mean())
                    start += width
            return out

        @jax.jit
        def aux_apply(params, batch):
            batch = common.to_float(batch, image_keys)
            state = policy.stack_state(model_config, batch)
            return policy.Policy(model_config).apply(
                {"params": params}, batch["image"], batch[condition], state, aux=True
            )

        evaluate = aux_eval
    else:
        evaluate = eval_fn

    init_fn = lambda rng: policy.init(model_config, rng)
    batch_fn = lambda rng, batch_size: sample(train, rng, batch_size)
    if policy.option(model_config, "arch") == "reader":
        # Read, then act: the reader first (its own resumable run in workdir/reader), then the
        # head on its frozen readings of every training frame (no image passes per step).
        reader_params = train_reader(config, train, val, os.path.join(workdir, READER_DIR))
        pair = bool(policy.option(model_config, "reader_pair"))
        if pair:  # every training step's pair with each later step the sampler can draw
            readings = read_pairs(model_config, reader_params, train,
                                  int(config.data.max_horizon))  # [N, H, V]
        else:
            readings = read_frames(model_config, reader_params, train.image)  # [N, K, 2] / [N, V]
        init_fn = lambda rng: {**policy.init(model_config, rng), "reader": reader_params}
        frames = ("index",) if model_config.kind == "language" else ("index", "goal_index")

        def batch_fn(rng, batch_size):
            b = sample(train, rng, batch_size)
            if pair:
                points = readings[b["index"], b["goal_index"] - b["index"] - 1][:, None]
            else:
                points = np.stack([readings[b[k]] for k in frames], axis=1)  # [B, F, K, 2]
            keep = ("action", "text", *state_keys)
            return {"points": points, **{k: v for k, v in b.items() if k in keep}}

        loss_fn = lambda params, batch, rng: policy.head_loss(params, model_config, batch, rng)
        with config.unlocked():
            config.frozen = ("reader",)
    return loop.train_and_evaluate(
        config,
        workdir,
        init_fn=init_fn,
        loss_fn=loss_fn,
        batch_fn=batch_fn,
        eval_fn=evaluate,
        extras=common.extras(tokenizer),
    )


_MEAN_EXAMPLES = 8192  # training examples the mean action is measured on


def expressible(model_config, batch: dict) -> tuple[np.ndarray, np.ndarray]:
    """(origin, target) of a batch: the point the head's zero stands for (zeros; the kitchen's
    targets in force) and the batch's action as the policy can express it (its offset from the
    origin clipped to the head's range); the error is measured against this target."""
    origin = np.asarray(policy.origin(model_config, policy.stack_state(model_config, batch)))
    scale = model_config.action_scale
    action = np.asarray(batch["action"])
    origin = np.broadcast_to(origin, action.shape)  # 0, [B, A], or [B, 1, A] for chunks
    return origin, origin + np.clip((action - origin) / scale, -1.0, 1.0) * scale


def train_mean_offset(model_config, batch: dict) -> np.ndarray:
    """The training split's mean expressible action, as an offset from the origin [(K,) A]:
    the constant of the mean-action baseline."""
    origin, target = expressible(model_config, batch)
    return (target - origin).mean(axis=0)


def baselines(model_config, held: dict, mean_offset) -> dict:
    """The trivial baselines' held-out errors: the zero action (the origin: stand still, hold
    the targets) and the mean action (the origin plus the training split's mean offset), in the
    loss's normalised units (`_mse`) and in the action's (`_mae_m`)."""
    origin, target = expressible(model_config, held)
    scale = model_config.action_scale
    out = {}
    for name, pred in (("zero_action", origin), ("mean_action", origin + mean_offset)):
        out[f"{name}_mse"] = float(np.mean(((pred - target) / scale) ** 2))
        out[f"{name}_mae_m"] = float(np.mean(np.abs(pred - target)))
    return out


def measured_baselines(saved: dict) -> dict:
    """`baselines` of a trained policy from its saved training config (a dict): its held-out
    set rebuilt as training built it (same sampler, same seed), its mean action measured on the
    training split as training measures it. For reports on runs trained before the mean-action
    baseline was kept."""
    config, train, val, tokenizer = common.prepare(ml_collections.ConfigDict(saved))
    _default_spacing(config)
    held, mean = _held_and_mean(config, _sampler(config, tokenizer), train, val)
    return baselines(config.model, held, mean)


def _default_spacing(config: ml_collections.ConfigDict) -> None:
    """An inverse model without data.inverse_spacing is trained on the plan frames' spacing."""
    if config.model.kind == "inverse" and config.data.get("inverse_spacing") is None:
        config.data.inverse_spacing = int(config.data.frame_stride)


def _held_and_mean(config, sample, train, val) -> tuple[dict, np.ndarray]:
    """The fixed held-out set (`common.held_out` on the validation split) and the training
    split's mean offset (`train_mean_offset` on `_MEAN_EXAMPLES` of its examples)."""
    held = common.held_out(lambda r, n: sample(val, r, n), config.eval.num_examples, config.seed)
    examples = sample(train, np.random.default_rng((config.seed, 3)), _MEAN_EXAMPLES)
    return held, train_mean_offset(config.model, examples)


READER_DIR = "reader"  # the reader's own run, inside the policy's workdir
_READER_NOISE = 0.03  # training frames get Gaussian noise of std uniform in [0, this]


def reader_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The loop config of a "reader" policy's reader run: the policy's, with the reader's
    steps, batch and learning rate (`reader_*`), checkpointed four times."""
    m = config.model
    out = ml_collections.ConfigDict(config.to_dict())
    steps = int(policy.option(m, "reader_steps"))
    with out.unlocked():
        out.num_steps, out.batch_size = steps, int(policy.option(m, "reader_batch"))
        out.lr, out.warmup_steps = float(policy.option(m, "reader_lr")), min(100, steps // 10)
        out.ema_decay, out.eval_every = 0.99, steps
        out.ckpt_every = max(1, steps // 4)
        out.frozen = ()
        out[loop.RESUME_IGNORE] = HEAD_ONLY  # a new head keeps the reader it has
    return out


# The policy keys only its head reads: changing them trains a new head on the reader it has.
HEAD_ONLY = (
    "data.max_horizon", "data.text", "eval", "model.width", "model.mlp_ratio", "model.dropout",
    "model.state_keys", "model.state_dim", "model.goal_steps", "model.goal_steps_scale",
    "model.action_scale", "model.action_dim", "model.chunk", "model.reader_relative",
)


def train_reader(config, train, val, workdir: str, num_eval: int = 1024):
    """Trains (or resumes, or reads back) the reader of a "reader" policy on the dataset's own
    frames against the true positions of `reader_targets`; returns its EMA params. Its held-out
    position error (metres; the blocks and the last object, the pusher, apart) is in
    workdir/final_metrics.json."""
    from vlp_jax import bundle, checkpoint

    m = config.model
    rconfig = reader_config(config)
    channels = layers.channels(m)
    h, w = m.image_size

    values = policy.reads_values(m)
    pair = values and bool(policy.option(m, "reader_pair"))
    headings = bool(policy.option(m, "reader_yaw")) and not values

    def frames(ds, idx):
        state = {k: ds.state[k][idx] for k in ds.state}
        target = (policy.reader_value_targets if values else policy.reader_targets)(m, state)
        out = {"image": ds.image[idx], "target": target}
        if headings:
            out["heading"], mask = policy.reader_headings(m, state)
            out["heading_mask"] = np.broadcast_to(mask, out["heading"].shape[:2]).copy()
        return out

    def batch_fn(rng, batch_size):
        if pair:
            return value_pairs(m, train, rng, batch_size, int(config.data.max_horizon))
        return frames(train, rng.integers(0, train.num_steps, batch_size))

    def loss_fn(params, batch, rng):
        image = common.to_float_images(batch["image"])
        k_std, k_noise = jax.random.split(rng)
        std = _READER_NOISE * jax.random.uniform(k_std, (image.shape[0], 1, 1, 1))
        image = image + std * jax.random.normal(k_noise, image.shape)
        return policy.reader_loss(params, m, {**batch, "image": image})

    if pair:
        held = value_pairs(m, val, np.random.default_rng((config.seed, 3)), num_eval,
                           int(config.data.max_horizon))
    else:
        held = frames(val, np.random.default_rng((config.seed, 3)).integers(0, val.num_steps,
                                                                          num_eval))

    def eval_fn(params, ema_params, step):
        del params, step
        pred = read_frames(m, ema_params, held["image"])
        if values:  # standardised readings -> raw units, against the training mean's error
            mean = np.asarray(policy.option(m, "reader_mean"), np.float32)
            std = np.asarray(policy.option(m, "reader_std"), np.float32)
            err = np.abs(pred * std + mean - held["target"])  # [N, V]
            return {"value_mae": float(err.mean()), "value_mae_max": float(err.mean(0).max()),
                    "mean_value_mae": float(np.abs(held["target"] - mean).mean()),
                    "zero_value_mae": float(np.abs(held["target"]).mean())}
        err = np.linalg.norm(pred - held["target"], axis=-1)  # [N, K]
        return {"position_error_m": float(err.mean()),
                "position_error_first_m": float(err[:, :-1].mean()),
                "position_error_last_m": float(err[:, -1].mean())}

    reader = policy.reader_module(m)
    loop.train_and_evaluate(
        rconfig, workdir,
        init_fn=lambda rng: reader.init(
            rng, jax.numpy.zeros((1, h, w, channels * (2 if pair else 1))))["params"],
        loss_fn=loss_fn, batch_fn=batch_fn, eval_fn=eval_fn,
    )
    restored = checkpoint.restore_params(
        checkpoint.checkpoint_dir(workdir), items=(bundle.INFERENCE_PARAMS,)
    )
    return restored.state[bundle.INFERENCE_PARAMS]


def read_frames(model_config, reader_params, images, size: int = 1024) -> np.ndarray:
    """The reader's positions f32 [N, points, 2] (metres) of uint8 frames [N, H, W, C]; a value
    reader's standardised values f32 [N, values]."""
    if policy.reads_values(model_config):
        fn = _value_reader_apply(policy.option(model_config, "reader_points"),
                                 policy.option(model_config, "reader_width"),
                                 len(policy.option(model_config, "reader_mean")),
                                 bool(policy.option(model_config, "reader_pair")))
    else:
        fn = _reader_apply(policy.option(model_config, "reader_points"),
                           policy.option(model_config, "reader_width"),
                           policy.option(model_config, "reader_extent"),
                           bool(policy.option(model_config, "reader_yaw")))
    out = [np.asarray(fn(reader_params, images[s : s + size]))
           for s in range(0, len(images), size)]
    return np.concatenate(out).astype(np.float32)


@functools.cache
def _reader_apply(points: int, width: int, extent: tuple, headings: bool):
    """One jitted reader per size: the held-out evaluation and the readings of every training
    frame share its compilation."""
    reader = policy.Reader(points, width, extent, headings)
    return jax.jit(lambda p, x: reader.apply({"params": p}, common.to_float_images(x)))


def value_pairs(model_config, ds, rng, batch: int, max_horizon: int) -> dict:
    """A pair reader's examples: "image" uint8 [B, H, W, 2C] (step t's frame, then step t + h's,
    h as the goal policy's sampler draws it) and "target" f32 [B, values], the values' change."""
    b = data.sample_goal_policy(ds, rng, batch, max_horizon)
    target = (policy.reader_value_targets(model_config, b["goal_state"])
              - policy.reader_value_targets(model_config, b["state"]))
    return {"image": np.concatenate([b["image"], b["goal_image"]], -1), "target": target}


def read_pairs(model_config, reader_params, ds, max_horizon: int, size: int = 1024):
    """A pair reader's standardised readings f32 [N, max_horizon, values] of every step t with
    step min(t + h, its episode's last) for h = 1 .. max_horizon."""
    steps = np.arange(ds.num_steps)
    out = np.zeros((ds.num_steps, max_horizon, len(policy.option(model_config, "reader_mean"))),
                   np.float32)
    for h in range(1, max_horizon + 1):
        goal = np.minimum(steps + h, ds.episode_end)
        for s in range(0, ds.num_steps, size):
            e = min(s + size, ds.num_steps)
            images = np.concatenate([ds.image[s:e], ds.image[goal[s:e]]], -1)
            out[s:e, h - 1] = read_frames(model_config, reader_params, images, size)
    return out


@functools.cache
def _value_reader_apply(points: int, width: int, outputs: int, pair: bool):
    reader = policy.ValueReader(points, width, outputs, pair)
    return jax.jit(lambda p, x: reader.apply({"params": p}, common.to_float_images(x)))


def _measure_reader_values(config: ml_collections.ConfigDict, train) -> None:
    """Sets config.model.reader_mean / reader_std: per value of a value reader's target over
    the training split, or over 8192 of its pairs for a pair reader (a floor of 1e-3 keeps
    constant values finite)."""
    if policy.option(config.model, "reader_pair"):
        target = value_pairs(config.model, train, np.random.default_rng((config.seed, 7)),
                             _MEAN_EXAMPLES, int(config.data.max_horizon))["target"]
    else:
        target = policy.reader_value_targets(config.model, train.state)
    with config.unlocked():
        config.model.reader_mean = [float(v) for v in target.mean(axis=0)]
        config.model.reader_std = [float(max(v, 1e-3)) for v in target.std(axis=0)]


def _measure_aux(config: ml_collections.ConfigDict, train, count: int = 4096) -> None:
    """Sets config.model.aux_mean / aux_std: per value of the auxiliary target over `count`
    training examples (a floor of 1e-3 keeps constant values finite)."""
    sample = _sampler(config, tokenizer=None)
    if config.model.kind == "language":  # the target needs no text: sample the states only
        b = data.sample_goal_policy(train, np.random.default_rng((config.seed, 7)), count, 1)
        target = policy.aux_targets(config.model, b)
    else:
        target = sample(train, np.random.default_rng((config.seed, 7)), count)["aux_target"]
    with config.unlocked():
        config.model.aux_mean = [float(v) for v in target.mean(axis=0)]
        config.model.aux_std = [float(max(v, 1e-3)) for v in target.std(axis=0)]
