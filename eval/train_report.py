"""Held-out metrics of a trained workdir next to their trivial baselines, as one JSON file.

    python -m eval.train_report --workdir workdirs/cpu --out results/train_cpu.json

Per model it collects what training measured on the validation split (train_summary.json): the
video models' PSNR/SSIM beside the copy-the-first-frame baseline, the VLM's next-instruction
exact match beside the majority instruction and its steps-to-go MAE beside a constant, the
policies' action error beside the zero action. It adds what only the state probe can say: the
block-position error of each sampled clip's last frame against the true last frame, beside the
same error of the first frame held (the copy baseline); tabletop workdirs only, as the probe
reads blocks (another scene's report says so and skips it). Every model row says whether it beats
its baseline. The file names the device, command, commit, seed and training wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import jax
import numpy as np

import envs
from eval import judge
from train import common
from vlp_jax import bundle as bundle_module
from vlp_jax import checks, data, errors, registry
from vlp_jax.files import save_json
from vlp_jax.models import video as video_model
from vlp_jax.models.layers import to_float_images

_MARGIN = 0.01  # relative margin by which a model must beat its baseline
# network family (`vlp_jax.registry`) -> [(metric, baseline metric, True when higher is better)]
_COMPARISONS = {
    "video": [("psnr", "copy_first_psnr", True), ("ssim", "copy_first_ssim", True)],
    "vlm": [
        ("exact_match", "majority_exact_match", True),
        ("value_mae_steps", "constant_value_mae_steps", False),
    ],
    "policy": [("action_mae_m", "zero_action_mae_m", False),
               ("action_mae_m", "mean_action_mae_m", False),
               ("action_mae_m", "hold_joints_mae", False),
               ("action_mae_m", "hold_targets_mae", False)],
}


def _family(model: str) -> str | None:
    return registry.MODELS[model].family if model in registry.MODELS else None


def comparisons(model: str, held_out: dict) -> list[dict]:
    """[{metric, value, baseline, baseline_value, beats_baseline}] for one model's metrics.

    A model beats its baseline only by more than 1% of the baseline's value: a policy that
    learned the mean action ties with the zero action to the third digit."""
    rows = []
    for metric, baseline, higher in _COMPARISONS.get(_family(model), []):
        if metric in held_out and baseline in held_out:
            value, base = held_out[metric], held_out[baseline]
            rows.append({
                "metric": metric, "value": value, "baseline": baseline, "baseline_value": base,
                "beats_baseline": bool(
                    value > base + _MARGIN * abs(base) if higher
                    else value < base - _MARGIN * abs(base)
                ),
            })
    return rows


def hold_baselines(path: str) -> dict[str, float]:
    """The trivial baselines of a scene whose actions are joint targets (the kitchen), over its
    validation split: "hold_joints_mae", mean |action - joints| (command the joints where they
    are), and "hold_targets_mae", mean |action - joint_targets| (keep the targets in force: the
    env's idle action, a stronger baseline since the expert's targets move smoothly). Empty for a
    scene without joint state (the tabletop)."""
    ds = data.load_flat(path, data.EVAL_SPLIT, progress=False)
    joints = ds.state.get("joints")
    if joints is None or joints.shape[1:] != ds.action.shape[1:]:
        return {}
    return {
        "hold_joints_mae": float(np.abs(ds.action - joints).mean()),
        "hold_targets_mae": float(np.abs(ds.action - ds.state["joint_targets"]).mean()),
    }


def hold_joints_mae(path: str) -> float | None:
    """hold_baselines(path)["hold_joints_mae"], None for a scene without joint state."""
    return hold_baselines(path).get("hold_joints_mae")


def probe_last_frames(workdir: str, name: str, probe, num_clips: int, seed: int) -> dict:
    """Block-position error (m) of sampled clips' last frames and of the copy baseline."""
    trained = bundle_module.load_model(workdir, name)
    saved = _saved_config(workdir, name)
    config = trained.config
    val = data.load_flat(saved["data"]["path"], data.EVAL_SPLIT, progress=False)
    text = saved["data"]["text"]
    rng = np.random.default_rng((seed, 2))
    batch = data.sample_video_clips(val, rng, num_clips, config.frames,
                                    saved["data"]["frame_stride"], text)
    tokens = trained.tokenizer.encode(batch["text"], config.text.max_len)
    sample = jax.jit(lambda p, k, f, t: video_model.sample(
        p, config, k, f, t, int(config.sample_steps), float(config.guidance)))
    clips = []
    for start in range(0, num_clips, 16):
        sl = slice(start, start + 16)
        clips.append(np.asarray(sample(trained.params, jax.random.key(seed + start),
                                       to_float_images(batch["first_frame"][sl]), tokens[sl])))
    clips = np.concatenate(clips)  # [N, S, H, W, 3] in [0, 1]
    last = (clips[:, -1] * 255.0 + 0.5).astype(np.uint8)
    truth = val.state["block_poses"][batch["index"][:, -1], :, :2]  # [N, 8, 2]
    error = lambda images: float(
        np.linalg.norm(probe.predict(images) - truth, axis=-1).mean()
    )
    model_error, copy_error = error(last), error(batch["first_frame"])
    probe_error = error(val.image[batch["index"][:, -1]])  # the probe on the true last frames
    return {
        "clips": num_clips,
        "ddim_steps": int(config.sample_steps),
        "guidance": float(config.guidance),
        "last_frame_block_error_m": model_error,
        "copy_first_block_error_m": copy_error,
        "probe_error_on_true_frames_m": probe_error,
        "beats_baseline": bool(model_error < copy_error),
    }


