"""The benchmark tables: video-plan accuracy (Table 1), closed-loop execution (Table 2), the
planning-budget sweep (Figure 3), the horizon sweep (Table 3) and action extraction (Table 4).

python -m eval --config cpu --workdir bundles/cpu --out results/     (`make eval`: the cpu budget)
python -m eval --workdir workdirs/small --episodes 50 --out results/  (the paper's settings)
python -m eval --workdir workdirs/small --episodes 10 --out results/ --methods expert vlp \
    --tasks make_line --tables execution extraction --backend mjx --seed 0
python -m eval --workdir bundles/cpu --budget-name cpu --video-plans horizon=4 ddim_steps=16 \
    --execution ddim_steps=16 max_steps=300 ...       (a smaller budget, named in every table)
python -m eval --random-models --episodes 2 --execution max_steps=8 ... (untrained tiny models)

Each table runs the paper's setting for it (`plan.config.SETTINGS`): Table 1 and the video rows
of the sweeps plan with "video_plans" (H 16); Table 2, Table 4 and the execution rows of the
sweeps with "execution" (H 2) inside `closed_loop.execution_loop`, sized by the loaded models
(frames per plan = the video model's clip length, policy calls per frame = its frame stride).
--video-plans / --execution override fields of either (PlanConfig fields; for --execution also
LoopConfig fields); every table then names the budget (--budget-name) and what differs from the
paper. `--config NAME` reads a budget from the experiment's `tables` section (search fields of
both settings, each setting's own, episodes per table, sweep points), and the flags above win
over it; `--config.KEY=VALUE` overrides one of its keys (`--config.episodes.execution=20`). The
sweeps vary B, A, D (--budgets, default Figure 3's points on make_line) and H (--horizons) from
those settings.

Per-episode results go to OUT/episodes.jsonl, keyed by the settings and a digest of the models'
params; rerunning the same command (or one with more episodes) on the same models skips every
stored episode, so a stopped run continues where it stopped, while retrained models run afresh.
One evaluation at a time writes to OUT (a lock, OUT/.eval.lock). Episodes are
run in batches of --num-envs worlds; episode e is world e % num_envs of batch e // num_envs, whose
reset seed is derived from --seed and the batch index, so every method meets the same boards:
boards no dataset has (EVAL_SEED_BASE) and goals phrased as no dataset phrases them
(`envs.tabletop.tasks.HELD_OUT_GOAL_TEMPLATES`).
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
from envs.tabletop import tasks as T
from envs.tabletop.env import BatchEnv
from eval import judge as J
from eval import tables as TB
from eval.closed_loop import EXTRACTIONS, LoopConfig, execution_loop, run_episodes
from eval.methods import (
    METHODS,
    ORACLE_METHODS,
    VIDEO_METHODS,
    check_method,
    plan_video,
    replanner,
)
from eval.models import EvalModels, load_models, random_models
from eval.runner import add_model_args, board_settings, default_workdir, run_cell
from plan import config as plan_config
from plan.config import PlanConfig, describe, differences, setting
from vlp_jax import checks, errors, files, hardware, viz

TABLES = ("video_accuracy", "execution", "budget", "horizon", "extraction")
# Each table writes OUT/<stem>.json, .md and .png; the stem is the table's name unless given here.
STEMS = {"extraction": "action_extraction"}
PLANNER_METHODS = ("vlp", "vlp_no_value", "text_planner", "unipi")
# Figure 3's planning budgets (B, A, D), on make_line.
FIGURE3_BUDGETS = ((1, 1, 1), (1, 1, 4), (1, 4, 4), (2, 4, 4))
SWEEP_TASKS = ("make_line",)
# Table 4 (action extraction) is on group_by_color.
EXTRACTION_TASKS = ("group_by_color",)
# Table 3's planning horizons.
TABLE3_HORIZONS = (1, 2, 4, 16)
MEASURES = ("video", "execution")
# Goals are phrased with templates no dataset uses (the boards: eval.runner.EVAL_SEED_BASE).


def parse_budget(text: str) -> tuple[int, int, int]:
    try:
        b, a, d = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a budget is BxAxD, e.g. 2x4x4; got {text!r}") from None
    if min(b, a, d) < 1:
        raise argparse.ArgumentTypeError(f"a budget's B, A and D must be >= 1, got {text!r}")
    return b, a, d


def parse_overrides(items, loop_allowed: bool) -> tuple[dict, dict]:
    """KEY=VALUE strings -> (PlanConfig overrides, LoopConfig overrides), values typed by field."""
    if loop_allowed:
        plan, loop = plan_config.parse_overrides(items, PlanConfig, LoopConfig)
        return plan, loop
    return plan_config.parse_overrides(items, PlanConfig)[0], {}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m eval", description=__doc__.split("\n")[0])
    add_model_args(p, "training workdir holding every trained model", "tiny models")
    experiments.add_argument(
        p,
        default="",
        help_extra=" of its `tables` section; sets the defaults of the budget, "
        "episode and sweep flags (no config: the paper's settings, 50 episodes)",
    )
    p.add_argument(
        "--episodes", type=checks.positive_int, help="episodes per (method, task) cell, every table"
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--tasks", nargs="+", default=list(T.TASKS))
    p.add_argument("--tables", nargs="+", default=list(TABLES))
    p.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument(
        "--num-envs", type=checks.positive_int, help="worlds stepped together (default 10)"
    )
    settings = p.add_argument_group("planner settings (default: the paper's)")
    settings.add_argument(
        "--video-plans",
        nargs="+",
        metavar="KEY=VALUE",
        help="overrides of the video_plans setting (Table 1), e.g. horizon=4 ddim_steps=16",
    )
    settings.add_argument(
        "--execution",
        nargs="+",
        metavar="KEY=VALUE",
        help="overrides of the execution setting and loop (Tables 2, 4), e.g. max_steps=300",
    )
    settings.add_argument(
        "--budget-name",
        help="name of this budget in every table (default: paper, or reduced with overrides)",
    )
    sweeps = p.add_argument_group("sweeps")
    sweeps.add_argument(
        "--budgets",
        nargs="+",
        type=parse_budget,
        default=list(FIGURE3_BUDGETS),
        help="BxAxD points of the budget sweep (default Figure 3's)",
    )
    sweeps.add_argument(
        "--horizons", nargs="+", type=checks.positive_int,
        help="H points of the horizon sweep (default Table 3's)",
    )
    sweeps.add_argument(
        "--sweep-tasks", nargs="+", default=list(SWEEP_TASKS), help="tasks of both sweeps"
    )
    p.add_argument(
        "--extraction-tasks",
        nargs="+",
        default=list(EXTRACTION_TASKS),
        help="tasks of the action-extraction table (default Table 4's)",
    )
    sweeps.add_argument(
        "--sweep-measures",
        nargs="+",
        choices=MEASURES,
        help="video-plan accuracy and/or execution rows in the sweeps (default both)",
    )
    judge = p.add_argument_group("judge")
    judge.add_argument("--judge", help="judge .npz (default OUT/judge.npz; trained if absent)")
    judge.add_argument("--judge-steps", type=checks.positive_int, default=3000)
    p.add_argument(
        "--gifs", type=checks.nonnegative_int, default=1,
        help="GIFs per (video method, task); 0: none",
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, overrides = experiments.split_overrides(argv)
    args = p.parse_args(rest)
    args.argv = argv
    default_workdir(args, p)
    _apply_budget(args, overrides)
    for m in args.methods:
        check_method(m)
    for t in list(args.tasks) + list(args.sweep_tasks) + list(args.extraction_tasks):
        T.task_index(t)
    for t in args.tables:
        if t not in TABLES:
            raise ValueError(f"unknown table {t!r}; known tables: {', '.join(TABLES)}")
    if min(args.episodes_by_table.values()) < 1 or args.num_envs < 1:
        raise ValueError("--episodes and --num-envs must be >= 1")
    args.video_plans_plan, _ = parse_overrides(args.video_plans, loop_allowed=False)
    args.execution_plan, args.execution_loop = parse_overrides(args.execution, loop_allowed=True)
    if args.budget_name is None:
        changed = args.video_plans_plan or args.execution_plan or args.execution_loop
        args.budget_name = "reduced" if changed else "paper"
    return args


# Without a config: the paper's budget (its planner settings unchanged).
PAPER_BUDGET = dict(
    budget_name=None,
    num_envs=10,
    search={},
    video_plans={},
    execution={},
    episodes={t: 50 for t in TABLES},
    horizons=TABLE3_HORIZONS,
    sweep_measures=MEASURES,
)


def _apply_budget(args, overrides) -> None:
    """Fills the flags left unset from the `tables` section of --config (with its
    --config.KEY=VALUE overrides), else from PAPER_BUDGET; flags given win."""
    experiment = experiments.load(args.config) if args.config else None
    scene = envs.get(experiment.data.domain) if experiment is not None else None
    if scene is not None and scene.evaluator != "eval.tabletop":
        raise ValueError(
            f"experiment {experiment.name!r} is of the {scene.name} scene: its table is "
            f"`python -m {scene.evaluator} --config {args.config}` "
            f"(make eval EVAL_CONFIG={args.config})"
        )
    budget = experiments.section(args.config, "tables", overrides)
    budget = PAPER_BUDGET if budget is None else PAPER_BUDGET | budget.to_dict()
    unknown = sorted(set(budget["episodes"]) - set(TABLES))
    if unknown:
        raise ValueError(f"tables.episodes names unknown tables {unknown}; known: {TABLES}")
    n = args.episodes
    args.episodes_by_table = {t: budget["episodes"].get(t, 50) if n is None else n for t in TABLES}
    args.episodes = args.episodes_by_table["execution"]  # _run_tables sets it per table
    if args.num_envs is None:
        args.num_envs = budget["num_envs"]
    if args.horizons is None:
        args.horizons = list(budget["horizons"])
    if args.sweep_measures is None:
        args.sweep_measures = list(budget["sweep_measures"])
    if args.budget_name is None:
        args.budget_name = budget["budget_name"]
    args.video_plans = TB.budget_items(budget, "video_plans") + list(args.video_plans or [])
    args.execution = TB.budget_items(budget, "execution") + list(args.execution or [])


def boards() -> dict:
    """The board settings of the tabletop's stored-episode keys (`eval.runner.board_settings`):
    the evaluation draws its goals from the held-out phrasings."""
    return board_settings(sorted((t, *v) for t, v in T.HELD_OUT_GOAL_TEMPLATES.items()))


class Runner:
    """Runs (or reads back) every episode a table needs, through the resumable store.

    `video_plans` and `execution` are the two planner settings (with the command line's
    overrides); `loop` is the execution loop sized by the loaded models."""

    def __init__(self, args, models: EvalModels):
        self.args, self.models = args, models
        self.store = TB.ResultStore(os.path.join(args.out, "episodes.jsonl"))
        clip_len = models.bundle.clip_len if models.bundle is not None else 16
        self.loop = execution_loop(clip_len, models.frame_stride, **args.execution_loop)
        self.paper_loop = execution_loop(clip_len, models.frame_stride)
        # The value clip made explicit (in clips) for the bundle, so an episode's key names it.
        self.video_plans = plan_config.for_bundle(
            setting("video_plans", keep_tree_clips=False, **args.video_plans_plan), models.bundle
        )
        self.execution = plan_config.for_bundle(
            setting("execution", keep_tree_clips=False, **args.execution_plan), models.bundle
        )
        self.source = "random-models" if args.random_models else os.path.normpath(args.workdir)
        self.models_digest = models.digest()
        self._envs: dict[str, BatchEnv] = {}
        self._probe = None
        self.gifs: list[str] = []

    def env(self, task: str) -> BatchEnv:
        if task not in self._envs:
            shape = self.models.bundle.image_shape if self.models.bundle else (24, 40)
            self._envs[task] = BatchEnv(
                task, self.args.num_envs, self.args.backend, shape, held_out_goals=True
            )
        return self._envs[task]

    def probe(self) -> J.StateProbe:
        if self._probe is None:
            path = self.args.judge or os.path.join(self.args.out, "judge.npz")
            shape = self.models.bundle.image_shape if self.models.bundle else (24, 40)
            if os.path.exists(path):
                self._probe = J.StateProbe.load(path)
            else:
                print(f"training the judge ({self.args.judge_steps} steps) -> {path}")
                self._probe, report = J.train_and_report(
                    path, self.args.judge_steps, seed=self.args.seed, image_shape=shape
                )
                print(f"judge on held-out frames: {report}")
            if self._probe.image_shape != tuple(shape):
                raise ValueError(
                    f"the judge at {path} reads {self._probe.image_shape} frames, the models make "
                    f"{tuple(shape)}; train one with python -m eval.judge --image-shape "
                    f"{shape[0]}x{shape[1]}"
                )
        return self._probe

    def budget(self, kind: str, method: str, loop: LoopConfig, plan: PlanConfig) -> dict:
        """What a cell ran with: the budget's name, the planner setting described against the
        paper's, and the closed loop."""
        b = {"name": self.args.budget_name}
        if method in PLANNER_METHODS or kind == "video":
            name = "video_plans" if kind == "video" else "execution"
            bundle = self.models.bundle
            b.update(setting=name, plan=describe(name, plan, bundle),
                     differs=differences(name, plan, bundle))
        if kind == "execution":
            b["loop"] = dataclasses.asdict(loop)
            changed = {
                k: (v, getattr(self.paper_loop, k))
                for k, v in dataclasses.asdict(loop).items()
                if k != "extraction" and v != getattr(self.paper_loop, k)
            }
            b.setdefault("differs", {}).update(changed)
        return b

    def settings(self, kind: str, method: str, loop: LoopConfig, plan: PlanConfig) -> dict:
        s = {
            "models": self.source,
            "models_digest": self.models_digest,
            "backend": self.args.backend,
            "num_envs": self.args.num_envs,
            "boards": boards(),
        }
        if kind == "execution":
            s["loop"] = dataclasses.asdict(loop)
        if kind == "video":  # a plan's verdict is the judge's
            s["judge"] = self.probe().digest()
        if method in PLANNER_METHODS:
            s["plan"] = dataclasses.asdict(plan)
        return s

    def cell(self, kind: str, method: str, task: str, loop=None, plan=None) -> list[dict]:
        """The records of episodes 0..episodes-1 of one (kind, method, task, settings) cell; kind
        "video" plans with the video_plans setting, "execution" with the execution setting,
        unless `plan` says otherwise."""
        loop = loop or self.loop
        plan = plan or (self.video_plans if kind == "video" else self.execution)
        a, n = self.args, self.args.num_envs
        settings = self.settings(kind, method, loop, plan)
        keys = [TB.episode_key(kind, method, task, a.seed, e, settings) for e in range(a.episodes)]
        label = f"{kind} {method} {task}" + (f" {loop.extraction}" if kind == "execution" else "")

        def run_batch(batch, reset_seed, rng):
            results = self._run_batch(
                kind, method, self.env(task), reset_seed, rng, loop, plan, batch
            )
            return [dict(r, method=method, task=task) for r in results]

        return run_cell(self.store, keys, n, a.seed, label, run_batch)

    def summary(self, kind: str, method: str, task: str, loop=None, plan=None) -> dict:
        """The cell's summary with its budget (see `budget`)."""
        records = self.cell(kind, method, task, loop, plan)
        loop = loop or self.loop
        plan = plan or (self.video_plans if kind == "video" else self.execution)
        if kind == "video":
            s = TB.summarize_accuracy(records)
        else:
            s = TB.summarize_execution(records)
        return dict(s, budget=self.budget(kind, method, loop, plan))

    def _run_batch(self, kind, method, env, reset_seed, rng, loop, plan, batch) -> list[dict]:
        if kind == "video":
            obs = env.reset(reset_seed)
            video, _ = plan_video(method, self.models, obs["image"], env.goals, plan, rng)
            ok = J.judge_plan(self.probe(), video, env.task_id, env.argument)
            return [{"success": bool(s)} for s in ok]
        record = method in VIDEO_METHODS + ORACLE_METHODS and batch < self.args.gifs
        res = run_episodes(
            env, reset_seed, replanner(method, self.models, loop, plan), loop, rng, record=record
        )
        if record:
            self._gif(method, env.task, loop, batch, res)
        return [
            {"reward": float(r), "success": bool(s), "steps": int(t)}
            for r, s, t in zip(res.reward, res.success, res.steps, strict=True)
        ]

    def _gif(self, method, task, loop, batch, res) -> None:
        rec = res.record
        frames = np.concatenate([rec["executed"], rec["plan_frame"]], axis=2)  # side by side
        stride = max(1, len(frames) // 200)
        path = os.path.join(
            self.args.out, "gifs", f"{method}_{loop.extraction}_{task}_{self.args.seed}_{batch}.gif"
        )
        outcome = "success" if res.success[0] else f"reward {res.reward[0]:.0f}"
        captions = [f"{t} ({outcome})"[:60] for t in rec["text"][::stride]]
        self.gifs.append(viz.write_gif(path, frames[::stride], captions, fps=10, scale=4))


def _about(args, runner: Runner, kind: str, extra: str = "") -> list[str]:
    lines = [
        f"Command: `python -m eval {' '.join(shlex.quote(a) for a in args.argv)}`",
        f"Models: {runner.source}; seed {args.seed}; hardware: {hardware.describe()}; "
        f"physics backend {args.backend}.",
        f"Budget: {args.budget_name}.",
    ]
    if kind in ("video", "sweep"):
        video_plans = describe("video_plans", runner.video_plans, runner.models.bundle)
        lines.append("Video plans: " + video_plans + ".")
    if kind in ("execution", "sweep"):
        loop = runner.loop
        lines.append(
            "Execution: " + describe("execution", runner.execution, runner.models.bundle)
            + "; closed loop: "
            f"{loop.max_steps} steps at most (stop at success), the first {loop.frames_per_plan} "
            f"plan frames, {loop.calls_per_frame} policy calls per frame (paper: 1500 steps, "
            f"{runner.paper_loop.frames_per_plan} frames, {runner.paper_loop.calls_per_frame} "
            "calls for these models)."
        )
    lines.append("Cells: mean [95% CI]; n = episodes. " + extra)
    return lines


def _chart(runner: Runner, stem: str, title: str, panels, kind: str) -> str:
    """stem.png under OUT: the table's bars with their 95% intervals, its budget and hardware."""
    device = jax.devices()[0]
    footer = (
        f"budget {runner.args.budget_name}; models {runner.source}; seed {runner.args.seed}; "
        f"{device.platform} ({device.device_kind}), {os.cpu_count()} cores"
    )
    if kind in ("video", "sweep"):
        footer += "\nvideo plans: " + _short(runner.video_plans)
    if kind in ("execution", "sweep"):
        loop = runner.loop
        footer += (
            "\nexecution: " + _short(runner.execution) + f"; {loop.max_steps} steps, "
            f"{loop.frames_per_plan} frames x {loop.calls_per_frame} calls per plan"
        )
    return TB.bar_chart(
        os.path.join(runner.args.out, f"{stem}.png"),
        f"{title} (budget {runner.args.budget_name})",
        panels,
        footer,
    )


def _short(c: PlanConfig) -> str:
    return (
        f"H {c.horizon}, B {c.beams}, A {c.text_branch}, D {c.video_branch}, {c.ddim_steps} DDIM "
        f"steps, guidance {c.guidance:g}"
    )


def _method_table(runner, kind: str, stem: str, methods, tasks, title: str, chart: str, note: str):
    """One cell per (method, task) of episodes of `kind` ("video" or "execution"): writes
    `stem`.json/.md and its bar chart, and returns the cells."""
    data = {m: {t: runner.summary(kind, m, t) for t in tasks} for m in methods}
    cell, panels = {
        "video": (TB.accuracy_cell, TB.accuracy_panels),
        "execution": (TB.execution_cell, TB.execution_panels),
    }[kind]
    md = TB.markdown_table(
        f"{title}, budget {runner.args.budget_name}",
        data,
        cell,
        "method",
        _about(runner.args, runner, kind, note),
    )
    TB.write_table(runner.args.out, stem, data, md)
    _chart(runner, stem, chart, panels(data), kind)
    return data


def video_accuracy_table(runner: Runner, methods, tasks) -> dict:
    return _method_table(
        runner,
        "video",
        "video_accuracy",
        [m for m in methods if m in VIDEO_METHODS],
        tasks,
        "Video-plan accuracy (judge)",
        "Video-plan accuracy",
        "Accuracy: a valid plan frame satisfies the goal by the judge's probed block poses; "
        "Wilson interval.",
    )


def execution_table(runner: Runner, methods, tasks) -> dict:
    return _method_table(
        runner,
        "execution",
        "execution",
        methods,
        tasks,
        "Execution: reward / completion",
        "Execution",
        "Reward 0-100 at the end (mean +- 1.96 s.e.); completion = success share (Wilson "
        "interval). " + OMITTED_NOTE,
    )


# The paper's Table 2 rows this table does not have, and why.
OMITTED_NOTE = (
    "Omitted: RT-2 (the paper's vision-language-action baseline, a 55B web-pretrained model "
    "fine-tuned on robot actions): no model of that kind can be pretrained here; the "
    "language-conditioned policies it stands for are the lava_bc row (instruction to action) "
    "and the text_planner row (the VLM's text plan executed by a language policy, the "
    "paper's PaLM-E row)."
)


def sweep_table(runner: Runner, stem: str, title: str, points) -> dict:
    """Rows of VLP at each point (name -> PlanConfig overrides) from both settings: video-plan
    accuracy from video_plans and execution from execution (--sweep-measures), on
    --sweep-tasks. Writes `stem`.json/.md and a plot of the task-mean of each measure."""
    a = runner.args
    data, rows_md = {}, {}
    for name, overrides in points.items():
        row = dict(overrides)
        if "video" in a.sweep_measures:
            plan = dataclasses.replace(runner.video_plans, **overrides).validate()
            row["video_accuracy"] = {
                t: runner.summary("video", "vlp", t, plan=plan) for t in a.sweep_tasks
            }
            rows_md[f"{name} video accuracy"] = {
                t: ("acc", s) for t, s in row["video_accuracy"].items()
            }
        if "execution" in a.sweep_measures:
            plan = dataclasses.replace(runner.execution, **overrides).validate()
            row["execution"] = {
                t: runner.summary("execution", "vlp", t, plan=plan) for t in a.sweep_tasks
            }
            rows_md[f"{name} execution"] = {t: ("exe", s) for t, s in row["execution"].items()}
        data[name] = row
    cell = lambda kv: TB.accuracy_cell(kv[1]) if kv[0] == "acc" else TB.execution_cell(kv[1])
    md = TB.markdown_table(
        f"{title}, VLP, budget {a.budget_name}", rows_md, cell, "point", _about(a, runner, "sweep")
    )
    TB.write_table(a.out, stem, data, md)
    # Bars per point, one per task, with their intervals.
    panels = []
    for measure, key, label in (
        ("video", "video_accuracy", "plan accuracy (%)"),
        ("execution", "execution", "completion (%)"),
        ("execution", "execution", "reward (0-100)"),
    ):
        if measure not in a.sweep_measures:
            continue
        bars = {}
        for name, row in data.items():
            for t, s in row[key].items():
                if key == "video_accuracy":
                    v = tuple(100 * x for x in (s["accuracy"], *s["ci95"]))
                elif label.startswith("completion"):
                    v = tuple(100 * x for x in (s["completion"], *s["ci95"]["completion"]))
                else:
                    v = (s["reward"], *s["ci95"]["reward"])
                bars.setdefault(name.replace("_", " "), {})[t] = v
        panels.append((label, 100.0, bars))
    _chart(runner, stem, f"{title}, VLP", panels, "sweep")
    return data


def budget_table(runner: Runner) -> dict:
    points = {
        f"B{b}_A{a}_D{d}": {"beams": b, "text_branch": a, "video_branch": d}
        for b, a, d in runner.args.budgets
    }
    title = "Planning budget (B beams, A text branch, D video branch)"
    return sweep_table(runner, "budget", title, points)


def horizon_table(runner: Runner) -> dict:
    points = {f"H{h}": {"horizon": h} for h in runner.args.horizons}
    return sweep_table(runner, "horizon", "Planning horizon H", points)


def extraction_table(runner: Runner, tasks) -> dict:
    data = {}
    for extraction in EXTRACTIONS:
        loop = dataclasses.replace(runner.loop, extraction=extraction)
        data[extraction] = {t: runner.summary("execution", "vlp", t, loop=loop) for t in tasks}
    md = TB.markdown_table(
        f"Action extraction from VLP plans, budget {runner.args.budget_name}",
        data,
        TB.execution_cell,
        "extraction",
        _about(
            runner.args,
            runner,
            "execution",
            "every_frame: policy toward each plan frame; last_frame: toward the chunk's last "
            "frame; inverse_dynamics: inverse model on consecutive plan frames, trained on that "
            "frame spacing.",
        ),
    )
    TB.write_table(runner.args.out, STEMS["extraction"], data, md)
    _chart(
        runner,
        STEMS["extraction"],
        "Action extraction from VLP plans",
        TB.execution_panels(data),
        "execution",
    )
    return data


def main(argv=None, models: EvalModels | None = None) -> dict:
    """Runs the requested tables; `models` overrides --workdir / --random-models (tests)."""
    args = parse_args(argv)
    if models is None and args.workdir is not None and not os.path.isdir(args.workdir):
        raise FileNotFoundError(f"no training workdir at {args.workdir}")
    with files.lock(os.path.join(args.out, ".eval.lock"), what=f"evaluation output {args.out}"):
        return _run_tables(args, models)


def _run_tables(args, models: EvalModels | None) -> dict:
    if models is None:
        models = random_models(args.seed) if args.random_models else load_models(args.workdir)
    runner = Runner(args, models)
    out = {}
    tables = {
        "video_accuracy": lambda: video_accuracy_table(runner, args.methods, args.tasks),
        "execution": lambda: execution_table(runner, args.methods, args.tasks),
        "budget": lambda: budget_table(runner),
        "horizon": lambda: horizon_table(runner),
        "extraction": lambda: extraction_table(runner, args.extraction_tasks),
    }
    vlp_only = ("budget", "horizon", "extraction")  # the sweeps and extraction: VLP's rows
    for name, make in tables.items():
        if name in args.tables and (name not in vlp_only or "vlp" in args.methods):
            args.episodes = args.episodes_by_table[name]
            out[name] = make()
    print(f"{len(runner.store)} episodes stored in {runner.store.path}; tables in {args.out}")
    for name in out:
        with open(os.path.join(args.out, f"{STEMS.get(name, name)}.md")) as f:
            print(f.read())
    return out


if __name__ == "__main__":
    errors.run_main(main)
