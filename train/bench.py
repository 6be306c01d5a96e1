"""Training and sampling benchmark: per model, the real jitted update of `train.loop` on synthetic
batches of the entry points' shapes, with its model FLOPs and share of a measured matmul
peak; and the samplers the planner calls (video DDIM clips, VLM text actions).

  python -m train.bench                                   (small config, every model; one GPU)
  python -m train.bench --config tiny --steps 3           (CPU-sized)
  python -m train.bench --models video,vlm --batch 128 --out results/train_bench.json

Training: `make_optimizer`, `create_train_state` and `make_train_step` of `train.loop`, jitted with
the loop's shardings (batch split over every device, params replicated or FSDP) and the loss the
entry point binds; batches are uint8 images, int32 tokens of the config's text lengths (world
texts, vocabulary as `train.common.prepare` builds it) and float32 labels, made once on the host.
Times are after compilation and one warm-up step, best of `--repeats` runs of `--steps` steps.
FLOPs per step are XLA's cost analysis of the compiled step (no loops in it, so nothing is
undercounted) times the device count: the cost analysis is per device, and replicated optimiser
work is counted on every device. `peak_fraction` divides the achieved FLOP/s by the measured peak
of one device times the device count.

Sampling runs unsharded on the default device: `video.sample` with the config's eval DDIM steps and
guidance (FLOPs: `video.flops_per_sample` x steps x CFG passes), and `vlm.sample_actions` at the
planner's default temperature (FLOPs: `vlm.flops_per_sample(config, "sample")`).
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import ml_collections
import numpy as np

import configs as experiments
from envs.tabletop import tasks
from train import common, configs, loop
from vlp_jax import registry, sharding
from vlp_jax.flops import best_seconds, compiled_flops, matmul_peak, record_row
from vlp_jax.models import policy, video, vlm
from vlp_jax.models.layers import to_float_images
from vlp_jax.text import with_vocab_size

MODELS = registry.MODEL_NAMES
# PlanConfig.temperature's default; train does not import plan, so the value is repeated here.
PLANNER_TEMPERATURE = 0.3


def _tokens(tokenizer, rng: np.random.Generator, texts: list[str], batch_size: int, length: int):
    return tokenizer.encode(list(rng.choice(texts, batch_size)), length)  # int32 [B, length]


def synthetic_batch(
    config: ml_collections.ConfigDict, tokenizer, rng: np.random.Generator, batch_size: int
) -> dict[str, np.ndarray]:
    """A host batch of the keys, shapes and dtypes the model's entry point feeds the loop."""
    m = config.model
    texts = {"instruction": tasks.all_instruction_texts(), "goal": tasks.all_goal_texts()}
    image_size = tuple(m.image_size) if "image_size" in m else (m.height, m.width)
    image = lambda *lead: rng.integers(0, 256, (*lead, *image_size, 3), dtype=np.uint8)  # noqa
    b = batch_size
    family = registry.get(config.model_name).family
    if family == "video":
        return {
            "first_frame": image(b),  # uint8 [B, H, W, 3]
            "clip": image(b, m.frames),  # uint8 [B, S, H, W, 3]
            "text": _tokens(tokenizer, rng, texts[config.data.text], b, m.text.max_len),
        }
    if family == "vlm":
        return {
            "image": image(b),  # uint8 [B, H, W, 3]
            "goal": _tokens(tokenizer, rng, texts["goal"], b, m.goal_len),  # int32 [B, Lg]
            "action_text": _tokens(tokenizer, rng, texts["instruction"], b, m.action_len),
            "steps_to_go": rng.integers(0, 200, b).astype(np.float32),  # [B]
        }
    action = rng.uniform(-m.action_scale, m.action_scale, (b, m.action_dim)).astype(np.float32)
    # The proprioception the policy reads, as one flat block per key ([B, state_dim] in all).
    keys = policy.option(m, "state_keys")
    sizes = np.array_split(np.arange(policy.state_dim(m)), len(keys)) if keys else []
    state = {
        k: rng.uniform(-0.5, 0.5, (b, len(i))).astype(np.float32)
        for k, i in zip(keys, sizes, strict=True)
    }
    if m.kind == "language":
        text = _tokens(tokenizer, rng, texts[config.data.text], b, m.text_len)  # int32 [B, L]
        return {"image": image(b), "text": text, "action": action, **state}
    return {"image": image(b), "goal_image": image(b), "action": action, **state}  # [B, 2] m


