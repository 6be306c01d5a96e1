"""Trains vlp-jax's models: `python -m train --model MODEL --config NAME --workdir DIR`.

    python -m train --model all       --config small --workdir workdirs/small   # every model
    python -m train --model video     --config small --workdir workdirs/small
    python -m train --model vlm       --config small --workdir workdirs/small
    python -m train --model policy    --config small --workdir workdirs/small   # goal, inverse
    python -m train --model baselines --config small --workdir workdirs/small   # unipi, lang
    python -m train --model video --config configs/cpu.py --workdir w --config.num_steps=10

NAME is an experiment of `configs/` or the path of a config file; `--config.KEY=VALUE` overrides
a key of every trained model's config (`train.configs`). MODEL is one model of
`vlp_jax.registry` or a group of them (video, vlm, policy, baselines, all; listed below). Each
model trains in DIR/<model>/ and resumes there if interrupted; the dataset is `data/<NAME>` (or
--data) and is generated when absent. DIR/train_summary.json collects every trained model's
held-out metrics, wall time and device; trainings of different models may share DIR at the same
time (each model's own folder admits one run at a time, and the summary is merged under a lock).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import sys

import configs as experiments
from train import common, configs, loop
from vlp_jax import errors, files, registry

# `--model GROUP` trains these, in registry order; a group's make target is `train-GROUP`.
GROUPS = {g: registry.names(group=g) for g in registry.GROUPS} | {"all": registry.MODEL_NAMES}
SUMMARY = "train_summary.json"
SUMMARY_LOCK = ".train_summary.lock"


def entry_point(model: str):
    """The module that trains `model` (its registry `trainer`), imported on first use."""
    return importlib.import_module(registry.get(model).trainer)


def run(
    models, config_name: str, workdir: str, data_path: str | None = None, overrides=(),
    retrain: bool = False,
) -> dict:
    """Trains `models` in order in workdir/<model>/; merges each into workdir's summary and
    returns the summary (every model trained there, by this run or another).

    `config_name` is an experiment of `configs/` or a config file; `data_path` overrides its
    dataset path and each "KEY=VALUE" of `overrides` a key of every trained model's config
    (`num_steps=10`). `retrain` trains a model whose every checkpoint is unreadable again from
    step 0 (`train.loop.retrain_damaged`); without it that model is an error. An entry's
    `wall_s` is its training loop's (a finished model keeps the one it finished with)."""
    summary = {}
    for model in models:
        config = configs.get_config(model, config_name, overrides)
        if data_path is not None:
            config.data.path = data_path
        loop.check_config(config)  # before the dataset is generated or loaded
        with loop.retrain_damaged() if retrain else contextlib.nullcontext():
            final = entry_point(model).train_and_evaluate(config, os.path.join(workdir, model))
        entry = {
            "held_out": {k.removeprefix("eval/"): v for k, v in final.items()
                         if k.startswith("eval/")},
            "steps": final["step"],
            "wall_s": final["wall_s"],
            "device": common.device_description(),
            "config": config_name,
            "data": config.data.path,
        }
        summary = merge_summary(workdir, model, entry)
    return summary


def read_summary(workdir: str) -> dict:
    """workdir's summary ({} when absent). An unreadable one (torn by an old writer) is moved to
    `train_summary.json.corrupt` with one line on stderr, and counts as absent."""
    path = os.path.join(workdir, SUMMARY)
    try:
        with open(path) as f:
            summary = json.load(f)
        if isinstance(summary, dict):
            return summary
    except FileNotFoundError:
        return {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        pass
    os.replace(path, path + ".corrupt")
    print(f"{path} was unreadable; moved it to {path}.corrupt and started anew", file=sys.stderr)
    return {}


def merge_summary(workdir: str, model: str, entry: dict) -> dict:
    """Sets `model`'s entry of workdir's summary and returns the summary.

    Read, update and write happen under a lock, so concurrent trainings in one workdir keep each
    other's entries; the file is replaced atomically, so a reader never sees half of it."""
    with files.lock(
        os.path.join(workdir, SUMMARY_LOCK), what=f"{workdir}/{SUMMARY}", wait=True
    ):
        summary = read_summary(workdir)
        summary[model] = entry
        files.save_json(os.path.join(workdir, SUMMARY), summary, indent=2)
    return summary


def main(argv=None) -> None:
    models = "\n".join(
        f"  {m.name:<18} {m.group:<10} {m.summary}" for m in registry.MODELS.values()
    )
    parser = argparse.ArgumentParser(
        description=__doc__,
        epilog=f"models (name, group):\n{models}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", required=True, choices=tuple(dict.fromkeys((*registry.MODEL_NAMES, *GROUPS)))
    )
    experiments.add_argument(parser)
    parser.add_argument("--workdir", required=True, help="e.g. workdirs/<config>")
    parser.add_argument("--data", default=None, help="dataset directory (default data/<config>)")
    parser.add_argument(
        "--retrain", action="store_true",
        help="train a model whose every checkpoint is unreadable again from step 0 (its old "
        "files are kept in <workdir>/<model>/damaged-run/); without it that is an error",
    )
    argv, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(argv)
    models = GROUPS.get(args.model, (args.model,))
    summary = run(models, args.config, args.workdir, args.data, overrides, args.retrain)
    for model in models:
        entry = summary[model]
        metrics = ", ".join(f"{k}={v:.4g}" for k, v in entry["held_out"].items())
        print(f"{model}: {metrics} ({entry['wall_s']:.0f} s on {entry['device']})")


if __name__ == "__main__":
    errors.run_main(main)
