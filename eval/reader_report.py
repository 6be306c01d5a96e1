"""How precisely a read-then-act policy's reader sees the tabletop: per object, and where it fails.

    python -m eval.reader_report --workdir bundles/cpu --data data/cpu --out results/reader_cpu.json

On held-out frames (validation split) it compares the goal policy's keypoint reader with the true
positions of its `reader_targets` (the 8 blocks, then the pusher) and reports, per object:

  error_cm       mean distance (cm) between reading and truth;
  along_yaw_cm   the mean error along the block's own heading (a moon's crescent lies behind
                 its centre along its yaw: a reader that reads the drawing shows it here), and
  across_yaw_cm  the mean error across it (a block's only; the pusher has no heading);
  p90_cm         the 90th percentile of the distance.

and for the pusher the error split by what it is near: on a block (its centre within 5 cm of a
block's: touching it) or clear, and within 2 cm of the image's edge or not. The state oracle
(`eval.state_oracle`) says a policy needs about 0.5 cm to follow the expert's frames.

With `--closed-loop N` it reads the frames the goal policy meets in its own closed loop too
(`oracle_plan` on N held-out boards per task: what the world looks like when the policy, not
the expert, pushes), every fifth call's observation, beside the dataset's.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from envs.tabletop import constants as C
from eval.models import load_models
from vlp_jax import checks, data, errors
from vlp_jax.files import save_json
from vlp_jax.models import policy

NEAR = 0.05  # metres between the pusher's centre and a block's below which it is on the block


def check_reader_policy(part) -> None:
    arch = policy.option(part.config, "arch")
    if arch != "reader":
        raise ValueError(f"the goal policy is a {arch!r} network, not a read-then-act one: it "
                         f"has no reader to report on")


def measure(part, ds: data.FlatDataset, frames: int, seed: int) -> dict:
    """The report's numbers (module doc) for the reader of `part` on `frames` frames of `ds`."""
    idx = np.sort(np.random.default_rng((seed, 11)).choice(
        ds.num_steps, size=min(frames, ds.num_steps), replace=False))
    return measure_arrays(part, ds.image[idx], {k: v[idx] for k, v in ds.state.items()})


def measure_arrays(part, images, state: dict) -> dict:
    """`measure` on frames uint8 [N, H, W, 3] and their true state arrays."""
    from train.policy import read_frames

    check_reader_policy(part)
    config = part.config
    truth = policy.reader_targets(config, state)  # [N, K, 2]
    pred = read_frames(config, part.params["reader"], images)
    err = pred - truth
    dist = np.linalg.norm(err, axis=-1)  # [N, K]
    poses = np.asarray(state["block_poses"], np.float64)  # [N, 8, 3]
    yaw = poses[..., 2]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)  # [N, 8, 2]
    along = np.sum(err[:, : C.NUM_BLOCKS] * heading, -1)
    across = np.sum(err[:, : C.NUM_BLOCKS] * heading[..., ::-1] * [-1, 1], -1)
    names = [*C.BLOCK_NAMES, "pusher"]
    objects = {}
    for k, name in enumerate(names[: truth.shape[1]]):
        row = {"error_cm": 100 * float(dist[:, k].mean()),
               "p90_cm": 100 * float(np.percentile(dist[:, k], 90)),
               "bias_cm": [100 * float(v) for v in err[:, k].mean(axis=0)]}
        if k < C.NUM_BLOCKS:
            row |= {"along_yaw_cm": 100 * float(along[:, k].mean()),
                    "across_yaw_cm": 100 * float(across[:, k].mean())}
        objects[name] = row
    out = {"frames": len(images), "objects": objects}
    if truth.shape[1] > C.NUM_BLOCKS:  # the pusher, split by what is near it
        pusher = truth[:, C.NUM_BLOCKS]
        near = np.min(np.linalg.norm(poses[..., :2] - pusher[:, None], axis=-1), axis=1) < NEAR
        extent = policy.option(config, "reader_extent")
        x_top, x_bottom, y_left, y_right = (float(v) for v in extent)
        edge = np.minimum.reduce([np.abs(pusher[:, 0] - x_top), np.abs(pusher[:, 0] - x_bottom),
                                  np.abs(pusher[:, 1] - y_left), np.abs(pusher[:, 1] - y_right)])
        d = dist[:, C.NUM_BLOCKS]
        split = {}
        for label, mask in (("on a block", near), ("clear", ~near),
                            ("within 2 cm of the edge", edge < 0.02),
                            ("inside", edge >= 0.02)):
            split[label] = {"frames": int(mask.sum()),
                            "error_cm": 100 * float(d[mask].mean()) if mask.any() else None}
        out["pusher_by_place"] = split
    blocks = dist[:, : C.NUM_BLOCKS]
    cubes = blocks[:, C.BLOCK_SHAPE_INDEX == 0]
    moons = blocks[:, C.BLOCK_SHAPE_INDEX == 1]
    out["summary_cm"] = {"cubes": 100 * float(cubes.mean()), "moons": 100 * float(moons.mean()),
                         "blocks": 100 * float(blocks.mean())}
    if truth.shape[1] > C.NUM_BLOCKS:
        out["summary_cm"]["pusher"] = 100 * float(dist[:, C.NUM_BLOCKS].mean())
    return out


