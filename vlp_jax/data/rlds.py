"""The RLDS layout: episodes in tensorflow-datasets array_record files, which RLDS tooling reads.

    <path>/COMPLETE.json             the marker (`directory`), "storage": "rlds"
    <path>/<name>/1.0.0/             a tensorflow-datasets builder directory (dataset_info.json,
                                     features.json, <name>-<split>.array_record-NNNNN-of-MMMMM)

RLDS tooling opens it with `tfds.builder_from_directory("<path>/<name>/1.0.0")`. One episode is
`{"steps": Dataset({...per step...}), "episode_metadata": {...}}`; see `episode_features`.

Nothing here imports TensorFlow, and tensorflow-datasets and array_record are imported only inside
the functions that write or read this layout, so importing the module costs neither (the GPU path
trains on the flat layout and must not load them). tensorflow-datasets writes array_record files
without TensorFlow, and reading parses the stored examples with tensorflow-datasets' NumPy example
parser. The public decoding path (`as_data_source()`) decodes a `tfds.features.Dataset` one step
at a time; parsing the record once and decoding whole columns keeps `load_flat` free of per-step
Python work apart from one zlib call per image and a decode and table lookup per instruction
string.
"""

from __future__ import annotations

import collections.abc
import functools
import os
import re
import shutil
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from vlp_jax.data.directory import _atomic_directory, _read_marker, _write_marker
from vlp_jax.data.schema import (
    MARKER,
    TABLETOP,
    TRAIN_SPLIT,
    VERSION,
    Domain,
    _check_domain_and_name,
    _check_episode,
    _check_split_names,
    _step_arrays,
)

_READ_CHUNK = 64  # records read from a shard at once by load_flat


def _put(tree: dict, path: Sequence[str], value) -> None:
    for part in path[:-1]:
        tree = tree.setdefault(part, {})
    tree[path[-1]] = value


def episode_features(image_shape: Sequence[int], domain: Domain = TABLETOP):
    """The RLDS feature spec of one episode of `domain` (a `tfds.features.FeaturesDict`), images
    `uint8 [H, W, 3]` (or `[V, H, W, 3]`, V views) stored zlib-compressed, the domain's state
    arrays at their paths, the action float32 [action_dim].

    Images use `tfds.features.Tensor`, not `tfds.features.Image`, whose encoder needs TensorFlow.
    `tfds.features.Dataset` (RLDS's steps feature) writes and reads without TensorFlow.
    """
    import tensorflow_datasets as tfds

    image_shape = domain.check_image_shape(image_shape)
    tensor = tfds.features.Tensor
    scalar = tfds.features.Scalar
    zlib_encoding = tfds.features.Encoding.ZLIB
    steps = {
        "observation": {"image": tensor(shape=image_shape, dtype=np.uint8, encoding=zlib_encoding)}
    }
    for path, dtype, shape in domain.state.values():
        _put(steps, path, tensor(shape=shape, dtype=dtype))
    steps |= {
        "action": tensor(shape=(domain.action_dim,), dtype=np.float32),
        "reward": scalar(dtype=np.float32, doc="task reward in [0, 100] after this step"),
        "discount": scalar(dtype=np.float32, doc="0 at terminal steps, else 1"),
        "is_first": scalar(dtype=np.bool_),
        "is_last": scalar(dtype=np.bool_),
        "is_terminal": scalar(dtype=np.bool_),
        "instruction": tfds.features.Text(doc="short-horizon instruction active at this step"),
        "goal": tfds.features.Text(doc="long-horizon goal of the episode"),
        "segment_index": scalar(dtype=np.int32),
        "steps_to_go_segment": scalar(dtype=np.int32),
        "steps_to_go_episode": scalar(dtype=np.int32),
    }
    metadata = {
        "task": tfds.features.Text(),
        "goal": tfds.features.Text(),
        "seed": scalar(dtype=np.int64),
        "success": scalar(dtype=np.bool_),
        "num_steps": scalar(dtype=np.int32),
    }
    return tfds.features.FeaturesDict(
        {"steps": tfds.features.Dataset(steps), "episode_metadata": metadata}
    )


