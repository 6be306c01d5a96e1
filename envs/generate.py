"""Dataset generation: batched expert rollouts written as an RLDS dataset (tensorflow-datasets).

    python -m envs.generate --config tiny  --out data/tiny     # CPU, dozens of episodes
    python -m envs.generate --config small --out data/small    # one GPU (MJX), thousands
    python -m envs.generate --config small --storage flat      # the same, no tensorflow-datasets
    python -m envs.generate --config cpu --config.train_episodes=100 --out data/cpu100

`--config` names an experiment of `configs/` (or a config file); its `data` section is what this
writes, and `--config.KEY=VALUE` overrides one of its keys.

`--storage flat` writes the training cache that `vlp_jax.data.load_flat` reads without
tensorflow-datasets (a bare GPU machine generates and trains in one command); the default "rlds"
writes the RLDS dataset that RLDS tooling reads.

Only episodes the expert solved within the step budget are written (the value function regresses
steps-to-go, which a failed episode does not define); the generation success rate is printed and
saved in the dataset's `generation.json`. Generation gives up with an error when
`MAX_FRUITLESS_BATCHES` batches of rollouts in a row (the kitchen: `envs.aloha.episodes.
MAX_FAILED_EPISODES` episodes) yield no episode to write, e.g. a step budget too short for the
expert, instead of trying forever.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator

import ml_collections
import numpy as np
from tqdm import tqdm

import configs as experiments
import envs
from envs.tabletop import tasks as T
from envs.tabletop.episodes import instruction_texts, rollout_expert, success_summary
from vlp_jax import errors, files, hardware
from vlp_jax.checks import MAX_SEED

# Consecutive batches of rollouts without one episode to write before generation gives up.
MAX_FRUITLESS_BATCHES = 10


def episodes_from_rollout(traj: dict, seeds: np.ndarray) -> Iterator[dict]:
    """Solved episodes of a batched rollout, in the dataset writer's episode layout."""
    for i in np.flatnonzero(traj["first_success"] >= 0):
        last = int(traj["first_success"][i])  # index of the first solved observation
        steps = last + 1
        action = np.zeros((steps, 2), np.float32)
        action[:last] = traj["action"][i, :last]
        primitive = np.concatenate(
            [traj["primitive"][i, :last], traj["primitive"][i, last - 1 : last]]
        )
        # A segment is a run of one instruction (primitive id), not one of the expert's internal
        # re-choices: those restart on every re-plan, often after one step, with the same text.
        segment = np.concatenate([[0], np.cumsum(primitive[1:] != primitive[:-1])]).astype(np.int32)
        # Steps until the end of the segment each step belongs to, and until the episode's end.
        seg_end = np.zeros(steps, np.int64)
        boundaries = np.flatnonzero(np.diff(segment)) + 1
        starts = np.concatenate([[0], boundaries])
        ends = np.concatenate([boundaries - 1, [steps - 1]])
        for s, e in zip(starts, ends, strict=True):
            seg_end[s : e + 1] = e
        reward = np.concatenate(
            [traj["reward"][i, 1 : last + 1], traj["reward"][i, last : last + 1]]
        )
        goal = T.goal_from_ids(traj["task_id"][i], traj["argument"][i], traj["paraphrase"][i])
        is_terminal = np.zeros(steps, bool)
        is_terminal[-1] = True
        yield {
            "image": traj["image"][i, :steps],
            "effector_translation": traj["effector_translation"][i, :steps].astype(np.float32),
            "effector_target": traj["effector_target"][i, :steps].astype(np.float32),
            "block_poses": traj["block_poses"][i, :steps].astype(np.float32),
            "action": action,
            "reward": reward.astype(np.float32),
            "instruction": list(instruction_texts(primitive)),
            "goal": goal.text,
            "segment_index": segment,
            "steps_to_go_segment": (seg_end - np.arange(steps)).astype(np.int32),
            "steps_to_go_episode": (last - np.arange(steps)).astype(np.int32),
            "is_terminal": is_terminal,
            "task": goal.task,
            "seed": int(seeds[i]),
            "success": True,
        }


class _Split:
    """Generates one split lazily, batch by batch, and keeps the generation statistics."""

    def __init__(self, config, num_episodes: int, seed: int, progress: tqdm):
        self.config, self.num_episodes, self.seed, self.progress = (
            config,
            num_episodes,
            seed,
            progress,
        )
        self.stats = {"attempted": 0, "solved": 0, "written": 0, "by_task": {}}

    def __iter__(self):
        c = self.config
        written, batch_index, fruitless = 0, 0, 0
        while written < self.num_episodes:
            seed = self.seed * 1_000_003 + batch_index
            traj = rollout_expert(
                c.task or None,
                c.batch_size,
                c.max_steps,
                seed,
                backend=c.backend,
                image_shape=tuple(c.image_shape),
                supersample=c.supersample,
            )
            seeds = seed * c.batch_size + np.arange(c.batch_size)
            self.stats["attempted"] += c.batch_size
            self.stats["solved"] += int((traj["first_success"] >= 0).sum())
            for name, s in success_summary(traj).items():
                agg = self.stats["by_task"].setdefault(name, {"attempted": 0, "solved": 0})
                agg["attempted"] += s["episodes"]
                agg["solved"] += round(s["success"] * s["episodes"])
            before = written
            for episode in episodes_from_rollout(traj, seeds):
                if written == self.num_episodes:
                    break
                self.stats["written"] += 1
                written += 1
                self.progress.update(1)
                yield episode
            batch_index += 1
            fruitless = fruitless + 1 if written == before else 0
            if fruitless == MAX_FRUITLESS_BATCHES:
                raise ValueError(
                    f"gave up: {fruitless} batches in a row ({fruitless * c.batch_size} expert "
                    f"rollouts of data.max_steps={c.max_steps} steps) solved no episode, "
                    f"{written} of {self.num_episodes} written; give the expert more steps "
                    f"(--config.max_steps) or check --config.task"
                )