class _Recorder:
    """A goal policy that also keeps every observation it is asked to act on (its image and the
    world's true block poses and pusher), every `every`-th call."""

    def __init__(self, part, every: int):
        self.part, self.every, self.calls = part, every, 0
        self.images, self.states = [], []

    def act_images(self, images, goals, obs=None):
        if self.calls % self.every == 0:
            self.images.append(np.asarray(images))
            self.states.append({k: np.asarray(obs[k])
                                for k in ("block_poses", "effector_translation")})
        self.calls += 1
        return self.part.act_images(images, goals, obs)


def closed_loop(models, episodes: int, max_steps: int, seed: int, every: int = 5) -> dict:
    """The reader on the frames of its own closed loop: `oracle_plan` (the expert's frames, the
    goal policy executing them) on `episodes` held-out boards per task; {task: measure(...)}
    of the observations it acted on (every `every`-th call)."""
    import dataclasses

    import jax

    from envs.tabletop import tasks as T
    from envs.tabletop.env import BatchEnv
    from eval import methods, waypoints
    from eval.closed_loop import LoopConfig, run_episodes
    from plan.config import PlanConfig

    out = {}
    for task in T.TASKS:
        recorder = _Recorder(models.goal_policy, every)
        run = dataclasses.replace(models, goal_policy=recorder)
        loop = LoopConfig(max_steps=max_steps, frames_per_plan=4, calls_per_frame=5)
        replan = methods.replanner("oracle_plan", run, loop, PlanConfig())
        env = BatchEnv(task, episodes, "cpu", (24, 40), held_out_goals=True)
        run_episodes(env, waypoints.RESET_SEED, replan, loop, jax.random.PRNGKey(seed))
        images = np.concatenate(recorder.images)
        states = {k: np.concatenate([s[k] for s in recorder.states])
                  for k in recorder.states[0]}
        out[task] = measure_arrays(models.goal_policy, images, states)
    return out


def table(report: dict) -> str:
    lines = ["| object | error (cm) | p90 (cm) | bias x, y (cm) | along yaw (cm) "
             "| across yaw (cm) |", "| --- | --- | --- | --- | --- | --- |"]
    for name, r in report["objects"].items():
        yaw = (f"{r['along_yaw_cm']:+.2f} | {r['across_yaw_cm']:+.2f}" if "along_yaw_cm" in r
               else "- | -")
        bias = ", ".join(f"{v:+.2f}" for v in r["bias_cm"])
        lines.append(f"| {name} | {r['error_cm']:.2f} | {r['p90_cm']:.2f} | {bias} | {yaw} |")
    for label, r in report.get("pusher_by_place", {}).items():
        value = "-" if r["error_cm"] is None else f"{r['error_cm']:.2f}"
        lines.append(f"| pusher, {label} (n = {r['frames']}) | {value} | | | | |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.reader_report",
                                description=__doc__.split("\n")[0])
    p.add_argument("--workdir", required=True, help="bundle or workdir with the goal policy")
    p.add_argument("--data", required=True, help="dataset whose validation split is read")
    p.add_argument("--frames", type=int, default=4096, help="held-out frames to read")
    p.add_argument("--closed-loop", type=int, default=0, metavar="EPISODES",
                   help="also read the frames of the goal policy's own closed loop (oracle_plan "
                        "on EPISODES held-out boards per task)")
    p.add_argument("--max-steps", type=int, default=600, help="closed-loop step budget")
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument("--out", help="JSON to write (default: print only)")
    args = p.parse_args(argv)
    for name in ("frames", "max_steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.closed_loop < 0:
        raise ValueError(f"--closed-loop must be >= 0, got {args.closed_loop}")
    if not os.path.isdir(args.workdir):
        raise FileNotFoundError(f"no workdir at {args.workdir}")
    models = load_models(args.workdir)
    if models.goal_policy is None:
        raise ValueError(f"{args.workdir} holds no goal policy")
    ds = data.load_flat(args.data, "validation", progress=False)
    report = measure(models.goal_policy, ds, args.frames, args.seed)
    print(table(report))
    if args.closed_loop:
        report["closed_loop"] = closed_loop(models, args.closed_loop, args.max_steps, args.seed)
        for task, r in report["closed_loop"].items():
            print(f"\nthe goal policy's own frames, oracle_plan, {task} "
                  f"({r['frames']} frames):\n{table(r)}")
    from train.common import device_description

    report["_meta"] = {
        "command": "python -m eval.reader_report " + " ".join(sys.argv[1:] if argv is None
                                                               else argv),
        "workdir": os.path.normpath(args.workdir), "data": os.path.normpath(args.data),
        "seed": args.seed, "hardware": device_description(),
    }
    if args.out:
        save_json(args.out, report)
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    errors.run_main(main)