def _to_rlds(ep: Mapping, length: int, domain: Domain) -> dict:
    """Flat episode dict -> nested RLDS example (arrays with a leading T axis)."""
    steps = {"observation": {"image": np.asarray(ep["image"])}}  # [T, H, W, 3] or [T, V, H, W, 3]
    for key, (path, dtype, _) in _step_arrays(domain).items():
        _put(steps, path, np.asarray(ep[key], dtype=dtype))
    is_terminal = steps["is_terminal"]  # [T]
    steps["discount"] = (~is_terminal).astype(np.float32)  # [T]
    steps["is_first"] = np.arange(length) == 0  # [T]
    steps["is_last"] = np.arange(length) == length - 1  # [T]
    steps["instruction"] = list(ep["instruction"])
    steps["goal"] = [ep["goal"]] * length
    metadata = {
        "task": ep["task"],
        "goal": ep["goal"],
        "seed": np.int64(ep["seed"]),
        "success": bool(ep["success"]),
        "num_steps": np.int32(length),
    }
    return {"steps": steps, "episode_metadata": metadata}


@functools.cache
def _episode_builder():
    """The tensorflow-datasets builder class, defined on first use so that importing this module
    does not import tensorflow-datasets."""
    import tensorflow_datasets as tfds

    class _EpisodeBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        """Writes the episodes handed to it; one builder per `write_dataset` call."""

        VERSION = tfds.core.Version(VERSION)
        # Nothing is downloaded, so there are no checksums to look up; the lookup would walk this
        # package's resources, which fails for some installs (e.g. editable namespace packages).
        url_infos = None

        def __init__(
            self,
            *,
            name: str,
            domain: Domain,
            image_shape,
            splits: Mapping[str, Iterable],
            **kwargs,
        ):
            self.name = name
            self._domain = domain
            self._image_shape = domain.check_image_shape(image_shape)
            self._splits = splits
            self.counts: dict[str, dict[str, int]] = {}
            super().__init__(file_format="array_record", **kwargs)

        def _info(self) -> tfds.core.DatasetInfo:
            return tfds.core.DatasetInfo(
                builder=self,
                description=self._domain.description,
                features=episode_features(self._image_shape, self._domain),
                disable_shuffling=True,  # episode i of a split is the i-th episode written
            )

        def _split_generators(self, dl_manager):
            del dl_manager
            return {split: self._generate_examples(split) for split in self._splits}

        def _generate_examples(self, split):
            episodes = self._splits[split]
            total = len(episodes) if isinstance(episodes, collections.abc.Sized) else None
            counts = self.counts.setdefault(split, {"episodes": 0, "steps": 0})
            for index, ep in enumerate(tqdm(episodes, desc=f"{split} episodes", total=total)):
                length = _check_episode(ep, index, self._image_shape, self._domain)
                counts["episodes"] += 1
                counts["steps"] += length
                yield index, _to_rlds(ep, length, self._domain)
            if not counts["episodes"]:
                # tensorflow-datasets would stop on an anonymous assertion about an empty split.
                raise ValueError(f"split {split!r} holds no episodes; a dataset needs at least one")

    return _EpisodeBuilder


