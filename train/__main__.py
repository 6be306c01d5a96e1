"""Trains vlp-jax's models: `python -m train --model MODEL --config SIZE --workdir DIR`.

    python -m train --model all       --config small --workdir workdirs/small   # every model
    python -m train --model video     --config small --workdir workdirs/small
    python -m train --model vlm       --config small --workdir workdirs/small
    python -m train --model policy    --config small --workdir workdirs/small   # goal, inverse
    python -m train --model baselines --config small --workdir workdirs/small   # unipi, lang

MODEL is one model (video, vlm, goal_policy, inverse, unipi, lang_policy, lang_policy_short) or
a group (policy, baselines, all). Each model trains in DIR/<model>/ and resumes there if
interrupted; the dataset is `data/<SIZE>` (or --data) and is generated when absent.
DIR/train_summary.json collects every trained model's held-out metrics, wall time and device.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from train import baselines, common, configs, policy, video, vlm

ENTRY_POINTS = {
    "video": video,
    "vlm": vlm,
    "goal_policy": policy,
    "inverse": policy,
    "unipi": baselines,
    "lang_policy": baselines,
    "lang_policy_short": baselines,
}
GROUPS = {
    "policy": ("goal_policy", "inverse"),
    "baselines": baselines.MODEL_NAMES,
    "all": tuple(ENTRY_POINTS),
}
SUMMARY = "train_summary.json"


def run(
    models,
    config_name: str,
    workdir: str,
    data_path: str | None = None,
    num_steps: int | None = None,
) -> dict:
    """Trains `models` in order in workdir/<model>/; updates and returns workdir's summary.

    `data_path` and `num_steps` override the configs' dataset path and step count."""
    path = os.path.join(workdir, SUMMARY)
    summary = {}
    if os.path.exists(path):
        with open(path) as f:
            summary = json.load(f)
    for model in models:
        config = configs.get_config(model, config_name)
        if data_path is not None:
            config.data.path = data_path
        if num_steps is not None:
            config.num_steps = num_steps
        start = time.perf_counter()
        final = ENTRY_POINTS[model].train_and_evaluate(config, os.path.join(workdir, model))
        summary[model] = {
            "held_out": {k.removeprefix("eval/"): v for k, v in final.items()
                         if k.startswith("eval/")},
            "steps": final["step"],
            "wall_s": time.perf_counter() - start,
            "device": common.device_description(),
            "config": config_name,
            "data": config.data.path,
        }
        os.makedirs(workdir, exist_ok=True)
        with open(path, "w") as f:
            json.dump(summary, f, indent=2)
    return summary


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", required=True, choices=(*ENTRY_POINTS, *GROUPS))
    parser.add_argument("--config", required=True, choices=configs.CONFIG_NAMES)
    parser.add_argument("--workdir", required=True, help="e.g. workdirs/<config>")
    parser.add_argument("--data", default=None, help="dataset directory (default data/<config>)")
    parser.add_argument(
        "--num_steps", type=int, default=None, help="override every model's steps (smoke runs)"
    )
    args = parser.parse_args(argv)
    models = GROUPS.get(args.model, (args.model,))
    summary = run(models, args.config, args.workdir, args.data, args.num_steps)
    for model in models:
        entry = summary[model]
        metrics = ", ".join(f"{k}={v:.4g}" for k, v in entry["held_out"].items())
        print(f"{model}: {metrics} ({entry['wall_s']:.0f} s on {entry['device']})")


if __name__ == "__main__":
    main()
