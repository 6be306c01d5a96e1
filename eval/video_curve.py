"""The video model's learning curve: held-out clips read by the shipped judge, beside copying.

    python -m train --model video --config configs/video_curve_cpu.py \
        --workdir workdirs/video_curve_cpu              # hours, in the background; resumable
    python -m eval.video_curve --workdir workdirs/video_curve_cpu --out results/video_curve_cpu
    python -m eval.video_curve ... --follow             # measures each checkpoint as it lands

For every checkpoint of the run (its EMA params, sampled with the model's own DDIM steps and
guidance), on one fixed set of `--clips` validation clips (seed `--seed`), it measures:

  block_error_m        mean over the 8 blocks of |judge(sampled last frame) - true last pose|
  named_block_error_m  the same for the block the clip's instruction names (the one that should
                       move), against where the expert moved it (instruction-conditioned models)
  psnr, ssim           of the sampled clip against the true clip

each beside the trivial baseline that holds the first frame (`copy_*`), and once the judge's own
error on the true last frames (`judge_error_on_true_frames_m`, the floor of the block errors).
The judge is the shipped one (`results/judge.npz`: the reader of the plan verdicts).

Writes OUT.json (the steps already measured are kept, so a rerun or `--follow` only adds new
checkpoints) and OUT.png (one panel per measure against clips seen, log scale, the baseline
dashed). `extrapolation` fits each measure linearly in log10(clips seen) over the last half of
the points (at least 3) and reports the clips at which that line meets the baseline: a rough
guide to how much more data the recipe needs, stated as such, not a prediction.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax
import ml_collections
import numpy as np

from envs.tabletop import constants as C
from eval import judge
from eval import tables as TB
from train import common
from vlp_jax import bundle as bundle_module
from vlp_jax import checkpoint, checks, data, errors, metrics
from vlp_jax.files import save_json
from vlp_jax.models import video as video_model
from vlp_jax.models.layers import to_float_images

MEASURES = (  # (key, baseline key, label, True when higher is better)
    ("block_error_m", "copy_block_error_m", "all blocks, last frame (cm)", False),
    ("named_block_error_m", "copy_named_block_error_m", "named block, last frame (cm)", False),
    ("psnr", "copy_psnr", "PSNR (dB)", True),
    ("ssim", "copy_ssim", "SSIM", True),
)
_BATCH = 32  # clips sampled per call


def named_block(text: str) -> int:
    """Index of the block an instruction names first (the mover), -1 when it names none."""
    hits = [(text.find(n), b) for b, n in enumerate(C.BLOCK_NAMES) if n in text]
    return min(hits)[1] if hits else -1


def held_out_clips(val: data.FlatDataset, config, saved_data: dict, clips: int, seed: int):
    """The fixed validation clips every checkpoint is measured on."""
    rng = np.random.default_rng((seed, 3))
    return data.sample_video_clips(val, rng, clips, config.frames, saved_data["frame_stride"],
                                   saved_data["text"])


def baselines(val: data.FlatDataset, batch: dict, probe: judge.StateProbe) -> dict:
    """Copy-the-first-frame scores and the judge's error on the true last frames."""
    last = batch["index"][:, -1]
    truth = val.state["block_poses"][last, :, :2]  # [N, 8, 2]
    named = np.array([named_block(t) for t in batch["text"]])
    copy = np.broadcast_to(batch["first_frame"][:, None], batch["clip"].shape)
    scores = _block_scores(probe, batch["first_frame"], truth, named, "copy_")
    scores.update(_image_scores(copy, batch["clip"], "copy_"))
    scores["judge_error_on_true_frames_m"] = _block_scores(
        probe, val.image[last], truth, named, "")["block_error_m"]
    scores["named_block_moved_m"] = float(np.mean(np.linalg.norm(
        truth[named >= 0, named[named >= 0]]
        - val.state["block_poses"][batch["index"][named >= 0, 0], named[named >= 0], :2],
        axis=-1))) if (named >= 0).any() else float("nan")
    return scores


def _block_scores(probe, frames, truth, named, prefix: str) -> dict:
    error = np.linalg.norm(probe.predict(frames) - truth, axis=-1)  # [N, 8]
    out = {f"{prefix}block_error_m": float(error.mean())}
    if (named >= 0).any():
        rows = np.nonzero(named >= 0)[0]
        out[f"{prefix}named_block_error_m"] = float(error[rows, named[rows]].mean())
    return out


