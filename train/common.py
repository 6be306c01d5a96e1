"""Glue every model entry point shares: the dataset, the tokenizer, batches and held-out sets.

Batches leave `batch_fn` as numpy arrays with images still uint8 (a quarter of the float32 bytes
to move to the devices); loss and eval functions turn them into float32 in [0, 1] on device with
`vlp_jax.models.layers.to_float_images`. Strings become int32 tokens on the host.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

import ml_collections
import numpy as np

import configs as experiments
import envs
from envs import generate as envs_generate
from vlp_jax import data, hardware
from vlp_jax.models import layers
from vlp_jax.models.layers import to_float_images
from vlp_jax.text import Tokenizer, with_vocab_size


def ensure_dataset(path: str, name: str) -> str:
    """`path` if it holds a dataset; else generates the `data` section of experiment `name` there
    first.

    A path that exists but holds no finished dataset is an error, not overwritten. Trainings
    that start together generate it once: the others wait for the first's lock and then use
    its dataset.
    """
    path = os.path.abspath(path)
    if not os.path.exists(path):
        print(f"no dataset at {path}: generating the {name!r} dataset there")
        try:
            envs_generate.generate(experiments.load(name).data, path, wait=True)
        except FileExistsError:
            print(f"another process generated the dataset at {path} meanwhile; using it")
    return path


# The last dataset loaded, keyed by (path, completion-marker mtime): `python -m train --model all`
# trains seven models on one dataset, and loading it is a large share of a small model's time.
_LOADED: dict[tuple[str, float], tuple[data.FlatDataset, data.FlatDataset]] = {}


def load_splits(config: ml_collections.ConfigDict) -> tuple[data.FlatDataset, data.FlatDataset]:
    """(train, validation) FlatDatasets of `config.data.path`, generated when absent; the views of
    a multi-view scene come concatenated on channels ([N, H, W, 3V])."""
    path = ensure_dataset(config.data.path, config.data.name)
    key = (path, os.path.getmtime(os.path.join(path, data.MARKER)))
    if key not in _LOADED:
        _LOADED.clear()
        _LOADED[key] = tuple(
            data.views_on_channels(data.load_flat(path, split))
            for split in (data.TRAIN_SPLIT, data.EVAL_SPLIT)
        )
    return _LOADED[key]


def build_tokenizer(*splits: data.FlatDataset, scene: str | None = "tabletop") -> Tokenizer:
    """Vocabulary of every text in `splits` plus every instruction and goal the scene can
    produce (`envs.Scene.texts`; none for a dataset of no registered scene), so that no label a
    task or the planner uses maps to UNK."""
    texts = set(envs.get(scene).texts()) if scene is not None else set()
    for split in splits:
        texts |= set(data.all_texts(split))
    return Tokenizer.build(sorted(texts))


def prepare(config: ml_collections.ConfigDict):
    """Loads both splits and the tokenizer; returns (config with vocab size set, train, val,
    tokenizer). The input config is not changed."""
    train, val = load_splits(config)
    if train.image_shape[:2] != tuple(_image_size(config.model)):
        raise ValueError(
            f"dataset {config.data.path} has {train.image_shape[:2]} images, the model config "
            f"expects {tuple(_image_size(config.model))}"
        )
    channels, have = layers.channels(config.model), train.image_shape[2]
    # The VLM reads the first views (the kitchen's top and front); every other model all of them.
    if channels > have or (channels != have and config.model_name != "vlm"):
        raise ValueError(
            f"dataset {config.data.path} has {have}-channel frames ({have // 3} views), the "
            f"{config.model_name} config reads {channels} (config.model.channels)"
        )
    scene = envs.of_data_domain(data.dataset_domain(config.data.path).name)
    tokenizer = build_tokenizer(train, val, scene=scene.name if scene else None)
    return with_vocab_size(config, tokenizer.vocab_size), train, val, tokenizer


def _image_size(model: ml_collections.ConfigDict) -> tuple[int, int]:
    if "image_size" in model:
        return tuple(model.image_size)
    return (model.height, model.width)


def extras(tokenizer: Tokenizer) -> dict:
    """What a checkpoint carries beside params and config so a loader can rebuild the model."""
    return {"tokenizer": tokenizer.to_dict()}


def to_float(batch: Mapping, keys) -> dict:
    """`batch` with the uint8 images under `keys` as float32 in [0, 1] (inside jit)."""
    return {k: to_float_images(v) if k in keys else v for k, v in batch.items()}


def held_out(sample: Callable[[np.random.Generator, int], dict], count: int, seed: int) -> dict:
    """A fixed set of `count` validation examples: the same ones at every evaluation."""
    return sample(np.random.default_rng((seed, 1)), count)


def chunks(batch: Mapping, size: int):
    """Yields consecutive slices of every array in `batch` of at most `size` rows."""
    n = len(next(iter(batch.values())))
    for start in range(0, n, size):
        yield {k: v[start : start + size] for k, v in batch.items()}


def device_description() -> str:
    """E.g. '1x NVIDIA H100 80GB HBM3' or '8x cpu'."""
    return hardware.devices()
