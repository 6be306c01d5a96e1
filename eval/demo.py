"""The main job: VLP plans and acts with a trained bundle, one held-out board per task.

    python -m eval.demo --bundle bundles/cpu --out results/demo      # what `make demo` runs

One batched planner call makes a video plan (with its text sub-plan) for every board at once; then
each board is executed closed loop in the simulator (MuJoCo's C engine): the goal-conditioned
policy steers toward the plan's frames, `calls_per_frame` control steps per frame, and after the
first `frames_per_plan` frames every unfinished board is replanned, again in one batched call,
with the execution horizon, until it succeeds or `max_steps` pass. Per task it writes
`vlp_<task>.gif` (the video plan with its sub-plan captioned, beside the executed episode, side by
side at every step) and `vlp_<task>_tree.png` (the first search tree), and prints a table.
`summary.json` holds the table, the settings, the bundle and the hardware.

The boards are the evaluation's (reset seeds `eval.runner.reset_seed(seed, i)`, which no dataset
uses) and the goals are phrased with the held-out templates, as in the tables; by default each
plan executes its first clip (the video model's S frames) before the board is replanned.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import numpy as np

import configs as experiments
from envs.tabletop import tasks as T
from envs.tabletop.env import BatchEnv
from eval.closed_loop import LoopConfig, video_chunk
from eval.models import EvalModels, load_models
from eval.runner import reset_seed
from plan import viz as plan_viz
from plan.config import PlanConfig, add_plan_flags, for_bundle, plan_from_flags
from plan.search import Plan, plan
from train.common import device_description
from vlp_jax import checks, errors, files, viz


@dataclasses.dataclass
class BoardRun:
    """One board's closed-loop run: executed frames uint8 [T + 1, h, w, 3], the plan frame each
    step aimed at (uint8 [T + 1, h, w, 3]), the sub-plan text of each step, and the outcome."""

    task: str
    goal: str
    executed: list
    targets: list
    texts: list
    reward: float = 0.0
    success: bool = False
    steps: int = 0
    replans: int = 0


def run_demo(
    models: EvalModels,
    task_names,
    seed: int,
    first_config: PlanConfig,
    replan_config: PlanConfig,
    loop: LoopConfig,
    rng: jax.Array,
    progress: bool = True,
) -> tuple[Plan, float, list[BoardRun]]:
    """Plans for one board per task in one call, then executes every board closed loop.

    Returns (the first Plan of all boards, its planning seconds, one BoardRun per board)."""
    models.need("bundle", "goal_policy")
    loop.validate()
    envs = [
        BatchEnv(task, 1, backend="cpu", image_shape=models.bundle.image_shape,
                 held_out_goals=True)
        for task in task_names
    ]
    obs = [env.reset(reset_seed(seed, i)) for i, env in enumerate(envs)]
    runs = [
        BoardRun(env.task, env.goals[0], [o["image"][0]], [], [])
        for env, o in zip(envs, obs, strict=True)
    ]

    def plan_boards(indices, config, key):
        images = np.stack([obs[i]["image"][0] for i in indices])  # [n, h, w, 3] uint8
        goals = [runs[i].goal for i in indices]
        start = time.perf_counter()
        p = plan(models.bundle, images, goals, config, key)
        return p, time.perf_counter() - start

    # Every round plans and steers all boards, finished ones too (their rows are ignored), so the
    # planner and the policy keep one batch shape and compile once.
    boards = range(len(envs))
    first_plan, first_seconds = plan_boards(boards, first_config, rng)
    current, rounds = first_plan, 0

    def running(r: BoardRun) -> bool:
        return not r.success and r.steps < loop.max_steps

    while any(running(r) for r in runs):
        chunk = video_chunk(current.video, models.goal_policy, None, loop, current.text)
        for r in runs:
            r.replans += running(r)
        for step in range(chunk.num_steps):
            # One batch of every board's observation: its image and the state the policy reads.
            batch = {k: np.stack([o[k][0] for o in obs]) for k in obs[0]}  # image [N, h, w, 3]
            actions = chunk.act(step, batch)  # [N, 2]
            for i, r in enumerate(runs):
                if not running(r):
                    continue
                r.targets.append(chunk.video[i, chunk.frame_of_step[step]])
                r.texts.append(chunk.text[i] if chunk.text else [])
                obs[i], reward, success = envs[i].step(actions[i : i + 1])
                r.executed.append(obs[i]["image"][0])
                r.reward, r.success = float(reward[0]), bool(success[0])
                r.steps += 1
        if progress:
            done = ", ".join(f"{r.task} {r.steps} steps r={r.reward:.0f}" for r in runs)
            print(f"  executed: {done}", flush=True)
        rounds += 1
        if any(running(r) for r in runs):
            current, _ = plan_boards(boards, replan_config, jax.random.fold_in(rng, rounds))
    for r in runs:
        r.targets.append(r.targets[-1] if r.targets else r.executed[-1])
        r.texts.append(r.texts[-1] if r.texts else [])
    return first_plan, first_seconds, runs


def write_board_gif(path: str, run: BoardRun, stride: int = 1) -> str:
    """GIF of one board: the plan frame aimed at (left) beside the executed frame (right)."""
    frames, captions = [], []
    last = len(run.executed) - 1
    for t in [*range(0, last, stride), last]:
        frames.append(viz.grid(np.stack([run.targets[t], run.executed[t]]), cols=2))
        plan_text = " > ".join(run.texts[t])
        outcome = f"; reward {run.reward:.0f}, success {run.success}" if t == last else ""
        captions.append(
            f"goal: {run.goal}\nplan: {plan_text}\nleft: plan, right: executed; step {t}{outcome}"
        )
    return viz.write_gif(path, np.stack(frames), captions, fps=10.0, scale=6)


# The demo's first plan (B, A, D, H); its ddim steps and guidance are the bundle's.
# The first plan's search fields a demo command line sets.
DEMO_FLAGS = ("beams", "text_branch", "video_branch", "horizon", "ddim_steps", "guidance")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m eval.demo", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--bundle", default="bundles/cpu", help="trained bundle or workdir")
    parser.add_argument("--out", default="workdirs/results/demo")
    parser.add_argument("--tasks", default=",".join(T.TASKS), help="comma-separated task names")
    parser.add_argument(
        "--seed", type=checks.seed, default=0,
        help="board seed: task i gets the evaluation's board eval.runner.reset_seed(seed, i)"
    )
    parser.add_argument("--plan-seed", type=checks.seed, default=0, help="planner rng seed")
    # The first plan's search: the experiment's `plan` section, the flags win.
    experiments.add_argument(parser, default="cpu", help_extra=" of its `plan` section")
    add_plan_flags(parser, fields=DEMO_FLAGS)
    parser.add_argument(
        "--replan-horizon", type=checks.positive_int, default=1,
        help="horizon of replans (1: a replan every first clip costs a quarter of the first plan)"
    )
    parser.add_argument("--frames-per-plan", type=checks.positive_int, default=None,
                        help="plan frames executed before a replan (default: the first clip's)")
    parser.add_argument(
        "--calls-per-frame",
        type=checks.positive_int,
        default=None,
        help="control steps per plan frame (default: the clips' frame stride)",
    )
    parser.add_argument("--max-steps", type=checks.positive_int, default=200)
    rest, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(rest)
    search = experiments.section(args.config, "plan", overrides).to_dict()
    task_names = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in task_names if t not in T.TASKS]
    if unknown or not task_names:
        raise ValueError(f"unknown tasks {unknown}; choose from {', '.join(T.TASKS)}")
    if not os.path.isdir(args.bundle):
        raise FileNotFoundError(
            f"no bundle at {args.bundle} (build it with `make bundle CONFIG=cpu`)"
        )

    start = time.perf_counter()
    models = load_models(args.bundle)
    if models.bundle is None or models.goal_policy is None:
        raise FileNotFoundError(f"{args.bundle} lacks the planner or the goal-conditioned policy")
    stride = models.frame_stride
    first = for_bundle(plan_from_flags(args, PlanConfig(**search), fields=DEMO_FLAGS),
                       models.bundle)
    replan_config = dataclasses.replace(first, horizon=args.replan_horizon, keep_tree_clips=False)
    loop = LoopConfig(
        max_steps=args.max_steps,
        frames_per_plan=args.frames_per_plan or models.bundle.clip_len,
        calls_per_frame=args.calls_per_frame or stride,
    ).validate()
    load_seconds = time.perf_counter() - start
    print(f"loaded {args.bundle} in {load_seconds:.1f} s; planning for {', '.join(task_names)}")
    p, plan_seconds, runs = run_demo(
        models, task_names, args.seed, first, replan_config, loop, jax.random.key(args.plan_seed)
    )
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for i, r in enumerate(runs):
        plan_viz.write_plan_gif(os.path.join(args.out, f"vlp_{r.task}_plan.gif"), p, i, r.goal)
        plan_viz.write_tree_png(os.path.join(args.out, f"vlp_{r.task}_tree.png"), p, i)
        write_board_gif(os.path.join(args.out, f"vlp_{r.task}.gif"), r, stride=2)
        rows.append(
            {
                "task": r.task,
                "goal": r.goal,
                "reward": r.reward,
                "success": r.success,
                "execution_steps": r.steps,
                "plans": r.replans,
                "first_plan_text": p.text[i],
                "first_plan_video_shape": list(p.video[i].shape),  # [1 + H * S, h, w, 3]
            }
        )
    total = time.perf_counter() - start
    print(
        f"\nfirst plan: {len(runs)} boards in one call, {plan_seconds:.1f} s "
        f"(B {first.beams}, A {first.text_branch}, D {first.video_branch}, H {first.horizon}, "
        f"{first.ddim_steps} DDIM steps)"
    )
    print(
        f"{'task':<16} {'reward':>7} {'success':>8} {'plan s':>7} {'steps':>6} {'plans':>6}  "
        f"first sub-plan"
    )
    for row in rows:
        print(
            f"{row['task']:<16} {row['reward']:>7.1f} {str(row['success']):>8} "
            f"{plan_seconds:>7.1f} {row['execution_steps']:>6} {row['plans']:>6}  "
            f"{' > '.join(row['first_plan_text'])}"
        )
    summary = {
        "command": "python -m eval.demo " + " ".join(argv if argv is not None else sys.argv[1:]),
        "bundle": args.bundle,
        "device": device_description(),
        "first_plan": dataclasses.asdict(first),
        "replan": dataclasses.asdict(replan_config),
        "loop": dataclasses.asdict(loop),
        "board_seed": args.seed,
        "board_reset_seeds": [reset_seed(args.seed, i) for i in range(len(runs))],
        "plan_seed": args.plan_seed,
        "first_plan_seconds": plan_seconds,
        "total_seconds": total,
        "rows": rows,
    }
    files.save_json(os.path.join(args.out, "summary.json"), summary)
    print(f"wrote {args.out}/vlp_*.gif, vlp_*_tree.png, summary.json ({total:.0f} s in all)")
    return 0


if __name__ == "__main__":
    errors.run_main(main, prog="python -m eval.demo")