def write_dataset(
    path: str | os.PathLike,
    splits: Mapping[str, Iterable[Mapping]],
    *,
    image_shape: Sequence[int],
    domain: Domain = TABLETOP,
    name: str | None = None,
    num_shards: int | None = None,
    overwrite: bool = False,
    wait: bool = False,
) -> str:
    """Writes every split of a dataset of `domain` at once, e.g. `{"train": eps, "validation":
    eps}`; `name` (the RLDS builder's) defaults to the domain's, `image_shape` is one that
    `domain.check_image_shape` takes.

    Each episode is a flat dict of numpy arrays with a leading T axis: "image" uint8
    [T, H, W, 3] (or [T, V, H, W, 3] for a domain of V views), "action" float32 [T, action_dim],
    each of the domain's state arrays (tabletop: "effector_translation" / "effector_target"
    float32 [T, 2], "block_poses" float32 [T, 8, 3]), "reward" float32 [T], "segment_index" /
    "steps_to_go_segment" / "steps_to_go_episode" int32 [T], "is_terminal" bool [T],
    "instruction" list of T str, and "goal" (str), "task" (str), "seed" (int), "success" (bool).
    Other keys are ignored. is_first, is_last, discount (0 where terminal) and num_steps are
    derived. A bad episode raises ValueError naming the episode, the key and what it must be.

    The data is written to a temporary sibling directory and renamed to `path` only after every
    split is complete and the completion marker is in place, so a crash never leaves a dataset
    that reads as whole. An existing `path` raises FileExistsError unless `overwrite=True`, and
    even then it is replaced only when it is an empty directory or a complete dataset: nothing
    else is ever deleted. A split without episodes raises ValueError.

    One writer at a time: a lock beside `path` (`.<basename>.lock`) is held while writing; a
    second writer raises `vlp_jax.files.LockedError`, or with `wait=True` waits and then meets the
    finished dataset (FileExistsError without `overwrite`). Leftovers of killed writers
    (`.<basename>.incomplete-*`) are removed by the next writer. The dataset gets the usual
    permissions (0777 less the umask). `num_shards` per split: None lets tensorflow-datasets
    choose by size. Returns `path` (absolute).
    """
    import tensorflow_datasets as tfds

    name = _check_domain_and_name(domain, name)
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ValueError(f"name must be lower_snake_case, got {name!r}")
    _check_split_names(splits)
    if num_shards is not None and num_shards < 1:
        raise ValueError(f"num_shards must be >= 1 or None, got {num_shards}")
    image_shape = domain.check_image_shape(image_shape)
    with _atomic_directory(path, overwrite, wait) as (path, tmp):
        builder = _episode_builder()(
            name=name, domain=domain, image_shape=image_shape, splits=splits, data_dir=tmp
        )
        downloads = os.path.join(tmp, "downloads")
        builder.download_and_prepare(
            download_dir=downloads,
            download_config=tfds.download.DownloadConfig(num_shards=num_shards),
        )
        shutil.rmtree(downloads, ignore_errors=True)
        _write_marker(tmp, name, "rlds", image_shape, domain, builder.counts)
    return path


def write_episodes(
    path: str | os.PathLike,
    episodes: Iterable[Mapping],
    *,
    image_shape: Sequence[int],
    domain: Domain = TABLETOP,
    name: str | None = None,
    split: str = TRAIN_SPLIT,
    num_shards: int | None = None,
    overwrite: bool = False,
) -> str:
    """Writes a dataset holding one split; see `write_dataset` for the episode dict."""
    return write_dataset(
        path,
        {split: episodes},
        image_shape=image_shape,
        domain=domain,
        name=name,
        num_shards=num_shards,
        overwrite=overwrite,
    )


def _get(tree: Mapping, path: Sequence[str]):
    for part in path:
        tree = tree[part]
    return tree


