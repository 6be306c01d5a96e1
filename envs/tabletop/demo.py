"""Expert demo: generates the `tiny` dataset (if absent) and writes, per long-horizon task, a GIF
of one stored episode captioned with its active short-horizon instruction.

    python -m envs.tabletop.demo --out results/demo        # what `make demo-expert` runs
"""

from __future__ import annotations

import argparse
import os

import configs as experiments
from envs.generate import generate
from envs.tabletop import tasks as T
from vlp_jax import checks, errors
from vlp_jax.data import open_dataset
from vlp_jax.viz import write_gif


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", default="data/tiny")
    parser.add_argument("--out", default="workdirs/results/demo")
    parser.add_argument(
        "--stride", type=checks.positive_int, default=2, help="keep every k-th frame in the GIF"
    )
    args = parser.parse_args(argv)
    if not os.path.exists(args.data):
        generate(experiments.load("tiny").data, args.data)
    reader = open_dataset(args.data, "train")
    written = {}
    for i in range(len(reader)):
        episode = reader[i]
        if episode["task"] in written:
            continue
        frames = episode["image"][:: args.stride]
        captions = [
            f"goal: {episode['goal']}\nnow: {text}"
            for text in episode["instruction"][:: args.stride]
        ]
        path = os.path.join(args.out, f"expert_{episode['task']}.gif")
        written[episode["task"]] = write_gif(path, frames, captions, fps=10, scale=8)
        if len(written) == len(T.TASKS):
            break
    for task, path in written.items():
        print(f"{task}: {path}")


if __name__ == "__main__":
    errors.run_main(main)