class _AlohaSplit:
    """One split of the bimanual kitchen's expert episodes (`envs.aloha.episodes`)."""

    def __init__(self, config, num_episodes: int, seed: int, progress: tqdm):
        self.config, self.num_episodes, self.seed, self.progress = (
            config, num_episodes, seed, progress
        )
        self.stats = {"attempted": 0, "solved": 0, "written": 0}

    def __iter__(self):
        from envs.aloha import episodes as aloha_episodes

        for episode in aloha_episodes.episodes(
            self.config, self.num_episodes, self.seed, self.stats
        ):
            self.stats["written"] += 1
            self.progress.update(1)
            yield episode


_SPLITS = {"tabletop": _Split, "aloha": _AlohaSplit}  # each scene's expert episodes


def _domain(config):
    """(split class, dataset Domain, per-step image shape) of the config's scene."""
    scene = envs.get(config.domain)
    h, w = config.image_shape
    return _SPLITS[scene.name], scene.domain(), (h, w)


def generate(
    config: ml_collections.ConfigDict,
    out: str,
    overwrite: bool = False,
    storage: str = "rlds",
    wait: bool = False,
) -> dict:
    """Generates and writes the dataset in `storage` ("rlds" or "flat", see `vlp_jax.data`);
    returns the generation statistics.

    `overwrite` and `wait` are `vlp_jax.data.write_dataset`'s: a second generation into `out`
    while one runs raises `LockedError`, or with `wait=True` waits for it (and then meets its
    dataset: FileExistsError unless `overwrite`). `write_flat` keeps the same contract."""
    from vlp_jax import data

    if storage not in data.STORAGES:
        raise ValueError(f"storage must be one of {data.STORAGES}, got {storage!r}")
    check_data_config(config)
    write = data.write_dataset if storage == "rlds" else data.write_flat
    split_class, domain, image_shape = _domain(config)
    data.check_writable(out, overwrite)  # before the rollouts, not after them
    start = time.time()
    total = config.train_episodes + config.validation_episodes
    with tqdm(total=total, desc=f"expert episodes ({config.backend})", unit="ep") as progress:
        splits = {
            "train": split_class(config, config.train_episodes, config.seed * 2, progress),
            "validation": split_class(
                config, config.validation_episodes, config.seed * 2 + 1, progress
            ),
        }
        write(out, splits, image_shape=image_shape, domain=domain, overwrite=overwrite, wait=wait)
    stats = {
        "config": config.to_dict(),
        "storage": storage,
        "device": _device(),
        "seconds": time.time() - start,
        "splits": {name: split.stats for name, split in splits.items()},
    }
    files.save_json(os.path.join(out, "generation.json"), stats, indent=2, default=str)
    return stats


def check_data_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first `data` key whose number no generation can use."""
    for key in ("batch_size", "max_steps", "train_episodes", "validation_episodes", "supersample"):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"data.{key} must be an int >= 1, got {value!r}")
    # A split's seed is 2 * seed (+ 1) and its batches' (or episodes') seeds split_seed *
    # 1_000_003 + k: those must stay 32-bit seeds, or two seeds would draw the same boards.
    limit = (MAX_SEED - 1_000_003) // 2_000_006
    if isinstance(config.seed, bool) or not isinstance(config.seed, int):
        raise ValueError(f"data.seed must be an int, got {config.seed!r}")
    if not 0 <= config.seed <= limit:
        raise ValueError(
            f"data.seed must be in [0, {limit}] (its batches' PRNG seeds, (2 * seed + 1) * "
            f"1_000_003 + k, must fit 32 bits), got {config.seed}"
        )


def _device() -> str:
    return hardware.devices()


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    experiments.add_argument(parser, default="tiny", help_extra=" of its `data` section")
    parser.add_argument("--out", default=None, help="dataset directory (default: data/<config>)")
    parser.add_argument("--episodes", type=int, default=None, help="override train episodes")
    parser.add_argument("--backend", choices=("cpu", "mjx"), default=None)
    parser.add_argument("--storage", choices=("rlds", "flat"), default="rlds")
    parser.add_argument("--validation-episodes", type=int, default=None)
    parser.add_argument("--overwrite", action="store_true")
    argv, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.validation_episodes is not None and args.validation_episodes < 1:
        raise ValueError(f"--validation-episodes must be >= 1, got {args.validation_episodes}")
    experiment = experiments.load(args.config)
    config = experiments.override(experiment.data, overrides, section="data section")
    if args.episodes is not None:
        config.train_episodes = args.episodes
    if args.validation_episodes is not None:
        config.validation_episodes = args.validation_episodes
    if args.backend is not None:
        config.backend = args.backend
    out = args.out or os.path.join("data", experiment.name)
    stats = generate(config, out, overwrite=args.overwrite, storage=args.storage)
    for split, s in stats["splits"].items():
        print(
            f"{split}: {s['written']} episodes written; the expert solved "
            f"{s['solved']}/{s['attempted']} attempted"
        )
    print(f"dataset: {out}  ({stats['seconds']:.1f} s)")


if __name__ == "__main__":
    errors.run_main(main)