def _bind(config: ml_collections.ConfigDict):
    """(init_fn, loss_fn) of the model, bound as its entry point binds them."""
    m = config.model
    spec = registry.get(config.model_name)
    module = spec.module
    if spec.family == "video":
        image_keys = ("first_frame", "clip")
    elif spec.kind in ("goal", "inverse"):
        image_keys = ("image", "goal_image")
    else:  # the VLM and the language policies see one image
        image_keys = ("image",)

    def loss_fn(params, batch, rng):
        return module.loss(params, m, common.to_float(batch, image_keys), rng)

    return (lambda rng: module.init(m, rng)), loss_fn


def _bench_train(config, tokenizer, batch_size: int, steps: int, repeats: int, devices=None):
    """(row fields, trained params) for the jitted train step of `config`, data-parallel over
    `devices` (default: every visible device)."""
    mesh = sharding.make_mesh(devices)
    init_fn, loss_fn = _bind(config)
    tx, schedule = loop.make_optimizer(config)
    init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
    create = lambda i, t: loop.create_train_state(init_fn(i), tx, t)  # noqa: E731
    state_shardings = sharding.param_shardings(
        jax.eval_shape(create, init_rng, train_rng), mesh, fsdp=bool(config.get("fsdp", False))
    )
    state = jax.jit(create, out_shardings=state_shardings)(init_rng, train_rng)
    host_batch = synthetic_batch(config, tokenizer, np.random.default_rng(config.seed), batch_size)
    batch = sharding.shard_batch(host_batch, mesh)
    start = time.perf_counter()
    train_step = (
        jax.jit(
            loop.make_train_step(loss_fn, tx, schedule, config.ema_decay),
            in_shardings=(state_shardings, sharding.batch_sharding(mesh)),
            out_shardings=(state_shardings, sharding.replicated(mesh)),
            donate_argnums=0,
        )
        .lower(state, batch)
        .compile()
    )
    compile_s = time.perf_counter() - start
    flops = compiled_flops(train_step) * mesh.size

    def run(n: int):
        nonlocal state
        for _ in range(n):
            state, metrics = train_step(state, batch)
        jax.block_until_ready((state, metrics))
        return metrics

    loss = float(run(1)["loss"])  # warm-up
    if not math.isfinite(loss):
        raise FloatingPointError(f"{config.model_name}: loss {loss} on the synthetic batch")
    seconds = best_seconds(lambda: run(steps), repeats) / steps
    fields = {
        "devices": mesh.size,
        "train_compile_s": compile_s,
        "train_step_s": seconds,
        "train_samples_per_s": batch_size / seconds,
        "train_flops_per_step": flops,
        "train_tflops": flops / seconds / 1e12,
    }
    return fields, state.params


def _bench_sampler(config, tokenizer, params, batch_size: int, repeats: int) -> dict:
    """Row fields of the model's sampler on the default device; {} for models without one."""
    m = config.model
    host = synthetic_batch(config, tokenizer, np.random.default_rng(config.seed + 1), batch_size)
    params = jax.device_put(params, jax.devices()[0])
    key = jax.random.key(config.seed)
    family = registry.get(config.model_name).family
    if family == "video":
        steps, guidance = config.eval.ddim_steps, config.eval.guidance
        sample = jax.jit(
            lambda p, r, first, text: video.sample(
                p, m, r, to_float_images(first), text, steps, guidance
            )
        )
        args = (params, key, host["first_frame"], host["text"])
        passes = 1 if guidance == 1.0 else 2  # CFG batches a conditional and an unconditional pass
        per_item = video.flops_per_sample(m) * steps * passes
        unit = "clips"
    elif family == "vlm":
        sample = jax.jit(
            lambda p, r, image, goal: vlm.sample_actions(
                p, m, r, to_float_images(image), goal, PLANNER_TEMPERATURE, m.action_len
            )
        )
        args = (params, key, host["image"], host["goal"])
        per_item = vlm.flops_per_sample(m, "sample")
        unit = "actions"
    else:
        return {}
    start = time.perf_counter()
    sample = sample.lower(*args).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(sample(*args))
    seconds = best_seconds(lambda: jax.block_until_ready(sample(*args)), repeats)
    return {
        "sampler_unit": unit,
        "sampler_batch": batch_size,
        "sampler_compile_s": compile_s,
        f"sampler_{unit}_per_s": batch_size / seconds,
        "sampler_flops_per_item": per_item,
        "sampler_tflops": per_item * batch_size / seconds / 1e12,
    }