def _saved_config(workdir: str, name: str) -> dict:
    from vlp_jax import checkpoint

    ckpt = checkpoint.checkpoint_dir(os.path.join(workdir, name))
    return checkpoint.restore_params(ckpt, items=()).config


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m eval.train_report",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default="workdirs/cpu")
    parser.add_argument("--out", default="workdirs/results/train_report.json")
    parser.add_argument("--probe", default=None, help="saved state probe (.npz); else trained")
    parser.add_argument("--probe-steps", type=checks.positive_int, default=2000)
    parser.add_argument(
        "--clips", type=checks.positive_int, default=64, help="clips probed per video model"
    )
    parser.add_argument("--seed", type=checks.seed, default=0)
    args = parser.parse_args(argv)
    summary_path = os.path.join(args.workdir, "train_summary.json")
    if not os.path.isfile(summary_path):
        raise FileNotFoundError(f"no {summary_path}: train first (`make train CONFIG=cpu`)")
    with open(summary_path) as f:
        summary = json.load(f)
    # The state probe reads the tabletop's blocks: other scenes' clips are not probed.
    domains = {data.dataset_domain(e["data"]).name for e in summary.values() if "data" in e}
    probe = None
    if all(getattr(envs.of_data_domain(d), "block_probe", False) for d in domains):
        if args.probe:
            probe = judge.StateProbe.load(args.probe)
        else:
            print(f"training the state probe ({args.probe_steps} steps)")
            probe = judge.train_probe(jax.random.key(args.seed), args.probe_steps, progress=True)
    else:
        print(f"no state probe: it reads tabletop blocks, the data is of {sorted(domains)}")
    experiment = next((e["config"] for e in summary.values() if "config" in e), "cpu")
    # Once per dataset the policies trained on (none where the scene has no joint state).
    hold = {path: hold_baselines(path) for path in
            {e["data"] for n, e in summary.items() if _family(n) == "policy" and "data" in e}}
    models = {}
    for name, entry in summary.items():
        held_out = dict(entry["held_out"])
        if _family(name) == "policy":
            held_out.update(hold.get(entry.get("data"), {}))
            # Trained before the mean-action baseline was kept: measured now from its checkpoint.
            if "mean_action_mae_m" not in held_out and os.path.isdir(
                    os.path.join(args.workdir, name)):
                from train import policy as policy_trainer

                held_out.update({k: v for k, v in policy_trainer.measured_baselines(
                    _saved_config(args.workdir, name)).items() if k not in held_out})
        row = {"held_out": held_out, "steps": entry["steps"], "wall_s": entry["wall_s"],
               "comparisons": comparisons(name, held_out)}
        if _family(name) == "video" and probe is not None:
            print(f"probing {args.clips} sampled {name} clips")
            row["state_probe"] = probe_last_frames(args.workdir, name, probe, args.clips,
                                                   args.seed)
        models[name] = row
    report = {
        "command": f"make train CONFIG={experiment}; python -m eval.train_report " + " ".join(
            argv if argv is not None else sys.argv[1:]),
        "domain": sorted(domains),
        "workdir": args.workdir,
        "device": common.device_description(),
        "cpu": _cpu_name(),
        "commit": _commit(),
        "seed": args.seed,
        "train_wall_seconds": sum(e["wall_s"] for e in summary.values()),
        "models": models,
    }
    save_json(args.out, report)
    print(f"{'model':<18} {'metric':<18} {'value':>9} {'baseline':>9}  {'beats':<5}  baseline")
    for name, row in models.items():
        for c in row["comparisons"]:
            print(f"{name:<18} {c['metric']:<18} {c['value']:>9.4f} {c['baseline_value']:>9.4f}"
                  f"  {c['beats_baseline']!s:<5}  {c['baseline']}")
        if "state_probe" in row:
            p = row["state_probe"]
            print(f"{name:<18} {'last-frame err m':<18} {p['last_frame_block_error_m']:>9.4f} "
                  f"{p['copy_first_block_error_m']:>9.4f}  {p['beats_baseline']}")
    print(f"wrote {args.out} (training took {report['train_wall_seconds'] / 60:.1f} min)")


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return f"{line.split(':', 1)[1].strip()} x{os.cpu_count()}"
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    errors.run_main(main, prog="python -m eval.train_report")
