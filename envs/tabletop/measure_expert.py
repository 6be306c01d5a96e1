"""Measures the scripted expert's success per long-horizon task and writes results/expert.json.

    python -m envs.tabletop.measure_expert --episodes 200 --backend cpu --out results/expert.json

Each task runs `--episodes` seeded episodes (seed = --seed + task index) within the step budget of
an experiment's dataset (`--config`, its `data.max_steps`: 600 control steps = 60 s at 10 Hz;
`--max-steps` wins), on its physics (`data.backend`; `--backend` wins). JSON layout:
task -> {"success": fraction 0-1, "episodes": n, "mean_steps": mean steps of solved episodes},
plus "_meta" with the command, backend, seed, budget and hardware.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import jax

import configs as experiments
from envs.tabletop import tasks as T
from envs.tabletop.episodes import rollout_expert, success_summary
from vlp_jax import checks, errors
from vlp_jax.files import save_json


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=checks.positive_int, default=200)
    experiments.add_argument(parser, default="cpu", help_extra=" of its `data` section")
    parser.add_argument(
        "--max-steps", type=checks.positive_int, help="step budget (default: the config's)"
    )
    parser.add_argument("--backend", choices=("cpu", "mjx"), help="default: the config's")
    parser.add_argument("--seed", type=checks.seed, default=0)
    parser.add_argument("--out", default="workdirs/results/expert.json")
    rest, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(rest)
    data = experiments.section(args.config, "data", overrides)
    args.max_steps = args.max_steps or int(data.max_steps)
    args.backend = args.backend or data.backend
    results = {}
    start = time.time()
    for i, task in enumerate(T.TASKS):
        traj = rollout_expert(
            task,
            args.episodes,
            args.max_steps,
            seed=args.seed + i,
            backend=args.backend,
            render_images=False,
        )
        results[task] = success_summary(traj)[task]
        r = results[task]
        print(
            f"{task:16s} success {r['success']:.3f} over {r['episodes']} episodes, "
            f"mean steps {r['mean_steps']:.0f}",
            flush=True,
        )
    results["_meta"] = {
        "command": "python -m envs.tabletop.measure_expert "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "backend": args.backend,
        "seed": args.seed,
        "max_steps": args.max_steps,
        "device": str(jax.devices()[0].device_kind)
        if args.backend == "mjx"
        else platform.processor() or platform.machine(),
        "seconds": round(time.time() - start, 1),
    }
    save_json(args.out, results, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    errors.run_main(main)
