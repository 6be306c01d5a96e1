"""Planner benchmark: wall time, clips/s, model FLOPs, share of a measured matmul peak, and the
speed-up of the jitted program over plan/reference.py, side by side in one run.

  python -m plan.bench --out results/plan_bench.json            (paper setting + sweep; accelerator)
  python -m plan.bench --quick --out /tmp/plan_bench.json       (CPU-sized: tiny horizon and steps)
  python -m plan.bench --bundle DIR                             (real models instead of stand-ins)

FLOPs: `xla_flops` is XLA's cost_analysis of the compiled plan, which counts a loop body once;
`model_flops` counts every matmul and convolution in the program's jaxpr, multiplying scan bodies by
their length (a while loop of unknown trip count is counted once). Peak fractions use
model_flops.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from plan import search, stand_in
from plan.config import SETTINGS, PlanConfig
from plan.reference import plan_reference
from vlp_jax import checks, errors
from vlp_jax.flops import best_seconds, compiled_flops, matmul_peak, record_row

PAPER = SETTINGS["video_plans"]  # B=2, A=4, D=4, H=16, 64 DDIM steps
SWEEP = ((1, 1, 1), (1, 4, 4), (2, 4, 4), (4, 4, 4), (2, 8, 8))
QUICK_SWEEP = ((1, 1, 1), (2, 2, 2), (2, 4, 4))


def _sub_jaxprs(value):
    """The jaxprs inside an equation parameter (closed or open, alone or in a tuple)."""
    if hasattr(value, "eqns"):
        return [value]
    if hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
        return [value.jaxpr]
    if isinstance(value, tuple | list):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def matmul_flops(jaxpr) -> float:
    """FLOPs of every dot_general and conv_general_dilated in `jaxpr`, scans times their length,
    conditionals at their most expensive branch."""
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        out = eqn.outvars[0].aval.shape if eqn.outvars else ()
        if name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            total += 2.0 * math.prod(out) * math.prod(lhs[i] for i in contract)
        elif name == "conv_general_dilated":
            rhs = eqn.invars[1].aval.shape
            spec = eqn.params["dimension_numbers"].rhs_spec  # (out features, in features, *spatial)
            total += 2.0 * math.prod(out) * rhs[spec[1]] * math.prod(rhs[i] for i in spec[2:])
        inner = [matmul_flops(j) for v in eqn.params.values() for j in _sub_jaxprs(v)]
        if name == "cond":
            total += max(inner, default=0.0)
        else:
            total += sum(inner) * (eqn.params["length"] if name == "scan" else 1)
    return total


def bench_config(
    bundle, config: PlanConfig, problems: int, repeats: int, peak: float, reference: bool
) -> dict:
    """One row of the table for `config` on `problems` problems."""
    rng = np.random.default_rng(0)
    images = np.asarray(stand_in.render(rng.uniform(0, 1, problems), bundle.image_shape) * 255)
    images = images.astype(np.uint8)  # [N, h, w, 3]
    goals = [stand_in.goal_text(int(k)) for k in rng.integers(0, 11, problems)]
    keys = jax.random.split(jax.random.key(1), problems)
    run = lambda: search.plan(bundle, images, goals, config, keys)
    start = time.perf_counter()
    run()  # compiles
    compile_seconds = time.perf_counter() - start
    plan_seconds = best_seconds(run, repeats)

    f32_images, goal_tokens = search.prepare_inputs(bundle, images, goals, config)
    program = search.bundle_program(bundle, config, tuple(jax.devices()))
    arguments = (bundle.params, jnp.asarray(f32_images), jnp.asarray(goal_tokens), keys)
    xla_flops = compiled_flops(program.lower(*arguments).compile())
    model_flops = matmul_flops(jax.make_jaxpr(program)(*arguments).jaxpr)

    clips = problems * config.horizon * config.beams * config.text_branch * config.video_branch
    reference_seconds = float("nan")
    if reference:
        # Compile the reference's per-call jits first (every call is one candidate, so a 1-step,
        # 1-candidate plan has the same shapes), then time it like the jitted program.
        warm = dataclasses.replace(config, beams=1, text_branch=1, video_branch=1, horizon=1)
        plan_reference(bundle, images[:1], goals[:1], warm, keys[:1])
        reference_seconds = best_seconds(
            lambda: plan_reference(bundle, images, goals, config, keys), 1
        )
    return {
        "config": dataclasses.asdict(config) | {"problems": problems},
        "plan_seconds": plan_seconds,
        "compile_seconds": compile_seconds,
        "clips_per_second": clips / plan_seconds,
        "model_flops": model_flops,
        "xla_flops": xla_flops,
        "matmul_peak_fraction": model_flops / plan_seconds / peak,
        "reference_seconds": reference_seconds,
        "speedup_vs_reference": reference_seconds / plan_seconds,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m plan.bench", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--quick", action="store_true", help="CPU-sized run: tiny horizon and steps"
    )
    parser.add_argument("--bundle", help="trained bundle directory (default: conv stand-in models)")
    parser.add_argument("--out", help="write the rows as JSON here")
    parser.add_argument(
        "--problems", type=checks.positive_int, default=1, help="N problems planned at once"
    )
    parser.add_argument("--repeats", type=checks.positive_int, default=3)
    parser.add_argument(
        "--width", type=checks.positive_int, default=64, help="channels of the stand-in video model"
    )
    parser.add_argument("--no-reference", action="store_true", help="skip the reference timings")
    parser.add_argument(
        "--settings",
        help="B x A x D x H settings to time, e.g. '2x4x4x16,1x1x1x16,2x4x4x2' (default: the paper "
        "setting and a (B, A, D) sweep at its horizon)",
    )
    parser.add_argument(
        "--reference-max-horizon",
        type=checks.positive_int,
        default=None,
        help="time the reference only for settings with horizon <= this (it is slow; the speed-up "
        "is then reported on those rows, both sides measured at the same horizon)",
    )
    args = parser.parse_args(argv)

    if args.bundle:
        from vlp_jax import bundle as bundle_module

        if not hasattr(bundle_module, "load"):
            raise SystemExit("vlp_jax.bundle.load is not available yet: run without --bundle")
        bundle = bundle_module.load(args.bundle)
    else:
        bundle = stand_in.conv_bundle(
            width=8 if args.quick else args.width, clip_len=4 if args.quick else 16
        )
    base = dataclasses.replace(PAPER, horizon=2, ddim_steps=4) if args.quick else PAPER
    sweep = QUICK_SWEEP if args.quick else SWEEP
    if args.settings:
        settings = [tuple(int(v) for v in item.split("x")) for item in args.settings.split(",")]
        if any(len(s) != 4 for s in settings):
            raise SystemExit(f"--settings takes BxAxDxH items, got {args.settings!r}")
        configs = [
            dataclasses.replace(base, beams=b, text_branch=a, video_branch=d, horizon=h)
            for b, a, d, h in settings
        ]
    else:
        configs = [base] + [
            dataclasses.replace(base, beams=b, text_branch=a, video_branch=d)
            for b, a, d in sweep
            if (b, a, d) != (base.beams, base.text_branch, base.video_branch)
        ]
    device = f"{jax.device_count()} x {jax.devices()[0].device_kind} ({jax.default_backend()})"
    peak = matmul_peak(1024 if args.quick or jax.default_backend() == "cpu" else 8192)
    print(f"device: {device}; measured matmul peak (bf16; f32 on a CPU) {peak / 1e12:.2f} TFLOP/s")
    header = (
        f"{'B':>2} {'A':>2} {'D':>2} {'H':>3} {'steps':>5} {'plan s':>8} {'compile s':>9} "
        f"{'clips/s':>9} {'GFLOP/plan':>11} {'peak %':>7} {'ref s':>8} {'speed-up':>8}"
    )
    print(header)
    rows = []
    for config in configs:
        reference = not args.no_reference and (
            args.reference_max_horizon is None or config.horizon <= args.reference_max_horizon
        )
        row = {"device": device} | bench_config(
            bundle, config, args.problems, args.repeats, peak, reference
        )
        line = (
            f"{config.beams:>2} {config.text_branch:>2} {config.video_branch:>2} "
            f"{config.horizon:>3} "
            f"{config.ddim_steps:>5} {row['plan_seconds']:>8.3f} {row['compile_seconds']:>9.1f} "
            f"{row['clips_per_second']:>9.1f} {row['model_flops'] / 1e9:>11.2f} "
            f"{100 * row['matmul_peak_fraction']:>7.2f} {row['reference_seconds']:>8.2f} "
            f"{row['speedup_vs_reference']:>8.1f}"
        )
        record_row(rows, row, line, args.out)
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":
    errors.run_main(main)
