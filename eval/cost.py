"""What one replan costs, measured, and what the tables cost at that rate.

    python -m eval.cost --config cpu --workdir bundles/cpu --out results/replan_cost.json
    python -m eval.cost --workdir bundles/cpu --max-steps 200 \
        --cpu-execution beams=2 text_branch=2 video_branch=2 ddim_steps=8 guidance=2 \
        --cpu-video-plans horizon=4 beams=2 text_branch=2 video_branch=2 ddim_steps=8 guidance=2

`--config NAME` takes the smaller settings and the step budget from the experiment's evaluation
budget (`tables`, as `python -m eval --config NAME` runs them); flags given win.

For the paper's two settings (`plan.config.SETTINGS`) and the smaller ones given (PlanConfig
overrides, as `python -m eval --execution / --video-plans` take them), it times one VLP replan (the
planner on a fresh board, text proposals, clips, values) on 1 board and on --boards boards, after
a first call that compiles. From the execution rate it gives the cost of one episode at the step
budget (`--max-steps`, no early stop: an upper bound) and of --episodes episodes per task; from the
video-plan rate the cost of one plan. Runs each measurement once (a measurement of the paper's
budget on a CPU takes minutes); the numbers name the hardware. The paper's Table 1 plan (horizon
16) is scaled from the paper's execution replan (horizon 2) by the horizon, and says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax

import configs as experiments
from envs.tabletop.env import BatchEnv
from eval import tables as TB
from eval.closed_loop import execution_loop
from eval.methods import replanner
from eval.models import load_models
from plan.config import PlanConfig, describe, for_bundle, parse_overrides, setting
from train.common import device_description
from vlp_jax import checks, errors, files


def time_replan(models, plan, boards: int, task: str = "make_line", seed: int = 0) -> dict:
    """Seconds of the first (compiling) and the second VLP replan of `boards` boards."""
    loop = execution_loop(models.bundle.clip_len, models.frame_stride)
    env = BatchEnv(task, boards, "cpu", models.bundle.image_shape)
    obs = env.reset(seed)
    replan = replanner("vlp", models, loop, plan)
    times = []
    for i in range(2):
        start = time.perf_counter()
        chunk = replan(env, obs, jax.random.PRNGKey(i))
        jax.block_until_ready(chunk.video)
        times.append(time.perf_counter() - start)
    return {"boards": boards, "first_s": round(times[0], 4), "replan_s": round(times[1], 4)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.cost", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default="bundles/cpu")
    p.add_argument("--out", default="workdirs/results/replan_cost.json")
    p.add_argument(
        "--boards", type=checks.positive_int, default=10,
        help="boards planned together (--num-envs)",
    )
    experiments.add_argument(p, default="", help_extra=" of its `tables` section")
    p.add_argument(
        "--max-steps", type=checks.positive_int, help="the smaller execution budget (default 400)"
    )
    p.add_argument(
        "--episodes", type=checks.positive_int, default=10, help="episodes per task to cost"
    )
    p.add_argument("--cpu-execution", nargs="+", metavar="KEY=VALUE")
    p.add_argument("--cpu-video-plans", nargs="+", metavar="KEY=VALUE")
    p.add_argument("--skip-paper", action="store_true", help="do not time the paper's settings")
    rest, overrides = experiments.split_overrides(argv)
    args = p.parse_args(rest)
    budget = experiments.section(args.config, "tables", overrides)
    budget = {} if budget is None else budget.to_dict()
    # The execution items hold the loop's step budget beside the planner fields; it is a flag here.
    items = TB.budget_items(budget, "execution")
    steps = [i for i in items if i.startswith("max_steps=")]
    if args.max_steps is None:
        args.max_steps = int(steps[-1].split("=", 1)[1]) if steps else 400
    if args.cpu_execution is None:
        args.cpu_execution = [i for i in items if i not in steps]
    if args.cpu_video_plans is None:
        args.cpu_video_plans = TB.budget_items(budget, "video_plans")
    if args.boards < 1 or args.max_steps < 1 or args.episodes < 1:
        raise ValueError("--boards, --max-steps and --episodes must be >= 1")
    if not os.path.isdir(args.workdir):
        raise FileNotFoundError(f"no bundle or workdir at {args.workdir}")
    models = load_models(args.workdir)
    loop = execution_loop(models.bundle.clip_len, models.frame_stride)
    steps_per_replan = loop.frames_per_plan * loop.calls_per_frame
    plans = {}
    if not args.skip_paper:
        plans["execution (paper)"] = ("execution", setting("execution", keep_tree_clips=False))
    for name, items in (("execution", args.cpu_execution), ("video_plans", args.cpu_video_plans)):
        if items:
            (overrides,) = parse_overrides(items, PlanConfig)
            plans[f"{name} (smaller)"] = (name, setting(name, keep_tree_clips=False, **overrides))
    rows = []
    for label, (name, plan) in plans.items():
        paper = label.endswith("(paper)")
        plan = for_bundle(plan, models.bundle)
        for boards in (1,) if paper else sorted({1, args.boards}):
            print(f"timing {label} on {boards} board(s): {describe(name, plan, models.bundle)}",
                  flush=True)
            row = dict(
                time_replan(models, plan, boards), setting=label, plan=dataclasses.asdict(plan)
            )
            per_board = row["replan_s"] / boards
            if name == "execution":
                max_steps = loop.max_steps if paper else args.max_steps
                replans = -(-max_steps // steps_per_replan)
                row.update(
                    max_steps=max_steps,
                    replans_per_episode=replans,
                    episode_s_per_board=round(replans * per_board, 1),
                    task_hours=round(args.episodes * replans * per_board / 3600, 2),
                )
            else:
                row.update(plan_s_per_board=round(per_board, 2))
            rows.append(row)
            print({k: v for k, v in row.items() if k != "plan"}, flush=True)
            if label == "execution (paper)":
                # The paper's Table 1 plan is the same search over 16 steps instead of 2: 8 times
                # the clips. Scaled from this row, not timed (it would take 20 minutes here).
                video = setting("video_plans", keep_tree_clips=False)
                scale = video.horizon / plan.horizon
                rows.append(
                    dict(
                        setting="video_plans (paper)",
                        boards=1,
                        first_s=None,
                        replan_s=round(scale * row["replan_s"], 1),
                        plan_s_per_board=round(scale * row["replan_s"], 1),
                        estimated=f"{scale:g} x the execution (paper) replan (horizon "
                        f"{video.horizon} vs {plan.horizon}), not timed",
                        plan=dataclasses.asdict(video),
                    )
                )
    report = {
        "rows": rows,
        "steps_per_replan": steps_per_replan,
        "episodes_per_task": args.episodes,
        "hardware": device_description(),
        "models": os.path.normpath(args.workdir),
        "command": "python -m eval.cost " + " ".join(argv if argv is not None else sys.argv[1:]),
        "note": "task_hours: one method, one task, the episodes at the step budget without early "
        "stop, the boards planned one at a time at the 1-board rate or --boards at a time at "
        "theirs (the row's boards).",
    }
    files.save_json(args.out, report, indent=2)
    print(
        f"{'setting':22} {'boards':>6} {'first s':>8} {'replan s':>9} {'per board s':>12} "
        f"{'episode s':>10} {'h/task':>7}"
    )
    for r in rows:
        first = "est." if r["first_s"] is None else f"{r['first_s']:.1f}"
        print(
            f"{r['setting']:22} {r['boards']:>6} {first:>8} {r['replan_s']:>9.1f} "
            f"{r['replan_s'] / r['boards']:>12.2f} {r.get('episode_s_per_board', ''):>10} "
            f"{r.get('task_hours', ''):>7}"
        )
    return report


if __name__ == "__main__":
    errors.run_main(main, prog="python -m eval.cost")
