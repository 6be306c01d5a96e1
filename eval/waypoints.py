"""How far a plan's frame spacing alone lets a follower get: the tabletop's perfect-localizer rows.

    python -m eval.waypoints --episodes 20 --out results/executor_cpu/waypoints.json

`oracle_plan` gives the goal policy the expert's own frames `frame_stride` steps apart. This asks
what the best a policy could do with such a plan is, without any learned part: at each replan
(every `frames x stride` steps, as the closed loop replans) the scripted expert is rolled out from
the world as it is, and

  replay             its own actions are executed (the expert, replanned: the ceiling);
  waypoints every s  the pusher's setpoint is steered straight at the expert's pusher position s
                     steps ahead (per axis at most `--cap` m per step), for s steps, then the next:
                     a follower that reads the plan's pusher exactly, at the plan's spacing s.

A policy that sees the plan only every `frame_stride` steps inherits the ceiling of "waypoints
every frame_stride": straight lines between plan frames cut the expert's orbits around blocks.
Prints a table; writes the JSON (command, seed, hardware) with --out.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import expert as E
from envs.tabletop import tasks as T
from envs.tabletop.env import BatchEnv
from eval.closed_loop import Chunk, LoopConfig, run_episodes
from vlp_jax import checks, errors
from vlp_jax.files import save_json

RESET_SEED = 2**30  # the evaluation's held-out boards


def expert_rollout(env: BatchEnv, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The expert's `steps` actions [N, steps, 2] and pusher positions after each [N, steps, 2]
    from the worlds as they are; the worlds are left as they were (as `env.expert_video`)."""
    saved = env._state
    k_init, k_act = jax.random.split(jax.random.PRNGKey(seed))
    expert = jax.vmap(E.init_state)(jax.random.split(k_init, env.num_envs))
    argument = jnp.asarray(env.argument)
    actions, positions = [], []
    try:
        for t in range(steps):
            o = env._state.obs
            keys = jax.random.split(jax.random.fold_in(k_act, t), env.num_envs)
            action, expert, _, _ = E.batch_act(
                env.task_id, argument, expert, o["block_poses"], o["effector_translation"],
                o["effector_target"], keys,
            )
            env._state = env._step(env._state, action)
            actions.append(np.asarray(action))
            positions.append(np.asarray(env._state.obs["effector_translation"]))
    finally:
        env._state = saved
    return np.stack(actions, 1), np.stack(positions, 1)


def replanner(mode: str, spacing: int, chunk_steps: int, cap: float):
    """A Replanner: "replay" the expert's actions, or steer at its pusher every `spacing` steps."""

    def replan(env, obs, rng) -> Chunk:
        seed = int(jax.random.randint(rng, (), 0, 2**31 - 1))
        actions, positions = expert_rollout(env, chunk_steps, seed)

        def act(i, obs):
            if mode == "replay":
                return actions[:, i]
            goal = positions[:, min((i // spacing + 1) * spacing, chunk_steps) - 1]
            return np.clip(goal - np.asarray(obs["effector_target"]), -cap, cap)

        return Chunk(chunk_steps, act)

    return replan


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.waypoints", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=20, help="boards per task (one batch)")
    p.add_argument("--spacings", type=int, nargs="+", default=[1, 5], help="waypoint spacings s")
    p.add_argument("--frames", type=int, default=4, help="plan frames executed per replan")
    p.add_argument("--stride", type=int, default=5, help="control steps per plan frame")
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--cap", type=float, default=0.04, help="per-axis setpoint step (m)")
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument("--out", help="JSON to write (default: print only)")
    args = p.parse_args(argv)
    for name in ("episodes", "frames", "stride", "max_steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.spacings) < 1 or not 0 < args.cap <= 0.1:
        raise ValueError(
            f"--spacings must be >= 1 and 0 < --cap <= 0.1; got {args.spacings}, {args.cap}"
        )
    from train.common import device_description

    chunk = args.frames * args.stride
    loop = LoopConfig(max_steps=args.max_steps, frames_per_plan=args.frames,
                      calls_per_frame=args.stride)
    rows = {"replay (the expert, replanned)": ("replay", 1)}
    rows |= {f"waypoints every {s} steps": ("waypoints", s) for s in args.spacings}
    out = {"rows": {}, "_meta": {
        "command": "python -m eval.waypoints " + " ".join(sys.argv[1:] if argv is None else argv),
        "reset_seed": RESET_SEED, "seed": args.seed, "replan_every": chunk,
        "max_steps": args.max_steps, "cap_m": args.cap, "hardware": device_description(),
    }}
    rows = {name: replanner(mode, spacing, chunk, args.cap)
            for name, (mode, spacing) in rows.items()}
    return run_rows(rows, args.episodes, loop, args.seed, out, args.out)


def run_rows(rows: dict, episodes: int, loop: LoopConfig, seed: int, out: dict,
             path: str | None = None) -> dict:
    """Runs each {name: Replanner} of `rows` on `episodes` held-out boards per task; fills
    out["rows"][name][task] (reward, success, n, mean_steps, wall_s), prints the table's rows and
    writes `out` as JSON to `path` (if given). Returns `out`."""
    envs = {task: BatchEnv(task, episodes, "cpu", (24, 40), held_out_goals=True)
            for task in T.TASKS}
    out.setdefault("rows", {})
    for name, replan in rows.items():
        cells = {}
        for task, env in envs.items():
            start = time.time()
            ep = run_episodes(env, RESET_SEED, replan, loop, jax.random.PRNGKey(seed))
            cells[task] = {"reward": float(ep.reward.mean()), "success": float(ep.success.mean()),
                           "n": episodes, "mean_steps": float(ep.steps.mean()),
                           "wall_s": round(time.time() - start, 1)}
        out["rows"][name] = cells
        print(f"| {name} | " + " | ".join(
            f"{c['reward']:.1f} / {100 * c['success']:.0f}%" for c in cells.values()) + " |",
            flush=True)
    if path:
        save_json(path, out)
        print(f"wrote {path}")
    return out

if __name__ == "__main__":
    errors.run_main(main)
