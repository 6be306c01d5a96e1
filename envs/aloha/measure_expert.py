"""The scripted expert's success on the bimanual stacking task, over seeded episodes on MuJoCo's C
engine: prints a table and writes a JSON record.

    python -m envs.aloha.measure_expert --episodes 100 --out results/aloha_expert.json

Episode k starts from `envs.aloha.expert.sample_reachable_layout(jax.random.key(seed + k))` (the
layout of env.sample_layout for that key, drawn again from keys split from it where the arm
on an object's side cannot reach its grasp or place), arms at home, and runs
`envs.aloha.expert.run_episode` (its plan of five labelled sub-steps, each tried up to --attempts
times). Recorded: the success rate with its 95% Wilson interval, the steps (50 Hz control steps) of
the successful episodes, each placement's completion rate, the final reward, episodes/s and
control steps/s of the whole loop (planning, IK and physics, one thread), the seeds, the command,
the hardware and the commit.
"""

from __future__ import annotations

import argparse
import platform
import shlex
import subprocess
import sys
import time

import jax
import numpy as np

from envs.aloha import env as A
from envs.aloha import tasks as T
from envs.aloha.expert import run_episode, sample_reachable_layout
from vlp_jax import checks, errors
from vlp_jax.files import save_json
from vlp_jax.stats import wilson


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def measure(episodes: int, seed: int, attempts: int) -> dict:
    """Run the episodes; the record main() writes (without command, hardware and commit)."""
    engine = A.CEngine(num_threads=1)
    seeds = list(range(seed, seed + episodes))
    rows = []
    start = time.perf_counter()
    for s in seeds:
        poses, draws = sample_reachable_layout(jax.random.key(s), engine.model)
        ep = run_episode(poses, engine, attempts=attempts)
        done = np.asarray(T.placements(A.object_poses(ep["qpos"][-1])))
        rows.append(
            dict(
                seed=s,
                success=bool(done.all()),
                reward=float(ep["reward"][-1]),
                steps=int(len(ep["action"])),
                placements=done.astype(int).tolist(),
                tries=ep["tries"].tolist(),
                layout_draws=draws,
            )
        )
        r = rows[-1]
        print(
            f"seed {s:4d}  reward {r['reward']:5.1f}  steps {r['steps']:5d}  "
            f"placements {r['placements']}  tries {r['tries']}",
            flush=True,
        )
    seconds = time.perf_counter() - start
    wins = [r for r in rows if r["success"]]
    lo, hi = wilson(len(wins), len(rows))
    steps = np.array([r["steps"] for r in wins], float)
    placements = np.array([r["placements"] for r in rows], float)
    return dict(
        episodes=len(rows),
        successes=len(wins),
        success_rate=len(wins) / len(rows),
        success_ci95_wilson=[lo, hi],
        steps_of_successes=dict(
            mean=float(steps.mean()) if len(steps) else None,
            median=float(np.median(steps)) if len(steps) else None,
        ),
        placement_rates=dict(zip(T.PLACEMENTS, placements.mean(axis=0).tolist(), strict=True)),
        reward_mean=float(np.mean([r["reward"] for r in rows])),
        seconds=seconds,
        episodes_per_s=len(rows) / seconds,
        control_steps_per_s=sum(r["steps"] for r in rows) / seconds,
        seeds=seeds,
        rows=rows,
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=checks.positive_int, default=100)
    parser.add_argument("--seed", type=checks.seed, default=0, help="seed of the first episode")
    parser.add_argument("--attempts", type=checks.positive_int, default=3,
                        help="tries per sub-step")
    parser.add_argument("--hardware", default=f"{platform.machine()} CPU")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    checks.check_seed(args.seed + args.episodes - 1, "--seed + --episodes - 1 (the last seed)")
    record = measure(args.episodes, args.seed, args.attempts)
    record = dict(
        command=shlex.join(
            ["python", "-m", "envs.aloha.measure_expert", *(sys.argv[1:] if argv is None else argv)]
        ),
        hardware=args.hardware,
        commit=_commit(),
        **record,
    )
    lo, hi = record["success_ci95_wilson"]
    print(
        f"\n{'success':24s} {record['successes']}/{record['episodes']} "
        f"({100 * record['success_rate']:.1f}%, 95% CI {100 * lo:.1f}-{100 * hi:.1f}%)"
    )
    steps = record["steps_of_successes"]
    if steps["mean"] is not None:
        print(f"{'steps of successes':24s} mean {steps['mean']:.0f}, median {steps['median']:.0f}")
    for name, rate in record["placement_rates"].items():
        print(f"{name:24s} {100 * rate:.1f}%")
    print(f"{'reward mean':24s} {record['reward_mean']:.1f}")
    print(f"{'episodes/s':24s} {record['episodes_per_s']:.3f}")
    print(f"{'control steps/s':24s} {record['control_steps_per_s']:.0f}")
    if args.out:
        save_json(args.out, record, indent=2)


if __name__ == "__main__":
    errors.run_main(main)
