"""Scaling benchmark: training samples/s and planning plans/s and clips/s against device count.

  python -m train.scaling --out results/scaling.json                  (video model, small config)
  python -m train.scaling --config tiny --counts 1,2,4,8 --horizon 1  (CPU-sized)
  python -m train.scaling --fsdp --bundle DIR --problems-per-device 4

For every device count k in `--counts` (those above the visible device count are skipped), on the
first k devices of `jax.devices()`:

  train  the real jitted train step of `train.loop` for `--model` (`train.bench._bench_train`:
         synthetic batches, best of `--repeats` runs of `--steps` steps after one warm-up step),
         data-parallel over a k-device mesh with a global batch of k x `--per-device-batch`;
         params replicated, or FSDP-sharded with `--fsdp`.
  plan   `plan.search.plan(..., devices=jax.devices()[:k])` on N = k x `--problems-per-device`
         problems at the `--beams --text-branch --video-branch --horizon --ddim-steps` PlanConfig,
         with the conv stand-in bundle (`plan.stand_in.conv_bundle`) or a trained `--bundle DIR`;
         best of `--repeats` calls after the compiling one. clips/s counts N*H*B*A*D clips a plan.

`compile_s` is the train step's compile time, and the first plan call's time (compile + one run).

Weak scaling: the work per device is fixed, so ideal throughput grows as k. The table's efficiency
is (throughput_k / k) / throughput_1 (per kind; when 1 is not among the counts, the smallest count
measured is the base, per device). On CPU the "devices" are host-platform devices forced with
XLA_FLAGS=--xla_force_host_platform_device_count=8 that share the machine's few cores, so their
efficiency measures nothing about real scaling (it falls roughly as 1/k); only accelerator runs,
one device per chip, say how the program scales.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import jax
import numpy as np

import configs as experiments
from plan import search, stand_in
from plan.config import PlanConfig, add_plan_flags, plan_from_flags
from train import bench, common, configs
from vlp_jax.flops import best_seconds, record_row
from vlp_jax.text import with_vocab_size


def train_row(config, tokenizer, k: int, per_device_batch: int, steps: int, repeats: int) -> dict:
    """The train row for the first k devices: the global batch is k x per_device_batch."""
    batch = k * per_device_batch
    fields, _ = bench._bench_train(
        config, tokenizer, batch, steps, repeats, devices=jax.devices()[:k]
    )
    return {
        "kind": "train",
        "model": config.model_name,
        "fsdp": bool(config.get("fsdp", False)),
        "batch": batch,
        "per_device_batch": per_device_batch,
        "samples_per_s": fields["train_samples_per_s"],
        "step_s": fields["train_step_s"],
        "compile_s": fields["train_compile_s"],
        "tflops": fields["train_tflops"],
    }


def plan_row(bundle, config: PlanConfig, k: int, problems_per_device: int, repeats: int) -> dict:
    """The plan row for the first k devices: N = k x problems_per_device problems at once."""
    n = k * problems_per_device
    rng = np.random.default_rng(0)
    images = np.asarray(stand_in.render(rng.uniform(0, 1, n), bundle.image_shape) * 255)
    images = images.astype(np.uint8)  # [N, h, w, 3]
    goals = [stand_in.goal_text(int(t)) for t in rng.integers(0, 11, n)]
    keys = jax.random.split(jax.random.key(1), n)
    devices = jax.devices()[:k]

    def run():
        return jax.block_until_ready(search.plan(bundle, images, goals, config, keys, devices))

    compile_s = best_seconds(run, 1)  # the first call compiles
    seconds = best_seconds(run, repeats)
    clips = n * config.horizon * config.beams * config.text_branch * config.video_branch
    return {
        "kind": "plan",
        "problems": n,
        "problems_per_device": problems_per_device,
        "plan_config": dataclasses.asdict(config),
        "plan_s": seconds,
        "compile_s": compile_s,
        "plans_per_s": n / seconds,
        "clips_per_s": clips / seconds,
    }


def throughput(row: dict) -> float:
    return row["samples_per_s"] if row["kind"] == "train" else row["plans_per_s"]


def efficiency(row: dict, rows: list[dict]) -> float:
    """(throughput_k / k) / per-device throughput of the smallest count of the same kind."""
    base = min((r for r in rows if r["kind"] == row["kind"]), key=lambda r: r["devices"])
    return (throughput(row) / row["devices"]) / (throughput(base) / base["devices"])


def _format(row: dict) -> str:
    if row["kind"] == "train":
        rate, clips = f"{row['samples_per_s']:>10.2f} samples/s", f"{'-':>10}"
        size = f"batch {row['batch']:>4}"
    else:
        rate, clips = f"{row['plans_per_s']:>10.3f} plans/s  ", f"{row['clips_per_s']:>10.1f}"
        size = f"N {row['problems']:>8}"
    return (
        f"{row['kind']:<6} {row['devices']:>7} {size}  {rate} {clips} "
        f"{row['efficiency']:>10.3f} {row['compile_s']:>9.1f}"
    )


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


# The search each device plans in the scaling benchmark.
SCALING_PLAN = {"beams": 2, "text_branch": 2, "video_branch": 2, "horizon": 2, "ddim_steps": 8}


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(
        prog="python -m train.scaling", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--counts", default="1,2,4,8", help="device counts, comma-separated")
    parser.add_argument("--kinds", default="train,plan", help="train, plan or both")
    parser.add_argument("--model", default="video", choices=bench.MODELS)
    experiments.add_argument(parser, default="small")
    parser.add_argument("--per-device-batch", type=int, default=4)
    parser.add_argument("--fsdp", action="store_true", help="FSDP-shard params and moments")
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best counts")
    parser.add_argument("--bundle", help="trained bundle directory (default: conv stand-in)")
    parser.add_argument("--width", type=int, default=32, help="channels of the stand-in model")
    parser.add_argument("--clip-len", type=int, default=16, help="frames of a stand-in clip")
    parser.add_argument("--problems-per-device", type=int, default=1)
    add_plan_flags(parser, defaults=SCALING_PLAN, fields=tuple(SCALING_PLAN))
    parser.add_argument("--out", help="write the rows as JSON here")
    rest, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(rest)
    for name in (
        "per_device_batch", "steps", "repeats", "width", "clip_len", "problems_per_device",
    ):  # fmt: skip
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be a positive int")
    kinds = [k for k in args.kinds.split(",") if k]
    if not kinds or set(kinds) - {"train", "plan"}:
        parser.error(f"--kinds takes train and/or plan, got {args.kinds!r}")
    visible = jax.device_count()
    counts = sorted({k for k in _ints(args.counts) if 1 <= k <= visible})
    if not counts:
        parser.error(f"no count in {args.counts!r} is between 1 and the {visible} visible devices")
    plan_config = plan_from_flags(args, PlanConfig(), fields=tuple(SCALING_PLAN))

    kind = jax.devices()[0].device_kind
    device = f"{visible}x {kind} ({jax.default_backend()})"
    tokenizer = config = bundle = None
    if "train" in kinds:
        tokenizer = common.build_tokenizer()
        config = with_vocab_size(
            configs.get_config(args.model, args.config, overrides), tokenizer.vocab_size
        )
        with config.unlocked():
            config.fsdp = args.fsdp
    if "plan" in kinds:
        if args.bundle:
            from vlp_jax import bundle as bundle_module

            bundle = bundle_module.load(args.bundle)
        else:
            bundle = stand_in.conv_bundle(width=args.width, clip_len=args.clip_len)
    parts = {
        "train": f"train {args.model} ({args.config}, {args.per_device_batch}/device"
        f"{', fsdp' if args.fsdp else ''})",
        "plan": f"plan {'bundle ' + args.bundle if args.bundle else 'conv stand-in'} "
        f"B={args.beams} A={args.text_branch} D={args.video_branch} H={args.horizon} "
        f"steps={args.ddim_steps}, {args.problems_per_device} problem(s)/device",
    }
    print(f"devices: {device}, counts {counts}; " + "; ".join(parts[k] for k in kinds))
    print(
        f"{'kind':<6} {'devices':>7} {'size':<10}  {'throughput':>20} {'clips/s':>10} "
        f"{'efficiency':>10} {'compile s':>9}"
    )
    rows: list[dict] = []
    for k in counts:
        for what in kinds:
            if what == "train":
                fields = train_row(
                    config, tokenizer, k, args.per_device_batch, args.steps, args.repeats
                )
                fields["config"] = args.config
            else:
                fields = plan_row(bundle, plan_config, k, args.problems_per_device, args.repeats)
            row = {"device": kind, "devices": k, **fields}
            row["efficiency"] = efficiency(row, rows + [row])
            if not (math.isfinite(throughput(row)) and throughput(row) > 0):
                raise FloatingPointError(f"{what} on {k} devices: throughput {throughput(row)}")
            record_row(rows, row, _format(row), args.out)
    if args.out:
        print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