def _image_scores(clips, truth, prefix: str) -> dict:
    a, b = to_float_images(np.asarray(clips)), to_float_images(np.asarray(truth))
    return {f"{prefix}psnr": float(np.mean(metrics.psnr(a, b))),
            f"{prefix}ssim": float(np.mean(metrics.ssim(a, b)))}


def measure_step(workdir, name, step, val, batch, probe, seed: int, sampler=None) -> dict:
    """The four measures of checkpoint `step` on the held-out clips (`sampler`: config values
    that replace the model's own, e.g. sample_steps, guidance, residual_threshold)."""
    trained = bundle_module.load_model(workdir, name, step=step)
    config = trained.config
    if sampler:
        config = ml_collections.ConfigDict(config.to_dict())
        config.update(dict(sampler))
    tokens = trained.tokenizer.encode(batch["text"], config.text.max_len)
    sample = _sampler(config)
    out = []
    for start in range(0, len(tokens), _BATCH):
        sl = slice(start, start + _BATCH)
        out.append(np.asarray(sample(trained.params, jax.random.key(seed + start),
                                     to_float_images(batch["first_frame"][sl]), tokens[sl])))
    clips = np.concatenate(out)  # [N, S, H, W, 3] in [0, 1]
    clips = (np.clip(clips, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    last = batch["index"][:, -1]
    truth = val.state["block_poses"][last, :, :2]
    named = np.array([named_block(t) for t in batch["text"]])
    scores = _block_scores(probe, clips[:, -1], truth, named, "")
    scores.update(_image_scores(clips, batch["clip"], ""))
    return scores


_SAMPLERS: dict = {}


def _sampler(config):
    key = json.dumps(config.to_dict(), sort_keys=True, default=str)
    if key not in _SAMPLERS:
        _SAMPLERS[key] = jax.jit(lambda p, k, f, t: video_model.sample(
            p, config, k, f, t, int(config.sample_steps), float(config.guidance)))
    return _SAMPLERS[key]


def extrapolate(points: list[dict], key: str, base: float, higher: bool) -> dict:
    """Where the line through the last half of the points, in log10(clips), meets `base` (the
    baseline's value)."""
    rows = [p for p in points if key in p and math.isfinite(p[key])]
    if not rows:
        return {"status": "no points"}
    better = lambda v: v > base if higher else v < base
    crossed = [p["clips_seen"] for p in rows if better(p[key])]
    if crossed:
        return {"status": "beats the baseline", "first_clips_seen": crossed[0]}
    tail = rows[len(rows) // 2:] if len(rows) >= 6 else rows[-3:]
    if len(tail) < 3:
        return {"status": "too few points"}
    x = np.log10([p["clips_seen"] for p in tail])
    y = np.array([p[key] for p in tail])
    slope, intercept = np.polyfit(x, y, 1)
    toward = slope > 0 if higher else slope < 0
    if not toward:
        return {"status": "not improving over the last points", "slope_per_decade": float(slope)}
    clips = 10 ** ((base - intercept) / slope)
    return {"status": "extrapolated", "slope_per_decade": float(slope),
            "clips_to_cross": float(clips), "fit_points": len(tail)}


def chart(path: str, report: dict) -> str:
    points = report["points"]
    panels = []
    for key, base, label, _ in MEASURES:
        scale = 100.0 if key.endswith("_m") else 1.0
        series = [(p["clips_seen"], p[key] * scale) for p in points if key in p]
        if series and base in report["baselines"]:
            panels.append((label, {"model": series}, report["baselines"][base] * scale))
    footer = (f"{report['workdir']} ({report['model']}); {report['clips']} held-out clips, seed "
              f"{report['seed']}; judge {report['judge']}; {report['device']}")
    return TB.line_chart(path, f"video model learning curve: {report['model']}", panels, footer)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m eval.video_curve",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="the training workdir")
    parser.add_argument("--model", default="video", choices=("video", "unipi"))
    parser.add_argument("--out", default="workdirs/results/video_curve",
                        help="OUT.json and OUT.png")
    parser.add_argument("--judge", default="results/judge.npz")
    parser.add_argument("--data", default=None, help="dataset (default: the run's own)")
    parser.add_argument("--clips", type=checks.positive_int, default=256)
    parser.add_argument("--seed", type=checks.seed, default=0)
    parser.add_argument("--follow", action="store_true",
                        help="keep measuring new checkpoints until the run has finished")
    parser.add_argument("--poll-s", type=checks.positive_int, default=60)
    args = parser.parse_args(argv)
    ckpt_dir = checkpoint.checkpoint_dir(os.path.join(args.workdir, args.model))
    while args.follow and not checkpoint.all_steps(ckpt_dir):
        time.sleep(args.poll_s)
    if not checkpoint.all_steps(ckpt_dir):
        raise checkpoint.CheckpointNotFoundError(f"no checkpoint of {args.model} in {ckpt_dir}")
    saved = checkpoint.restore_params(ckpt_dir, items=()).config
    data_path = args.data or saved["data"]["path"]
    probe = judge.StateProbe.load(args.judge)
    val = data.load_flat(data_path, data.EVAL_SPLIT, progress=False)
    first_step = checkpoint.all_steps(ckpt_dir)[0]
    first = bundle_module.load_model(args.workdir, args.model, step=first_step)
    batch = held_out_clips(val, first.config, saved["data"], args.clips, args.seed)
    json_path = args.out + ".json"
    report = {"points": []}
    if os.path.exists(json_path):
        with open(json_path) as f:
            old = json.load(f)
        same = (old.get("workdir") == args.workdir and old.get("clips") == args.clips
                and old.get("seed") == args.seed and old.get("judge_digest") == probe.digest())
        report = old if same else report
    report.update({
        "command": "python -m eval.video_curve " + " ".join(
            argv if argv is not None else sys.argv[1:]),
        "workdir": args.workdir, "model": args.model, "data": data_path, "clips": args.clips,
        "seed": args.seed, "judge": args.judge, "judge_digest": probe.digest(),
        "device": common.device_description(), "batch_size": int(saved["batch_size"]),
        "num_steps": int(saved["num_steps"]), "ddim_steps": int(first.config.sample_steps),
        "guidance": float(first.config.guidance),
        "baselines": baselines(val, batch, probe),
        "note": ("clips_seen = step x batch_size; the learning rate follows the run's cosine "
                 "schedule over num_steps, so early points are not those of a shorter run"),
    })
    done = {p["step"] for p in report["points"]}
    final = os.path.join(args.workdir, args.model, "final_metrics.json")
    while True:
        todo = [s for s in checkpoint.all_steps(ckpt_dir) if s not in done]
        for step in todo:
            t0 = time.time()
            scores = measure_step(args.workdir, args.model, step, val, batch, probe, args.seed)
            row = {"step": step, "clips_seen": step * report["batch_size"], **scores,
                   "measure_s": round(time.time() - t0, 1)}
            report["points"] = sorted(report["points"] + [row], key=lambda p: p["step"])
            done.add(step)
            _finish(report, args.out)
            print(" ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                           for k, v in row.items()), flush=True)
        if not args.follow or (os.path.exists(final) and not
                               set(checkpoint.all_steps(ckpt_dir)) - done):
            break
        time.sleep(args.poll_s)
    _finish(report, args.out)
    b = report["baselines"]
    print(f"{'step':>6} {'clips':>8} " + " ".join(f"{k[:14]:>14}" for k, *_ in MEASURES))
    for p in report["points"]:
        print(f"{p['step']:>6} {p['clips_seen']:>8} "
              + " ".join(f"{p.get(k, float('nan')):>14.4f}" for k, *_ in MEASURES))
    print(f"{'copy':>6} {'':>8} " + " ".join(f"{b.get(c, float('nan')):>14.4f}"
                                            for _, c, *_ in MEASURES))
    print(f"wrote {args.out}.json and .png")


def _finish(report: dict, out: str) -> None:
    report["extrapolation"] = {
        key: extrapolate(report["points"], key, report["baselines"][base], higher)
        for key, base, _, higher in MEASURES if base in report["baselines"]
    }
    save_json(out + ".json", report)
    chart(out + ".png", report)


if __name__ == "__main__":
    errors.run_main(main)
