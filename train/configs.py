"""Training configs: `get_config(model, name)` for every model at sizes tiny/cpu/small/paper.

    python -m train --model all   --config tiny  --workdir workdirs/tiny    # CPU
    python -m train --model all   --config small --workdir workdirs/small   # one H100/H200
    python -m train --model video --config small --workdir workdirs/small   # one model

Hardware and time. `tiny`: CPU (2 cores), tens of steps per model; it trains nothing useful and
exists so the test suite runs the real entry points. `cpu`: the shipped bundle, every model on
2 CPU cores (`make train CONFIG=cpu`; wall times in results/train_cpu.json). `small`: one H100
or H200 (`train_summary.json` in the workdir records the timings). `paper`:
the paper's model sizes and clip length (16 frames, 64 DDIM steps, guidance 5), multi-GPU.

Each config holds
  model_name   one of `vlp_jax.registry.MODEL_NAMES`; the loader rebuilds the model from it;
  model        the model's own config (`video_config`, `vlm_config`, `policy_config`); the
               trainer sets its vocabulary size from the tokenizer;
  data         dataset path (`data/<name>`, generated there when absent), which text
               conditions the model, and the clip `frame_stride` / goal `max_horizon`;
               the clip length S is `model.frames`, so the video's clip spans
               S * frame_stride control steps (small: 8 * 4 = 32 steps = 3.2 s at 10 Hz);
  eval         held-out evaluation on the validation split (examples, DDIM steps, guidance);
  and the loop keys of `train.loop` (num_steps, batch_size, lr, ...).
"""

from __future__ import annotations

import ml_collections

from vlp_jax import registry

CONFIG_NAMES = ("tiny", "cpu", "small", "paper")

# Control steps between consecutive clip frames, per size.
_FRAME_STRIDE = {"tiny": 4, "cpu": 5, "small": 4, "paper": 4}

# Loop settings per (network family, size), or per (model, size) for a model that trains unlike
# its family (UniPi, shorter than the planner's video model): num_steps, batch_size, lr,
# warmup_steps, ema_decay.
_LOOP = {
    "video": {
        "tiny": (20, 8, 1e-3, 2, 0.5),
        "cpu": (1600, 24, 5e-4, 100, 0.995),
        "small": (3000, 64, 3e-4, 300, 0.999),
        "paper": (200_000, 256, 1e-4, 5000, 0.9999),
    },
    "unipi": {
        "tiny": (20, 8, 1e-3, 2, 0.5),
        "cpu": (500, 24, 5e-4, 50, 0.99),
        "small": (2000, 64, 3e-4, 200, 0.999),
        "paper": (200_000, 256, 1e-4, 5000, 0.9999),
    },
    "vlm": {
        "tiny": (20, 8, 1e-3, 2, 0.5),
        "cpu": (1200, 64, 1e-3, 100, 0.995),
        "small": (3000, 256, 3e-4, 300, 0.999),
        "paper": (100_000, 1024, 1e-4, 2000, 0.9999),
    },
    "policy": {
        "tiny": (20, 8, 1e-3, 2, 0.5),
        "cpu": (600, 64, 1e-3, 50, 0.99),
        "small": (3000, 256, 3e-4, 300, 0.999),
        "paper": (100_000, 1024, 1e-4, 2000, 0.9999),
    },
}


def _loop(family: str, name: str) -> ml_collections.ConfigDict:
    num_steps, batch_size, lr, warmup, ema = _LOOP[family][name]
    c = ml_collections.ConfigDict()
    c.num_steps = num_steps
    c.batch_size = batch_size
    c.lr = lr
    c.warmup_steps = warmup
    c.weight_decay = 1e-4
    c.grad_clip = 1.0
    c.ema_decay = ema
    c.log_every = {"tiny": 5, "cpu": 50, "small": 100, "paper": 500}[name]
    c.eval_every = num_steps  # held-out metrics once, after the last step
    c.ckpt_every = {"tiny": num_steps, "cpu": 250, "small": 1000, "paper": 5000}[name]
    c.keep_checkpoints = 2
    c.seed = 0
    return c


def _data(name: str, text: str | None) -> ml_collections.ConfigDict:
    d = ml_collections.ConfigDict()
    d.name = name  # the `envs.generate` config that generates the dataset when it is absent
    d.path = f"data/{name}"
    # The text that conditions a video model or language policy: "instruction" (short-horizon)
    # or "goal" (long-horizon); None for models without text input or with fixed roles (VLM).
    d.text = text
    d.frame_stride = _FRAME_STRIDE[name]
    # Goal-image policy: goal frames at most this many steps ahead; a plan's frames are
    # frame_stride steps apart, so the policy is trained on that range.
    d.max_horizon = _FRAME_STRIDE[name]
    return d


def _eval(name: str, model: ml_collections.ConfigDict | None = None) -> ml_collections.ConfigDict:
    e = ml_collections.ConfigDict()
    e.num_examples = {"tiny": 8, "cpu": 1024, "small": 512, "paper": 2048}[name]  # VLM, policies
    e.batch_size = {"tiny": 8, "cpu": 256, "small": 256, "paper": 512}[name]
    if model is not None:  # video models: a handful of sampled clips
        e.num_clips = {"tiny": 8, "cpu": 64, "small": 16, "paper": 32}[name]
        e.ddim_steps = 2 if name == "tiny" else model.sample_steps
        e.guidance = model.guidance
    return e


def get_config(model: str, name: str) -> ml_collections.ConfigDict:
    """The training config of `model` (one of `registry.MODEL_NAMES`) at size `name`."""
    spec = registry.get(model)
    if name not in CONFIG_NAMES:
        raise ValueError(f"unknown config {name!r}; expected one of {', '.join(CONFIG_NAMES)}")
    c = _loop(model if model in _LOOP else spec.family, name)
    c.model = spec.model_config(name)
    if spec.family == "video":
        # The video model names its text by its role: VLP's text actions, or UniPi's goal.
        c.model.text_source = "action" if spec.text == "instruction" else "goal"
        c.eval = _eval(name, c.model)
    else:
        c.eval = _eval(name)
    if name == "cpu" and spec.kind in ("goal", "inverse"):
        c.num_steps = c.eval_every = 1200  # their convs find the pusher late
        c.ckpt_every = 400
    c.model_name = model
    c.data = _data(name, spec.text)
    return c