def bench_model(
    model: str,
    config_name: str,
    tokenizer,
    batch_size: int | None,
    steps: int,
    sample_batch: int,
    repeats: int,
    peak: float,
    overrides=(),
) -> dict:
    """One row of the table: training throughput and FLOPs, and the sampler's where it has one.
    `overrides` are "KEY=VALUE" settings of the model's config (`--config.KEY=VALUE`)."""
    config = configs.get_config(model, config_name, overrides)
    config = with_vocab_size(config, tokenizer.vocab_size)
    batch_size = batch_size or config.batch_size
    train, params = _bench_train(config, tokenizer, batch_size, steps, repeats)
    row = {"model": model, "batch": batch_size, **train}
    row["peak_fraction"] = train["train_tflops"] * 1e12 / (peak * train["devices"])
    sampler = _bench_sampler(config, tokenizer, params, sample_batch, repeats)
    if sampler:
        sampler["sampler_peak_fraction"] = sampler["sampler_tflops"] * 1e12 / peak
    return row | sampler


def _format(row: dict) -> str:
    unit = row.get("sampler_unit")
    sampled = (
        f"{row[f'sampler_{unit}_per_s']:>10.1f} {unit:<7} {row['sampler_tflops']:>9.4f} "
        f"{100 * row['sampler_peak_fraction']:>7.2f}"
        if unit
        else f"{'-':>10} {'':<7} {'-':>9} {'-':>7}"
    )
    return (
        f"{row['model']:<18} {row['batch']:>5} {row['train_samples_per_s']:>10.1f} "
        f"{row['train_flops_per_step'] / 1e9:>10.2f} {row['train_tflops']:>8.4f} "
        f"{100 * row['peak_fraction']:>7.2f} {row['train_compile_s']:>8.1f}  {sampled}"
    )


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(
        prog="python -m train.bench", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--models", default=",".join(MODELS), help=f"comma-separated subset of {','.join(MODELS)}"
    )
    experiments.add_argument(parser, default="small")
    parser.add_argument(
        "--batch", type=int, default=None, help="training batch size (default: the config's)"
    )
    parser.add_argument("--steps", type=int, default=10, help="timed training steps per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best counts")
    parser.add_argument(
        "--sample-batch",
        type=int,
        default=None,
        help="clips or actions sampled at once (default 32; 2 on CPU)",
    )
    parser.add_argument("--out", help="write the rows as JSON here")
    rest, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(rest)
    models = [m for m in args.models.split(",") if m]
    unknown = sorted(set(models) - set(MODELS))
    if unknown:
        parser.error(f"unknown models {unknown}; choose from {', '.join(MODELS)}")
    for name in ("steps", "repeats", "batch", "sample_batch"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be a positive int, got {value}")
    cpu = jax.default_backend() == "cpu"
    sample_batch = args.sample_batch or (2 if cpu else 32)

    device = f"{common.device_description()} ({jax.default_backend()})"
    peak = matmul_peak(1024 if cpu else 8192)
    tokenizer = common.build_tokenizer()  # every world text: the vocabulary `prepare` builds
    print(
        f"device: {device}; config {args.config}; measured matmul peak (bf16; f32 on a CPU) "
        f"{peak / 1e12:.3f} TFLOP/s per device; vocab {tokenizer.vocab_size}"
    )
    print(
        f"{'model':<18} {'batch':>5} {'samples/s':>10} {'GFLOP/step':>10} {'TFLOP/s':>8} "
        f"{'peak %':>7} {'compile':>8}  {'sampled/s':>10} {'':<7} {'TFLOP/s':>9} {'peak %':>7}"
    )
    rows = []
    for model in models:
        row = {"device": device, "config": args.config} | bench_model(
            model,
            args.config,
            tokenizer,
            args.batch,
            args.steps,
            sample_batch,
            args.repeats,
            peak,
            overrides,
        )
        record_row(rows, row, _format(row), args.out)
    if args.out:
        print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
