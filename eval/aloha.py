"""Closed-loop execution on the bimanual kitchen: reward and completion per method, on held-out
layouts.

python -m eval.aloha --config aloha_cpu --workdir workdirs/aloha_cpu --episodes 10 --out results
python -m eval.aloha --config aloha_tiny --random-models --episodes 1 --max-steps 6 --out /tmp/r
                                                   (untrained tiny models: the machinery only)

Writes OUT/aloha_execution.json, .md and .png (rows expert, noop, oracle_plan (the expert's own
future views executed by the goal policy), oracle_plan_inverse, unipi, vlp_no_value, vlp by
default; reward 0-100 = 20 per placement made, mean [95% CI]; completion = all five placements,
Wilson 95% CI) and OUT/gifs/aloha_<method>_<seed>.gif for each video and oracle method: world 0
of the first batch, its four views side by side, the executed frames over the plan frame each
step aimed at.

The worlds are `envs.aloha.batch.KitchenBatchEnv` (MuJoCo's C engine, one step = the dataset's
step of RECORD_EVERY control ticks), rendered at the experiment's data.image_shape and
supersample. The planner runs the paper's "execution" setting with the experiment's `plan`
section over it (value clip 15 for the kitchen) and --execution KEY=VALUE overrides (PlanConfig
or LoopConfig fields) over both; the loop is `closed_loop.execution_loop` sized by the loaded
models (the first clip's frames, the experiment's frame stride policy calls per frame), its
budget --max-steps dataset steps (default: the dataset's episode cap, data.max_steps ticks).

Episode e is world e % num_envs of batch e // num_envs, reset with seed EVAL_SEED_BASE + seed *
1_000_003 + batch (layouts no dataset has: the generator draws each from PRNGKey of a seed below
EVAL_SEED_BASE), so every method meets the same layouts. Per-episode results go to
OUT/aloha_episodes.jsonl, keyed by the settings and the models' digest: rerunning a stopped (or
longer) run skips the episodes stored.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys

import jax
import numpy as np

import configs as experiments
import envs
from envs.aloha import tasks as AT
from envs.aloha.batch import KitchenBatchEnv
from envs.aloha.episodes import RECORD_EVERY
from eval import tables as TB
from eval.closed_loop import LoopConfig, execution_loop, run_episodes
from eval.methods import ORACLE_METHODS, VIDEO_METHODS, check_method, replanner
from eval.models import EvalModels, load_models, random_models
from eval.runner import (
    EVAL_SEED_BASE,
    add_model_args,
    board_settings,
    default_workdir,
    run_cell,
)
from plan import config as plan_config
from plan.config import PlanConfig, describe, setting
from vlp_jax import checks, errors, files, hardware, viz

METHODS = (
    "expert", "noop", "oracle_plan", "oracle_plan_inverse", "unipi", "vlp_no_value", "vlp",
)
STEM = "aloha_execution"
GIF_FRAMES = 60  # per GIF: a 600-step episode at every 10th step (about 1 MB)
SETTING_NOTE = (
    "Setting: a simulated bimanual ALOHA-style kitchen (MuJoCo, two ViperX-300-like arms, two "
    "bowls, two cups, a spoon and a fork; four {h}x{w} views from an analytic renderer) with "
    "small models trained from scratch on scripted-expert data; the paper used real ALOHA data "
    "with PaLM-E 12B and a video cascade to 192x320."
)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m eval.aloha", description=__doc__.split("\n")[0])
    add_model_args(
        p, "training workdir of a kitchen experiment", "models of the experiment's sizes"
    )
    experiments.add_argument(p, default="aloha_cpu", help_extra=" (its data and plan sections)")
    p.add_argument(
        "--episodes", type=checks.positive_int,
        help="episodes per method (default: the experiment's tables.episodes.execution, else 10)",
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument(
        "--num-envs", type=checks.positive_int,
        help="worlds stepped together (default min(episodes, 5))"
    )
    p.add_argument(
        "--max-steps", type=checks.positive_int, help="dataset steps per episode at most"
    )
    p.add_argument(
        "--execution",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="overrides of the execution setting and loop, e.g. ddim_steps=4 frames_per_plan=2 "
        "(default: the experiment's tables.execution)",
    )
    p.add_argument("--budget-name", help="name of this budget in the table (default: config name)")
    p.add_argument(
        "--gifs", type=checks.nonnegative_int, default=1, help="GIFs per video method; 0: none"
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, overrides = experiments.split_overrides(argv)
    args = p.parse_args(rest)
    args.argv, args.overrides = argv, overrides
    default_workdir(args, p)
    # The experiment's `tables` section (configs/aloha_cpu.py) sets what the flags leave unset.
    tables = experiments.load(args.config).get("tables", None)
    tables = {} if tables is None else tables.to_dict()
    if args.episodes is None:
        args.episodes = tables.get("episodes", {}).get("execution", 10)
    if not args.execution:
        args.execution = [f"{k}={v}" for k, v in tables.get("execution", {}).items()]
    for m in args.methods:
        check_method(m)
    if args.episodes < 1 or (args.num_envs is not None and args.num_envs < 1):
        raise ValueError("--episodes and --num-envs must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError("--max-steps must be >= 1")
    args.num_envs = args.num_envs or min(args.episodes, 5)
    args.plan_overrides, args.loop_overrides = plan_config.parse_overrides(
        args.execution, PlanConfig, LoopConfig
    )
    return args


def boards() -> dict:
    """The board settings of the kitchen's stored-episode keys (`eval.runner.board_settings`)."""
    return board_settings(AT.GOAL_TEMPLATES)