class EpisodeReader(collections.abc.Sequence):
    """Random access to the episodes of one split; `reader[i]` is the flat episode dict.

    The dict holds what `write_dataset` took for the dataset's domain (`reader.domain`, from the
    marker; strings as str, "instruction" a list of str) plus "is_first", "is_last", "discount"
    and "num_steps".
    """

    def __init__(self, path: str | os.PathLike, split: str = TRAIN_SPLIT):
        path = os.path.abspath(os.fspath(path))
        marker = _read_marker(path)
        if split not in marker["splits"]:
            raise ValueError(
                f"dataset at {path} has no split {split!r}; it has {sorted(marker['splits'])}"
            )
        if marker["storage"] != "rlds":
            raise ValueError(
                f"dataset at {path} is stored {marker['storage']!r}, which holds flat arrays for "
                "training, not RLDS episodes: read it with load_flat"
            )
        import tensorflow_datasets as tfds
        from array_record.python import array_record_module
        from tensorflow_datasets.core import example_parser

        self.path = path
        self.split = split
        self.domain: Domain = marker["domain"]
        self.image_shape: tuple[int, ...] = marker["image_shape"]  # (H, W, 3) or (V, H, W, 3)
        self.num_episodes, self.num_steps = marker["splits"][split]
        builder_dir = os.path.join(path, marker["name"], marker["version"])
        try:
            info = tfds.builder_from_directory(builder_dir).info
            split_info = info.splits[split]
        except Exception as e:  # tfds raises assorted types for a broken builder directory
            raise ValueError(f"dataset at {path} is corrupt: cannot read {builder_dir}: {e}") from e
        self._parser = example_parser.ExampleParserNp(info.features.get_serialized_info())
        self._files = [os.path.join(builder_dir, f) for f in split_info.filenames]
        self._readers = []
        for file, expected in zip(self._files, split_info.shard_lengths, strict=True):
            try:
                reader = array_record_module.ArrayRecordReader(file)
                found = reader.num_records()
            except (RuntimeError, OSError, ValueError) as e:
                raise ValueError(f"dataset file {file} is corrupt or unreadable: {e}") from e
            if found != expected:
                raise ValueError(
                    f"dataset file {file} is corrupt: {found} records, {expected} expected"
                )
            self._readers.append(reader)
        self._offsets = np.cumsum([0, *split_info.shard_lengths])  # [num_shards + 1]
        if self._offsets[-1] != self.num_episodes:
            raise ValueError(
                f"dataset at {path} is corrupt: split {split!r} has {self._offsets[-1]} "
                f"episodes in its files, {self.num_episodes} in {MARKER}"
            )

    def __len__(self) -> int:
        return self.num_episodes

    def __getitem__(self, i: int) -> dict:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"episode index must be an int, got {type(i).__name__}")
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} out of range for {len(self)} episodes")
        i = int(i) % len(self)
        shard = int(np.searchsorted(self._offsets, i, side="right")) - 1
        file = self._files[shard]
        try:
            record = self._readers[shard].read([i - int(self._offsets[shard])])[0]
        except RuntimeError as e:
            raise ValueError(f"dataset file {file} is corrupt: {e}") from e
        return self._decode(file, record)

    def __iter__(self) -> Iterator[dict]:
        """Every episode in split order, read from the files in chunks."""
        for file, reader, count in zip(
            self._files, self._readers, np.diff(self._offsets), strict=True
        ):
            for start in range(0, int(count), _READ_CHUNK):
                try:
                    chunk = reader.read(list(range(start, min(start + _READ_CHUNK, int(count)))))
                except RuntimeError as e:
                    raise ValueError(f"dataset file {file} is corrupt: {e}") from e
                for record in chunk:
                    yield self._decode(file, record)

    def _decode(self, file: str, record: bytes) -> dict:
        from google.protobuf.message import DecodeError

        try:
            return self._decode_unchecked(record)
        except (DecodeError, KeyError, ValueError, TypeError, zlib.error) as e:
            raise ValueError(f"dataset file {file} is corrupt: undecodable episode: {e}") from e

    def _decode_unchecked(self, record: bytes) -> dict:
        example = self._parser.parse_example(record)
        steps, metadata = example["steps"], example["episode_metadata"]
        length = int(metadata["num_steps"])
        frames = steps["observation"]["image"]  # [T] zlib-compressed frames
        if len(frames) != length:
            raise ValueError(f"{len(frames)} images for num_steps={length}")
        image = np.frombuffer(b"".join(map(zlib.decompress, frames)), np.uint8)
        ep = {"image": image.reshape(length, *self.image_shape)}  # [T, H, W, 3] or [T, V, H, W, 3]
        for key, (path, dtype, shape) in _step_arrays(self.domain).items():
            ep[key] = np.asarray(_get(steps, path), dtype=dtype).reshape(length, *shape)
        ep["discount"] = np.asarray(steps["discount"], np.float32).reshape(length)
        ep["is_first"] = np.asarray(steps["is_first"], np.bool_).reshape(length)
        ep["is_last"] = np.asarray(steps["is_last"], np.bool_).reshape(length)
        ep["instruction"] = [s.decode() for s in steps["instruction"]]
        if len(ep["instruction"]) != length:
            raise ValueError(f"{len(ep['instruction'])} instructions for num_steps={length}")
        ep["goal"] = _text(metadata["goal"])
        ep["task"] = _text(metadata["task"])
        ep["seed"] = int(metadata["seed"])
        ep["success"] = bool(metadata["success"])
        ep["num_steps"] = length
        return ep


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def open_dataset(path: str | os.PathLike, split: str = TRAIN_SPLIT) -> EpisodeReader:
    """Opens one split of a dataset written by `write_dataset` for random episode access.

    Raises FileNotFoundError if `path` does not exist, ValueError if it is incomplete or not a
    dataset, if a record file is corrupt (naming the file), or if `split` is unknown.
    """
    return EpisodeReader(path, split)
