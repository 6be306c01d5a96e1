"""What both scenes' evaluations share: where the models come from, the evaluation boards' seeds,
and the resumable loop that runs a table cell's episodes in batches through the result store.

Episodes are run in batches of `num_envs` worlds; episode e is world e % num_envs of batch
e // num_envs, reset with `reset_seed(seed, batch)`, so every method meets the same boards. Each
episode is stored under its key (`eval.tables.episode_key`: the cell and the settings, the models'
digest among them) as soon as its batch ends, so a stopped run continues where it stopped.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

import jax
from tqdm import tqdm

import configs as experiments
from eval import tables as TB

# Evaluation boards: reset seeds from here on. The generator's come from seed * 2 (+ 1) *
# 1_000_003 + batch (`envs.generate`), below this for every seed under 500, so no evaluation
# board is a training board.
EVAL_SEED_BASE = 2**30
SEED_STRIDE = 1_000_003  # reset seeds between two --seed values


def reset_seed(seed: int, batch: int) -> int:
    """The reset seed of batch `batch` of an evaluation run with --seed `seed`."""
    return EVAL_SEED_BASE + seed * SEED_STRIDE + batch


def board_settings(goal_texts) -> dict:
    """What fixes an episode's board and goal beyond (seed, episode), for its stored key: the
    reset seeds' base and stride and a digest of the goal phrasings the worlds draw from, so a
    change to either runs the episodes again rather than reading stale ones back."""
    import hashlib
    import json

    text = json.dumps(list(goal_texts), sort_keys=True).encode()
    return {"seed_base": EVAL_SEED_BASE, "seed_stride": SEED_STRIDE,
            "phrasings": hashlib.sha256(text).hexdigest()[:16]}


def run_cell(
    store: TB.ResultStore,
    keys: Sequence[str],
    num_envs: int,
    seed: int,
    label: str,
    run_batch: Callable[[int, int, jax.Array], list[dict]],
) -> list[dict]:
    """The records of episodes 0..len(keys)-1 of one cell: those stored are read back, the rest
    run batch by batch (`run_batch(batch, reset_seed, rng) -> one record per world`, rng
    `fold_in(PRNGKey(seed), batch)`) and stored as each batch ends."""
    todo = [e for e in range(len(keys)) if not store.has(keys[e])]
    with tqdm(total=len(keys), initial=len(keys) - len(todo), desc=label) as bar:
        for batch in sorted({e // num_envs for e in todo}):
            rng = jax.random.fold_in(jax.random.PRNGKey(seed), batch)
            records = run_batch(batch, reset_seed(seed, batch), rng)
            for e in (e for e in todo if e // num_envs == batch):
                store.add(keys[e], records[e % num_envs])
                bar.update(1)
    return [store.get(k) for k in keys]


def add_model_args(p: argparse.ArgumentParser, workdir_help: str, random_help: str) -> None:
    """Where an evaluation's models come from: at most one of --workdir (trained) or
    --random-models (untrained, `random_help` names their sizes), neither meaning the bundle the
    experiment's `tables` section names (`default_workdir`); also --out."""
    models = p.add_mutually_exclusive_group()
    models.add_argument("--workdir", help=workdir_help)
    models.add_argument(
        "--random-models",
        action="store_true",
        help=f"untrained {random_help} (tests the machinery, not the method)",
    )
    p.add_argument(
        "--out", default="workdirs/results",
        help="folder of the tables, episodes and GIFs (default workdirs/results: never the shipped "
        "results/, which `make eval` names)",
    )


def default_workdir(args, parser: argparse.ArgumentParser) -> None:
    """Sets --workdir, where neither it nor --random-models was given, to the bundle the
    experiment's `tables` section names; a usage error where it names none."""
    if args.workdir is not None or args.random_models:
        return
    experiment = experiments.load(args.config) if args.config else None
    tables = experiment.get("tables", None) if experiment is not None else None
    bundle = tables.get("bundle", None) if tables is not None else None
    if bundle is None:
        named = f" (experiment {experiment.name!r} names no tables.bundle)" if experiment else ""
        parser.error("one of the arguments --workdir --random-models is required" + named)
    args.workdir = bundle