class Runner:
    """Runs (or reads back) every episode of the table through the resumable store."""

    def __init__(self, args, models: EvalModels, experiment):
        self.args, self.models = args, models
        data = experiment.data
        scene = envs.get(data.domain)
        if scene.evaluator != "eval.aloha":
            raise ValueError(
                f"experiment {experiment.name!r} is of the {scene.name!r} scene; python -m "
                f"eval.aloha evaluates kitchen experiments (aloha_tiny, aloha_cpu), python -m "
                f"{scene.evaluator} this one"
            )
        search = experiments.section(args.config, "plan", args.overrides)
        search = {} if search is None else search.to_dict()
        # The value clip made explicit (in clips) for the bundle, so an episode's key names it.
        self.plan = plan_config.for_bundle(
            setting("execution", keep_tree_clips=False, **(search | args.plan_overrides)),
            models.bundle,
        )
        max_steps = args.max_steps or max(1, int(data.max_steps) // RECORD_EVERY)
        clip_len = models.bundle.clip_len if models.bundle is not None else 16
        self.loop = execution_loop(
            clip_len, models.frame_stride, **({"max_steps": max_steps} | args.loop_overrides)
        )
        self.env = KitchenBatchEnv(args.num_envs, tuple(data.image_shape), int(data.supersample))
        self.store = TB.ResultStore(os.path.join(args.out, "aloha_episodes.jsonl"))
        self.source = "random-models" if args.random_models else os.path.normpath(args.workdir)
        self.settings = {
            "models": self.source,
            "models_digest": models.digest(),
            "engine": "mujoco-c",
            "num_envs": args.num_envs,
            "image_shape": list(self.env.image_shape),
            "supersample": self.env.supersample,
            "loop": dataclasses.asdict(self.loop),
            "boards": boards(),
        }
        self.gifs: list[str] = []

    def summary(self, method: str) -> dict:
        a, n = self.args, self.args.num_envs
        settings = dict(self.settings)
        if method in VIDEO_METHODS:
            settings["plan"] = dataclasses.asdict(self.plan)
        keys = [
            TB.episode_key("execution", method, AT.TASK, a.seed, e, settings)
            for e in range(a.episodes)
        ]
        replan = replanner(method, self.models, self.loop, self.plan)

        def run_batch(batch, reset_seed, rng):
            record = method in VIDEO_METHODS + ORACLE_METHODS and batch < a.gifs
            res = run_episodes(self.env, reset_seed, replan, self.loop, rng, record=record)
            if record:
                self._gif(method, batch, res)
            return [
                {
                    "reward": float(res.reward[i]),
                    "success": bool(res.success[i]),
                    "steps": int(res.steps[i]),
                    "replans": res.replans,
                    "method": method,
                    "reset_seed": reset_seed,
                    "world": i,
                }
                for i in range(n)
            ]

        records = run_cell(self.store, keys, n, a.seed, f"kitchen {method}", run_batch)
        s = TB.summarize_execution(records)
        s["budget"] = {"name": self.budget_name, "loop": dataclasses.asdict(self.loop)}
        if method in VIDEO_METHODS:
            s["budget"]["plan"] = describe("execution", self.plan, self.models.bundle)
        return s

    @property
    def budget_name(self) -> str:
        return self.args.budget_name or self.args.config

    def _gif(self, method: str, batch: int, res) -> None:
        rec = res.record
        frames = np.concatenate([rec["executed"], rec["plan_frame"]], axis=1)  # executed over plan
        stride = max(1, -(-len(frames) // GIF_FRAMES))  # at most GIF_FRAMES frames
        path = os.path.join(self.args.out, "gifs", f"aloha_{method}_{self.args.seed}_{batch}.gif")
        outcome = "success" if res.success[0] else f"reward {res.reward[0]:.0f}"
        captions = [f"{method}: {t} ({outcome})"[:90] for t in rec["text"][::stride]]
        self.gifs.append(viz.write_gif(path, frames[::stride], captions, fps=10, scale=4))


def _about(args, runner: Runner) -> list[str]:
    loop = runner.loop
    return [
        f"Command: `python -m eval.aloha {' '.join(shlex.quote(a) for a in args.argv)}`",
        f"Models: {runner.source} (digest {runner.settings['models_digest']}); seed {args.seed}; "
        f"hardware: {hardware.describe()}; "
        f"physics MuJoCo's C engine, {args.num_envs} worlds at a time.",
        f"Budget: {runner.budget_name}. Planner (video methods): "
        f"{describe('execution', runner.plan, runner.models.bundle)}.",
        f"Closed loop: {loop.max_steps} steps at most (one step = {RECORD_EVERY} control ticks at "
        f"50 Hz; stop at success), the first {loop.frames_per_plan} plan frames, "
        f"{loop.calls_per_frame} goal-policy calls per frame ({loop.extraction}); expert: the "
        "scripted expert from the layout; noop: the arms holding still.",
        f"Layouts: reset seeds from {EVAL_SEED_BASE} + seed * 1_000_003 (no dataset's).",
        "Cells: reward 0-100 (20 per placement) mean [95% CI] / completion (all five) [Wilson "
        "95% CI]; n = episodes.",
    ]


def main(argv=None, models: EvalModels | None = None) -> dict:
    """Runs the table; `models` overrides --workdir / --random-models (tests)."""
    args = parse_args(argv)
    if models is None and args.workdir is not None and not os.path.isdir(args.workdir):
        raise FileNotFoundError(f"no training workdir at {args.workdir}")
    experiment = experiments.load(args.config)
    with files.lock(
        os.path.join(args.out, ".eval_aloha.lock"), what=f"evaluation output {args.out}"
    ):
        if models is None:
            models = (
                random_models(args.seed, args.config)
                if args.random_models
                else load_models(args.workdir)
            )
        runner = Runner(args, models, experiment)
        data = {m: {AT.TASK: runner.summary(m)} for m in args.methods}
        md = TB.markdown_table(
            f"Kitchen execution: reward / completion, budget {runner.budget_name}",
            data,
            TB.execution_cell,
            "method",
            _about(args, runner),
            SETTING_NOTE.format(h=runner.env.image_shape[0], w=runner.env.image_shape[1]),
        )
        json_path, md_path = TB.write_table(args.out, STEM, data, md)
        footer = (
            f"budget {runner.budget_name}; models {runner.source}; seed {args.seed}; "
            f"{runner.loop.max_steps} steps; {jax.devices()[0].platform}, {os.cpu_count()} cores"
        )
        TB.bar_chart(
            os.path.join(args.out, f"{STEM}.png"),
            f"Kitchen execution ({runner.budget_name})",
            TB.execution_panels(data),
            footer,
        )
    print(md)
    print("\n".join([json_path, md_path, *runner.gifs]))
    return {"table": data, "gifs": runner.gifs}


if __name__ == "__main__":
    errors.run_main(main)
