"""Controlled comparisons of the video recipe, side by side on the learning curve's clips.

    python -m eval.video_ablations --workdir workdirs/video_curve_cpu --step 2750 \\
        --out results/video_ablations_cpu

Each row is one checkpoint of a training run sampled one way, measured exactly as
`eval.video_curve` measures a point (the same held-out clips, seed and shipped judge): the
probed last-frame block error over all blocks and for the block the instruction names, PSNR
and SSIM, beside copying the first frame. The sampler rows change nothing in training, so they
cost the same wall time to train as the run they sample (its steps and clips seen are in each
row); they vary what the issue lists for the sampler: the DDIM steps, the guidance scale and
thresholding small residuals (`residual_threshold`: what the model leaves nearly unchanged stays
exactly the first frame's). `--rows` takes NAME:KEY=VALUE,KEY=VALUE entries; the default set is
below. Rows already in OUT.json for the same checkpoint and clips are kept, so a rerun adds only
new ones. Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from eval import judge
from eval import video_curve as VC
from train import common
from vlp_jax import bundle as bundle_module
from vlp_jax import checkpoint, checks, data, errors
from vlp_jax.files import save_json

DEFAULT_ROWS = (
    "as trained:",
    "threshold 0.25:residual_threshold=0.25",
    "threshold 0.5:residual_threshold=0.5",
    "guidance 1:guidance=1.0",
    "guidance 4:guidance=4.0",
    "16 DDIM steps:sample_steps=16",
    "guidance 4, threshold 0.5:guidance=4.0,residual_threshold=0.5",
)
_KINDS = {"residual_threshold": float, "guidance": float, "sample_steps": int}


def parse_row(text: str) -> tuple[str, dict]:
    """"NAME:KEY=VALUE,..." -> (NAME, {KEY: value}); one-line ValueError on anything else."""
    name, sep, body = text.partition(":")
    if not sep or not name.strip():
        raise ValueError(f"a row is NAME:KEY=VALUE,... (KEY one of {sorted(_KINDS)}), got {text!r}")
    values = {}
    for item in filter(None, (p.strip() for p in body.split(","))):
        key, eq, value = item.partition("=")
        if not eq or key not in _KINDS:
            raise ValueError(f"row {name!r}: {item!r} is not KEY=VALUE with KEY one of "
                             f"{sorted(_KINDS)}")
        try:
            values[key] = _KINDS[key](value)
        except ValueError:
            raise ValueError(f"row {name!r}: {key} must be a {_KINDS[key].__name__}, "
                             f"got {value!r}") from None
        if values[key] < 0 or (key == "sample_steps" and values[key] < 1):
            raise ValueError(f"row {name!r}: {key} must be positive, got {value!r}")
    return name.strip(), values


def table(report: dict) -> str:
    b = report["baselines"]
    cm = lambda v: f"{100 * v:.2f}"  # noqa: E731
    lines = [
        f"# Video recipe ablations: {report['workdir']} ({report['model']})",
        "",
        "Commands: " + "; ".join(f"`{c}`" for c in dict.fromkeys(
            r.get("command", report["command"]) for r in report["rows"])) + ". "
        f"{report['clips']} held-out clips of `{report['data']}`"
        f" (seed {report['seed']}), blocks read by the shipped judge `{report['judge']}` "
        f"(its error on the true last frames: {cm(b['judge_error_on_true_frames_m'])} cm); "
        f"hardware: {report['device']}. A sampler row costs no training: its steps and clips "
        f"seen (steps x batch {report['batch_size']}) are the checkpoint's, and 'measure' is "
        f"the time to sample and read its clips. Lower is better for the errors, higher for "
        f"PSNR and SSIM; bold: beats copying the first frame.",
        "",
        "| row | step | clips seen | sampler | all blocks (cm) | named block (cm) | PSNR (dB) "
        "| SSIM | measure (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def cell(value, base, higher, fmt):
        text = fmt(value)
        return f"**{text}**" if (value > base if higher else value < base) else text

    for r in report["rows"]:
        sampler = ", ".join(f"{k} {v}" for k, v in r["sampler"].items()) or "the model's own"
        lines.append(
            f"| {r['name']} | {r['step']} | {r['clips_seen']} | {sampler} | "
            f"{cell(r['block_error_m'], b['copy_block_error_m'], False, cm)} | "
            f"{cell(r.get('named_block_error_m', float('nan')), b.get('copy_named_block_error_m', float('nan')), False, cm)} | "  # noqa: E501
            f"{cell(r['psnr'], b['copy_psnr'], True, lambda v: f'{v:.2f}')} | "
            f"{cell(r['ssim'], b['copy_ssim'], True, lambda v: f'{v:.3f}')} | {r['measure_s']} |"
        )
    lines.append(
        f"| copy the first frame | - | - | - | {cm(b['copy_block_error_m'])} | "
        f"{cm(b.get('copy_named_block_error_m', float('nan')))} | {b['copy_psnr']:.2f} | "
        f"{b['copy_ssim']:.3f} | - |"
    )
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.video_ablations",
                                description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True, help="the training workdir")
    p.add_argument("--model", default="video", choices=("video", "unipi"))
    p.add_argument("--step", type=checks.positive_int, action="append",
                   help="checkpoint(s) to sample (default: the newest)")
    p.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS),
                   help="NAME:KEY=VALUE,... (keys: " + ", ".join(sorted(_KINDS)) + ")")
    p.add_argument("--out", default="workdirs/results/video_ablations")
    p.add_argument("--judge", default="results/judge.npz")
    p.add_argument("--data", default=None, help="dataset (default: the run's own)")
    p.add_argument("--clips", type=checks.positive_int, default=256)
    p.add_argument("--seed", type=checks.seed, default=0)
    args = p.parse_args(argv)
    rows = [parse_row(r) for r in args.rows]
    ckpt_dir = checkpoint.checkpoint_dir(os.path.join(args.workdir, args.model))
    steps = checkpoint.all_steps(ckpt_dir)
    if not steps:
        raise checkpoint.CheckpointNotFoundError(f"no checkpoint of {args.model} in {ckpt_dir}")
    wanted = args.step or [steps[-1]]
    missing = sorted(set(wanted) - set(steps))
    if missing:
        raise ValueError(f"no checkpoint at step(s) {missing} in {ckpt_dir} (it has {steps})")
    saved = checkpoint.restore_params(ckpt_dir, items=()).config
    data_path = args.data or saved["data"]["path"]
    probe = judge.StateProbe.load(args.judge)
    val = data.load_flat(data_path, data.EVAL_SPLIT, progress=False)
    first = bundle_module.load_model(args.workdir, args.model, step=wanted[0])
    batch = VC.held_out_clips(val, first.config, saved["data"], args.clips, args.seed)
    json_path = args.out + ".json"
    report = {"rows": []}
    if os.path.exists(json_path):
        with open(json_path) as f:
            old = json.load(f)
        if (old.get("workdir"), old.get("clips"), old.get("seed"), old.get("judge_digest")) == (
                args.workdir, args.clips, args.seed, probe.digest()):
            report = old
    command = "python -m eval.video_ablations " + " ".join(
        argv if argv is not None else sys.argv[1:])
    report.update({
        "command": command,
        "workdir": args.workdir, "model": args.model, "data": data_path, "clips": args.clips,
        "seed": args.seed, "judge": args.judge, "judge_digest": probe.digest(),
        "device": common.device_description(), "batch_size": int(saved["batch_size"]),
        "baselines": VC.baselines(val, batch, probe),
    })
    done = {(r["name"], r["step"]) for r in report["rows"]}
    for step in wanted:
        for name, sampler in rows:
            if (name, step) in done:
                continue
            t0 = time.time()
            scores = VC.measure_step(args.workdir, args.model, step, val, batch, probe,
                                     args.seed, sampler=sampler)
            row = {"name": name, "step": step, "clips_seen": step * report["batch_size"],
                   "sampler": sampler, **scores, "measure_s": round(time.time() - t0, 1),
                   "command": command}
            report["rows"].append(row)
            save_json(json_path, report)
            with open(args.out + ".md", "w") as f:
                f.write(table(report))
            print(f"{name} @ {step}: " + " ".join(
                f"{k} {v:.4g}" for k, v in scores.items()), flush=True)
    save_json(json_path, report)
    with open(args.out + ".md", "w") as f:
        f.write(table(report))
    print(table(report))
    print(f"wrote {args.out}.json and .md")
    return report


if __name__ == "__main__":
    errors.run_main(main)
