"""Episode dataset (RLDS layout, tensorflow-datasets array_record files) and training samplers.

Domains. What a step holds beyond what every scene shares is described by a `Domain`: the number
of camera views (0: one image uint8 [H, W, 3] per step; V: uint8 [V, H, W, 3]), the scene's state
arrays (key -> path inside the RLDS step, dtype, per-step shape) and the action size. `TABLETOP`
(views 0, effector_translation / effector_target / block_poses, 2-dim actions) is the default of
every function here; another scene declares its own `Domain` in the code that writes its episodes
(this library imports no environment) and passes it to the writers. Readers need no declaration:
the marker records the domain.

Layout on disk. A dataset is one directory written atomically by `write_dataset`:

    <path>/COMPLETE.json             completion marker: name, version, image shape, split sizes,
                                     and "domain" (`Domain.to_json`); a marker without one is
                                     `TABLETOP` (every dataset written before domains existed)
    <path>/<name>/1.0.0/             a tensorflow-datasets builder directory (dataset_info.json,
                                     features.json, <name>-<split>.array_record-NNNNN-of-MMMMM)

RLDS tooling opens it with `tfds.builder_from_directory("<path>/<name>/1.0.0")`. One episode is
`{"steps": Dataset({...per step...}), "episode_metadata": {...}}`; see `episode_features`.

A second layout, "flat", holds what `load_flat` returns and nothing else:

    <path>/COMPLETE.json             the same marker, with "storage": "flat"
    <path>/flat-<split>.npz          the `FlatDataset` arrays of each split (uncompressed), the
                                     domain's state arrays under "state.<key>"; the marker's
                                     "digests" hold each array's sha256 (`files.array_digest`),
                                     which `load_flat` checks where they are recorded

`write_flat` writes it and `load_flat` reads either layout. It needs neither tensorflow-datasets
nor array_record, so a bare accelerator machine generates its training set, stores it and trains
on it with only NumPy; RLDS tooling cannot read it, so it is a training cache, not an export. A
flat dataset whose marker records no domain predates the "state.<key>" names; `load_flat` refuses
it with the command that regenerates it.

Nothing here imports TensorFlow, and tensorflow-datasets and array_record are imported only by the
functions that write or read the RLDS layout (`write_dataset`, `open_dataset`, `load_flat` on an
RLDS dataset). tensorflow-datasets writes array_record files without TensorFlow, and
reading parses the stored examples with tensorflow-datasets' NumPy example parser. The public
decoding path (`as_data_source()`) decodes a `tfds.features.Dataset` one step at a time; parsing
the record once and decoding whole columns keeps `load_flat` free of per-step Python work apart
from one zlib call per image and a decode and table lookup per instruction string.

Splits. "train" is for training; "validation" (`EVAL_SPLIT`) holds the held-out episodes that
evaluation and validation losses use. Write both in one `write_dataset` call.

Samplers draw training examples from a `FlatDataset` (every step in memory) with a
`np.random.Generator`; they never pair frames of two different episodes. They index steps, so
they serve every domain alike: an image is uint8 [..., H, W, 3] with the domain's view axis, if
any, before H. Text stays as Python strings; tokenisation belongs to the trainer.
"""

from __future__ import annotations

import collections.abc
import contextlib
import dataclasses
import functools
import json
import os
import re
import shutil
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from vlp_jax import files

TRAIN_SPLIT = "train"
EVAL_SPLIT = "validation"
NUM_BLOCKS = 8
VERSION = "1.0.0"
MARKER = "COMPLETE.json"
_FORMAT = 1
STORAGES = ("rlds", "flat")  # the marker's "storage"; a marker without one is "rlds"
_READ_CHUNK = 64  # records read from a shard at once by load_flat
_FLAT_STATE = "state."  # prefix of the state arrays' names in a flat .npz

# Per-step numeric arrays every domain has, beside its image, its state arrays and its action
# (float32 [action_dim] at ("action",)): key -> (path inside an RLDS step, dtype, per-step shape).
_COMMON_STEP_ARRAYS = {
    "reward": (("reward",), np.float32, ()),
    "segment_index": (("segment_index",), np.int32, ()),
    "steps_to_go_segment": (("steps_to_go_segment",), np.int32, ()),
    "steps_to_go_episode": (("steps_to_go_episode",), np.int32, ()),
    "is_terminal": (("is_terminal",), np.bool_, ()),
}
# What a state array may not be called (keys of the flat episode dict, as written or as read)...
_RESERVED_KEYS = frozenset(
    {"image", "action", "instruction", "goal", "task", "seed", "success", "num_steps"}
    | {"discount", "is_first", "is_last", *_COMMON_STEP_ARRAYS}
)
# ... and the paths of an RLDS step that are taken.
_RESERVED_PATHS = (
    ("observation", "image"),
    ("action",),
    ("discount",),
    ("is_first",),
    ("is_last",),
    ("instruction",),
    ("goal",),
    *(path for path, _, _ in _COMMON_STEP_ARRAYS.values()),
)

StateSpec = tuple[tuple[str, ...], np.dtype, tuple[int, ...]]  # (path, dtype, per-step shape)


@dataclasses.dataclass(frozen=True)
class Domain:
    """What one scene's episodes hold per step beyond what every scene shares.

    name: lower_snake_case; the default RLDS builder name of its datasets.
    views: 0 for one image uint8 [H, W, 3] per step, V >= 1 for V views uint8 [V, H, W, 3].
    state: each scene-specific per-step array: key in the flat episode dict (a Python identifier)
      -> (path inside the RLDS step, dtype, per-step shape), e.g.
      `{"qpos": (("observation", "qpos"), np.float32, (14,))}`. Stored as given, normalised to
      (tuple of str, np.dtype, tuple of int).
    action_dim: the per-step action is float32 [action_dim].
    description: the RLDS dataset's description (its dataset_info.json).

    Frozen, hashable and JSON-serialisable (`to_json`, `from_json`), so a marker records it and a
    reader rebuilds it without importing the code that declared it.
    """

    name: str
    views: int
    state: Mapping[str, StateSpec]
    action_dim: int
    description: str = ""

    def __post_init__(self):
        what = f"domain {self.name!r}"
        if not isinstance(self.name, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", self.name):
            raise ValueError(f"domain name must be lower_snake_case, got {self.name!r}")
        for field in ("views", "action_dim"):
            value = getattr(self, field)
            low = 0 if field == "views" else 1
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise ValueError(f"{what}: {field} must be an int >= {low}, got {value!r}")
            object.__setattr__(self, field, int(value))
        if not isinstance(self.state, Mapping):
            raise ValueError(f"{what}: state must map keys to (path, dtype, shape)")
        state = {}
        for key, spec in self.state.items():
            state[key] = _state_spec(what, key, spec)
        paths = [path for path, _, _ in state.values()] + list(_RESERVED_PATHS)
        for i, (key, (path, _, _)) in enumerate(state.items()):
            # Two paths collide when one is a prefix of the other (or they are equal).
            others = paths[:i] + paths[i + 1 :]
            clash = [p for p in others if p[: len(path)] == path[: len(p)]]
            if clash:
                raise ValueError(
                    f"{what}: state {key!r} at path {'/'.join(path)} collides with "
                    f"{'/'.join(clash[0])} of the RLDS step"
                )
        object.__setattr__(self, "state", state)
        if not isinstance(self.description, str):
            raise ValueError(f"{what}: description must be a str, got {self.description!r}")

    def __hash__(self) -> int:
        return hash(
            (self.name, self.views, tuple(self.state.items()), self.action_dim, self.description)
        )

    def check_image_shape(self, image_shape: Sequence[int]) -> tuple[int, ...]:
        """The per-step image shape, (H, W, 3) or (V, H, W, 3), of (H, W), (H, W, 3) or (for a
        domain of V views) (V, H, W, 3); ValueError for one that does not fit the domain."""
        shape = tuple(int(s) for s in image_shape)
        if len(shape) == 2:
            shape = (*shape, 3)
        if self.views and len(shape) == 3:
            shape = (self.views, *shape)
        ndim = 4 if self.views else 3
        if (
            len(shape) != ndim
            or shape[-1] != 3
            or min(shape) <= 0
            or shape[:-3]
            not in (
                (),
                (self.views,),
            )
        ):
            allowed = "(H, W) or (H, W, 3)"
            if self.views:
                allowed = f"(H, W), (H, W, 3) or ({self.views}, H, W, 3)"
            raise ValueError(
                f"image_shape must be {allowed} (domain {self.name!r}, {self.views} views), "
                f"got {tuple(image_shape)}"
            )
        return shape

    def to_json(self) -> dict:
        """The marker's "domain": plain JSON types only."""
        return {
            "name": self.name,
            "views": self.views,
            "state": {
                key: {"path": list(path), "dtype": dtype.name, "shape": list(shape)}
                for key, (path, dtype, shape) in self.state.items()
            },
            "action_dim": self.action_dim,
            "description": self.description,
        }

    @classmethod
    def from_json(cls, value: Mapping) -> Domain:
        """The domain `to_json` described."""
        state = {
            key: (tuple(spec["path"]), spec["dtype"], tuple(spec["shape"]))
            for key, spec in value["state"].items()
        }
        return cls(
            name=value["name"],
            views=value["views"],
            state=state,
            action_dim=value["action_dim"],
            description=value.get("description", ""),
        )


def _state_spec(what: str, key, spec) -> StateSpec:
    """One state entry, normalised to (tuple of str, np.dtype, tuple of int)."""
    if not isinstance(key, str) or not key.isidentifier() or key in _RESERVED_KEYS:
        raise ValueError(
            f"{what}: state key {key!r} must be an identifier other than {sorted(_RESERVED_KEYS)}"
        )
    try:
        path, dtype, shape = spec
        path = (path,) if isinstance(path, str) else tuple(path)
        dtype = np.dtype(dtype)
        shape = tuple(shape)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: state {key!r} must be (path, dtype, shape), got {spec!r}") from e
    if not path or not all(isinstance(p, str) and re.fullmatch(r"\w+", p) for p in path):
        raise ValueError(f"{what}: state {key!r} path must be names of word characters, got {path}")
    if dtype.kind not in "biuf":
        raise ValueError(f"{what}: state {key!r} dtype must be bool, int or float, got {dtype}")
    if not all(isinstance(s, (int, np.integer)) and s >= 0 for s in shape):
        raise ValueError(f"{what}: state {key!r} shape must be ints >= 0, got {shape}")
    return path, dtype, tuple(int(s) for s in shape)


TABLETOP = Domain(
    name="tabletop",
    views=0,
    state={
        "effector_translation": (("observation", "effector_translation"), np.float32, (2,)),
        "effector_target": (("observation", "effector_target"), np.float32, (2,)),
        "block_poses": (("observation", "block_poses"), np.float32, (NUM_BLOCKS, 3)),
    },
    action_dim=2,
    description="Scripted-expert pushing episodes for Video Language Planning.",
)


@functools.cache
def _step_arrays(domain: Domain) -> dict[str, StateSpec]:
    """Every per-step numeric array of the domain's flat episode dict: key -> (path inside an
    RLDS step, dtype, per-step shape). Images and text are handled separately."""
    action = {"action": (("action",), np.dtype(np.float32), (domain.action_dim,))}
    return {**domain.state, **action, **_COMMON_STEP_ARRAYS}


@functools.cache
def _episode_keys(domain: Domain) -> tuple[str, ...]:
    return ("image", "instruction", "goal", "task", "seed", "success", *_step_arrays(domain))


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


def _check_episode(ep: Mapping, index: int, image_shape: tuple[int, ...], domain: Domain) -> int:
    """Validates one flat episode dict of `domain` (images `image_shape`, checked by
    `domain.check_image_shape`); returns its length T."""
    where = f"episode {index}"
    if not isinstance(ep, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(ep).__name__}")
    keys = _episode_keys(domain)
    missing = [k for k in keys if k not in ep]
    if missing:
        raise ValueError(
            f"{where}: missing keys {missing}; domain {domain.name!r} expects {list(keys)}"
        )
    image = np.asarray(ep["image"])
    if image.dtype != np.uint8 or image.shape[1:] != image_shape:
        views = f" ({domain.views} views)" if domain.views else ""
        raise ValueError(
            f"{where}: image must be uint8 [T, {', '.join(map(str, image_shape))}]{views}, "
            f"got {image.dtype} {list(image.shape)}"
        )
    length = image.shape[0]
    if length == 0:
        raise ValueError(f"{where}: an episode needs at least one step, got T=0")
    for key, (_, dtype, shape) in _step_arrays(domain).items():
        value = np.asarray(ep[key])
        if value.shape != (length, *shape):
            raise ValueError(
                f"{where}: {key} must have shape {[length, *shape]} (T={length}), "
                f"got {list(value.shape)}"
            )
        if not np.can_cast(value.dtype, dtype, casting="same_kind"):
            raise ValueError(f"{where}: {key} must be {np.dtype(dtype)}, got {value.dtype}")
    instruction = ep["instruction"]
    if isinstance(instruction, str) or len(instruction) != length:
        raise ValueError(f"{where}: instruction must be a list of {length} strings")
    if not all(isinstance(s, str) for s in instruction):
        raise ValueError(f"{where}: instruction must hold str values")
    for key in ("goal", "task"):
        if not isinstance(ep[key], str):
            raise ValueError(f"{where}: {key} must be a str, got {type(ep[key]).__name__}")
    return length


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


def _check_split_names(splits: Mapping) -> None:
    if not splits or not all(isinstance(s, str) and re.fullmatch(r"\w+", s) for s in splits):
        raise ValueError(f"splits must map split names to episode iterables, got {list(splits)}")


def _write_marker(
    directory: str, name: str, storage: str, image_shape, domain: Domain, counts: Mapping,
    digests: Mapping | None = None,
) -> None:
    marker = {
        "format": _FORMAT,
        "storage": storage,
        "name": name,
        "version": VERSION,
        "image_shape": list(image_shape),
        "domain": domain.to_json(),
        "splits": counts,
    }
    if digests is not None:
        marker["digests"] = digests  # split -> array name -> files.array_digest
    files.save_json(os.path.join(directory, MARKER), marker)


@contextlib.contextmanager
def _atomic_directory(path: str | os.PathLike, overwrite: bool, wait: bool = False):
    """`files.atomic_directory` for a dataset: (absolute path, temporary sibling) under the
    writer lock `.<basename>.lock`; `path` must pass `check_writable(path, overwrite)` before the
    work and again before the swap. A write that fails (a full disk, a file-size limit) is an
    OSError naming the dataset, also where the array_record writer reports it as a
    RuntimeError."""
    path = os.path.abspath(os.fspath(path))
    try:
        with files.atomic_directory(
            path, what=f"dataset {path}", check=lambda p: check_writable(p, overwrite), wait=wait
        ) as paths:
            yield paths
    except (FileExistsError, files.LockedError):
        raise
    except OSError as e:
        raise OSError(f"writing the dataset {path} failed ({e}); nothing was written there, "
                      f"free some space and run again") from e
    except RuntimeError as e:
        reason = (str(e).strip().splitlines() or [""])[0]
        if "write" not in reason.lower():
            raise
        raise OSError(f"writing the dataset {path} failed ({reason[:300]}); nothing was "
                      f"written there, free some space and run again") from e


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


def write_flat(
    path: str | os.PathLike,
    splits: Mapping[str, Iterable[Mapping]],
    *,
    image_shape: Sequence[int],
    domain: Domain = TABLETOP,
    name: str | None = None,
    overwrite: bool = False,
    wait: bool = False,
) -> str:
    """Writes every split in the "flat" layout (see the module docstring); same episode dicts,
    domain, checks, writer lock and atomic replacement as `write_dataset`, without
    tensorflow-datasets.

    Each split is flattened in memory (`flat_from_episodes`) and saved as one uncompressed .npz,
    so `load_flat` reads it back without per-episode work. Returns `path` (absolute).
    """
    name = _check_domain_and_name(domain, name)
    _check_split_names(splits)
    image_shape = domain.check_image_shape(image_shape)
    with _atomic_directory(path, overwrite, wait) as (path, tmp):
        counts, digests = {}, {}
        for split, episodes in splits.items():
            flat = flat_from_episodes(
                episodes, image_shape, domain=domain, desc=f"{split} episodes"
            )
            if flat.num_episodes == 0:
                raise ValueError(f"split {split!r} holds no episodes; a dataset needs at least one")
            arrays = _flat_arrays(flat)
            with files.open_atomic(os.path.join(tmp, f"flat-{split}.npz"), "wb") as f:
                np.savez(f, **arrays)
            counts[split] = {"episodes": flat.num_episodes, "steps": flat.num_steps}
            digests[split] = {key: files.array_digest(a) for key, a in arrays.items()}
        _write_marker(tmp, name, "flat", image_shape, domain, counts, digests)
    return path


def _check_domain_and_name(domain: Domain, name: str | None) -> str:
    """The dataset's name (the domain's unless given), once `domain` is known to be a Domain."""
    if not isinstance(domain, Domain):
        raise ValueError(f"domain must be a vlp_jax.data.Domain, got {type(domain).__name__}")
    return domain.name if name is None else name


def _flat_arrays(flat: FlatDataset) -> dict[str, np.ndarray]:
    """The arrays of a flat .npz: each field by name, the state arrays as "state.<key>", the
    string tuples as str arrays; the domain is the marker's."""
    arrays = {}
    for f in dataclasses.fields(FlatDataset):
        value = getattr(flat, f.name)
        if f.name == "state":
            arrays |= {_FLAT_STATE + key: array for key, array in value.items()}
        elif isinstance(value, tuple):
            arrays[f.name] = np.asarray(value, dtype=str)
        elif f.name != "domain":
            arrays[f.name] = value
    return arrays


def check_writable(path: str | os.PathLike, overwrite: bool = False) -> None:
    """Raises FileExistsError unless `write_dataset` / `write_flat` may write `path` (absent, or
    under `overwrite` an empty directory or a complete dataset). Both writers check this
    themselves; a caller checks first to fail before spending time on the episodes."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.lexists(path):
        return
    if not overwrite:
        raise FileExistsError(
            f"dataset path {path} exists; pass overwrite=True (--overwrite) to replace it"
        )
    if os.path.isdir(path) and not os.path.islink(path):
        if not os.listdir(path):
            return
        try:
            _read_marker(path)
            return
        except ValueError:
            pass
    raise FileExistsError(
        f"refusing to overwrite {path}: it is neither an empty directory nor a complete dataset"
    )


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


def _read_marker(path: str) -> dict:
    """The marker of the dataset at `path`, checked; "image_shape" a tuple, "domain" a `Domain`
    (`TABLETOP` where none is recorded; "domain_recorded" says which), "splits" a dict of
    (episodes, steps)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no dataset at {path}: the path does not exist")
    marker_path = os.path.join(path, MARKER)
    if not os.path.isfile(marker_path):
        raise ValueError(
            f"dataset at {path} is incomplete (half-written?) or not a dataset: no {MARKER}"
        )
    try:
        with open(marker_path) as f:
            marker = json.load(f)
        if marker["format"] != _FORMAT:
            raise ValueError(f"format {marker['format']}, expected {_FORMAT}")
        marker["domain_recorded"] = "domain" in marker
        marker["domain"] = Domain.from_json(marker["domain"]) if "domain" in marker else TABLETOP
        marker["image_shape"] = marker["domain"].check_image_shape(marker["image_shape"])
        marker.setdefault("storage", "rlds")
        if marker["storage"] not in STORAGES:
            raise ValueError(f"storage {marker['storage']!r}, expected one of {STORAGES}")
        splits = marker["splits"]
        marker["splits"] = {s: (int(c["episodes"]), int(c["steps"])) for s, c in splits.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"dataset marker {marker_path} is corrupt: {e}") from e
    return marker


def dataset_domain(path: str | os.PathLike) -> Domain:
    """The scene of the dataset at `path` (RLDS or flat), read from its marker."""
    return _read_marker(os.fspath(path))["domain"]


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


@dataclasses.dataclass(frozen=True)
class FlatDataset:
    """Every step of every episode of a split in contiguous arrays (N steps, E episodes) of one
    domain (A = domain.action_dim).

    Per-step arrays are indexed by a global step index in [0, N); episode e owns steps
    episode_start[e] ... episode_start[e] + episode_length[e] - 1, in order.
    """

    image: np.ndarray  # uint8 [N, H, W, 3], or [N, V, H, W, 3] for a domain of V views
    action: np.ndarray  # float32 [N, A]
    state: dict[str, np.ndarray]  # the domain's state arrays, key -> [N, *per-step shape]
    reward: np.ndarray  # float32 [N]
    segment_index: np.ndarray  # int32 [N]
    steps_to_go_segment: np.ndarray  # int32 [N]
    steps_to_go_episode: np.ndarray  # int32 [N]
    is_terminal: np.ndarray  # bool [N]
    instruction_id: np.ndarray  # int32 [N], into `instructions`
    goal_id: np.ndarray  # int32 [N], into `goals`
    episode_index: np.ndarray  # int32 [N]
    step_index: np.ndarray  # int32 [N], position within the episode
    segment_end: np.ndarray  # int64 [N], global index of the last step of this step's segment
    episode_end: np.ndarray  # int64 [N], global index of the last step of this step's episode
    episode_start: np.ndarray  # int64 [E]
    episode_length: np.ndarray  # int32 [E]
    seed: np.ndarray  # int64 [E]
    success: np.ndarray  # bool [E]
    task: tuple[str, ...]  # [E]
    instructions: tuple[str, ...]  # unique instruction strings, in order of first appearance
    goals: tuple[str, ...]  # unique goal strings, in order of first appearance
    domain: Domain

    def __post_init__(self):
        # A scene whose actions are joint targets (the kitchen; its "joints" state has the
        # action's shape) gets the targets in force before each step as a derived state array,
        # "joint_targets": the episode's previous action, and the joints at its first step (the
        # arms start at rest on their targets). The tabletop's analogue, the pusher's setpoint,
        # is recorded; `KitchenBatchEnv` observes the same values.
        joints = self.state.get("joints")
        if (joints is not None and "joint_targets" not in self.state
                and joints.shape[1:] == self.action.shape[1:]):
            steps = np.arange(len(joints))
            first = np.asarray(self.step_index) == 0
            previous = np.where(first, 0, steps - 1)
            self.state["joint_targets"] = np.where(
                first[:, None], joints, self.action[previous]
            ).astype(np.float32)

    @property
    def num_steps(self) -> int:
        return int(self.image.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_start.shape[0])

    @property
    def image_shape(self) -> tuple[int, ...]:
        """(H, W, 3), or (V, H, W, 3) for a domain of V views."""
        return tuple(self.image.shape[1:])


def load_flat(
    path: str | os.PathLike, split: str = TRAIN_SPLIT, *, progress: bool = True
) -> FlatDataset:
    """Loads every step of a split into a `FlatDataset`, from either layout, in the domain its
    marker records (same errors as `open_dataset`; a flat dataset is checked against its marker,
    and one written before domains existed is refused with the command that regenerates it)."""
    path = os.path.abspath(os.fspath(path))
    marker = _read_marker(path)
    domain = marker["domain"]
    if marker["storage"] == "rlds":
        reader = open_dataset(path, split)
        sizes = (reader.num_steps, reader.num_episodes)
        return _flatten(reader, *sizes, reader.image_shape, domain, progress, f"loading {split}")
    if not marker["domain_recorded"]:
        raise ValueError(
            f"dataset at {path} is a flat training cache in the layout before domains (its "
            f"{MARKER} records none); regenerate it: python -m envs.generate --config <its "
            f"config> --storage flat --out {path} --overwrite"
        )
    if split not in marker["splits"]:
        raise ValueError(
            f"dataset at {path} has no split {split!r}; it has {sorted(marker['splits'])}"
        )
    file = os.path.join(path, f"flat-{split}.npz")
    digests = (marker.get("digests") or {}).get(split)
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = {key: z[key] for key in z.files}
    except (OSError, KeyError, ValueError, TypeError, EOFError, zlib.error,
            zipfile.BadZipFile) as e:
        raise ValueError(f"dataset file {file} is corrupt or unreadable: {e}") from e
    if digests is not None:  # datasets written before digests have none
        bad = sorted(k for k in digests.keys() | arrays.keys()
                     if k not in arrays or digests.get(k) != files.array_digest(arrays[k]))
        if bad:
            raise ValueError(
                f"dataset file {file} is corrupt: its arrays {bad[:5]} differ from the sha256 "
                f"{MARKER} recorded when it was written; regenerate the dataset"
            )
    try:
        fields = {"state": {k: arrays[_FLAT_STATE + k] for k in domain.state}, "domain": domain}
        for f in dataclasses.fields(FlatDataset):
            if f.name not in fields:
                value = arrays[f.name]
                text = value.dtype.kind == "U"
                fields[f.name] = tuple(str(v) for v in value) if text else value
        flat = FlatDataset(**fields)
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"dataset file {file} is corrupt or unreadable: {e}") from e
    expected = marker["splits"][split]
    if (flat.num_episodes, flat.num_steps) != expected or flat.image_shape != marker["image_shape"]:
        raise ValueError(
            f"dataset file {file} is corrupt: {flat.num_episodes} episodes, {flat.num_steps} "
            f"steps of {flat.image_shape} images; {MARKER} says {expected} of "
            f"{marker['image_shape']}"
        )
    return flat


def flat_from_episodes(
    episodes: Iterable[Mapping],
    image_shape: Sequence[int],
    *,
    domain: Domain = TABLETOP,
    progress: bool = True,
    desc: str = "episodes",
) -> FlatDataset:
    """A `FlatDataset` of flat episode dicts of `domain` (the layout `write_dataset` takes), in
    order, each checked as `write_dataset` checks it; the dataset of a generator built in
    memory."""
    _check_domain_and_name(domain, None)
    image_shape = domain.check_image_shape(image_shape)
    checked = []
    for index, ep in enumerate(episodes):
        length = _check_episode(ep, index, image_shape, domain)
        checked.append(dict(ep, num_steps=length))
    num = sum(ep["num_steps"] for ep in checked)
    return _flatten(checked, num, len(checked), image_shape, domain, progress, desc)


def _flatten(
    episodes: Iterable[Mapping],
    num: int,
    num_eps: int,
    image_shape: tuple[int, ...],
    domain: Domain,
    progress: bool,
    desc: str,
) -> FlatDataset:
    """Copies `num_eps` episodes holding `num` steps in all into contiguous arrays."""
    arrays = {"image": np.empty((num, *image_shape), np.uint8)}  # [N, H, W, 3] or [N, V, H, W, 3]
    for key, (_, dtype, shape) in _step_arrays(domain).items():
        arrays[key] = np.empty((num, *shape), dtype)
    instruction_id = np.empty(num, np.int32)  # [N]
    episode_start = np.empty(num_eps, np.int64)  # [E]
    episode_length = np.empty(num_eps, np.int32)  # [E]
    goal_of_episode = np.empty(num_eps, np.int32)  # [E]
    seed = np.empty(num_eps, np.int64)  # [E]
    success = np.empty(num_eps, np.bool_)  # [E]
    task: list[str] = []
    instructions: dict[str, int] = {}
    goals: dict[str, int] = {}
    pos = 0
    for e, ep in enumerate(tqdm(episodes, desc=desc, total=num_eps, disable=not progress)):
        length = ep["num_steps"]
        if pos + length > num:
            raise ValueError(f"dataset is corrupt: more steps than {MARKER} records")
        sl = slice(pos, pos + length)
        for key, out in arrays.items():
            out[sl] = ep[key]
        instruction_id[sl] = [
            instructions.setdefault(s, len(instructions)) for s in ep["instruction"]
        ]
        goal_of_episode[e] = goals.setdefault(ep["goal"], len(goals))
        episode_start[e], episode_length[e] = pos, length
        seed[e], success[e] = ep["seed"], ep["success"]
        task.append(ep["task"])
        pos += length
    if pos != num:
        raise ValueError(f"dataset is corrupt: {pos} steps, {num} in {MARKER}")
    episode_index = np.repeat(np.arange(num_eps, dtype=np.int32), episode_length)  # [N]
    step_index = (np.arange(num) - episode_start[episode_index]).astype(np.int32)  # [N]
    # A segment is a maximal run of one segment_index within one episode.
    new_segment = np.ones(num, np.bool_)  # [N]
    new_segment[1:] = (episode_index[1:] != episode_index[:-1]) | (
        arrays["segment_index"][1:] != arrays["segment_index"][:-1]
    )
    segment_id = np.cumsum(new_segment) - 1  # [N]
    segment_last = np.append(np.flatnonzero(new_segment)[1:], num) - 1  # [num_segments]
    state = {key: arrays.pop(key) for key in domain.state}
    return FlatDataset(
        **arrays,
        state=state,
        instruction_id=instruction_id,
        goal_id=goal_of_episode[episode_index],
        episode_index=episode_index,
        step_index=step_index,
        segment_end=segment_last[segment_id].astype(np.int64),
        episode_end=(episode_start + episode_length - 1)[episode_index],
        episode_start=episode_start,
        episode_length=episode_length,
        seed=seed,
        success=success,
        task=tuple(task),
        instructions=tuple(instructions),
        goals=tuple(goals),
        domain=domain,
    )


def views_on_channels(ds: FlatDataset) -> FlatDataset:
    """`ds` with multi-view images [N, V, H, W, 3] as channel-concatenated frames [N, H, W, 3V]
    (view v in channels 3v .. 3v + 2), the layout the models take; a single-view dataset comes
    back as it is."""
    if ds.image.ndim == 4:
        return ds
    n, v, h, w, c = ds.image.shape
    image = np.ascontiguousarray(np.moveaxis(ds.image, 1, 3)).reshape(n, h, w, v * c)
    return dataclasses.replace(ds, image=image)


def all_texts(ds: FlatDataset) -> list[str]:
    """Every unique instruction and goal string, sorted (the tokenizer's vocabulary source)."""
    return sorted(set(ds.instructions) | set(ds.goals))


# ---------------------------------------------------------------------------------------------
# Samplers. Each takes a FlatDataset and a np.random.Generator and returns a dict batch. They
# index steps, so images keep the domain's layout: [B, ..., H, W, 3] is [B, H, W, 3] for one view
# and [B, V, H, W, 3] for V views; A is the domain's action_dim.


def _check_sampler_args(ds: FlatDataset, rng, batch: int) -> None:
    if not isinstance(ds, FlatDataset):
        raise ValueError(f"expected a FlatDataset, got {type(ds).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a np.random.Generator, got {type(rng).__name__}")
    if not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    if ds.num_steps == 0:
        raise ValueError("the dataset holds no steps")


def _texts(ds: FlatDataset, idx: np.ndarray, text: str) -> list[str]:
    if text == "instruction":
        return [ds.instructions[i] for i in ds.instruction_id[idx]]
    if text == "goal":
        return [ds.goals[i] for i in ds.goal_id[idx]]
    raise ValueError(f"text must be 'instruction' or 'goal', got {text!r}")


def _any_step(ds: FlatDataset, rng: np.random.Generator, batch: int) -> np.ndarray:
    return rng.integers(0, ds.num_steps, size=batch)  # [B]


def _step_with_next(ds: FlatDataset, rng: np.random.Generator, batch: int) -> np.ndarray:
    """[B] global indices, uniform over steps that have a next step in their episode."""
    return _step_with_successors(ds, rng, batch, 1)


def _step_with_successors(
    ds: FlatDataset, rng: np.random.Generator, batch: int, k: int
) -> np.ndarray:
    """[B] global indices, uniform over steps with at least `k` later steps in their episode."""
    # Episode e's valid steps are numbered first_rank[e] onwards among all valid steps, so a
    # uniform rank maps back to a step with one search over episodes.
    valid = np.maximum(ds.episode_length.astype(np.int64) - k, 0)  # [E]
    first_rank = np.cumsum(valid) - valid  # [E]
    num_valid = int(valid.sum())
    if num_valid == 0:
        if k == 1:
            raise ValueError(
                "every episode has one step; this sampler needs steps with a successor"
            )
        raise ValueError(f"no episode has more than {k} steps; this sampler needs {k} successors")
    rank = rng.integers(0, num_valid, size=batch)  # [B]
    # Episodes without valid steps share a rank start with their successor; `side="right"` skips
    # them.
    episode = np.searchsorted(first_rank, rank, side="right") - 1  # [B]
    return ds.episode_start[episode] + rank - first_rank[episode]  # [B]


def sample_video_clips(
    ds: FlatDataset,
    rng: np.random.Generator,
    batch: int,
    num_frames: int,
    frame_stride: int,
    text: str = "instruction",
) -> dict:
    """First frames, the `num_frames` (S) frames after each, and the text that conditions them.

    The first frame is uniform over all steps; clip frame k (1..S) is step t + k * frame_stride,
    clamped by repeating the last frame available. With text="instruction" the clip is clamped
    at the end of the instruction segment the first frame lies in, so a clip never shows the
    next instruction being carried out, and the model learns to hold still once an instruction
    is done. With text="goal" (the UniPi baseline) it is clamped at the episode end.
    Returns {"first_frame": uint8 [B, ..., H, W, 3], "clip": uint8 [B, S, ..., H, W, 3],
    "text": list[str], "index": int64 [B, S + 1] (global step of every frame)}.
    """
    _check_sampler_args(ds, rng, batch)
    if num_frames < 1 or frame_stride < 1:
        raise ValueError(
            f"num_frames and frame_stride must be >= 1, got {num_frames} and {frame_stride}"
        )
    start = _any_step(ds, rng, batch)  # [B]
    texts = _texts(ds, start, text)
    limit = ds.segment_end[start] if text == "instruction" else ds.episode_end[start]  # [B]
    offsets = frame_stride * np.arange(num_frames + 1)  # [S + 1]
    index = np.minimum(start[:, None] + offsets, limit[:, None])  # [B, S + 1]
    return {
        "first_frame": ds.image[index[:, 0]],  # [B, ..., H, W, 3]
        "clip": ds.image[index[:, 1:]],  # [B, S, ..., H, W, 3]
        "text": texts,
        "index": index,
    }


def sample_vlm(ds: FlatDataset, rng: np.random.Generator, batch: int) -> dict:
    """Examples for the VLM policy (image, goal -> instruction) and value (-> steps to go).

    Returns {"image": uint8 [B, ..., H, W, 3], "goal": list[str], "action_text": list[str] (the
    instruction active at the step), "steps_to_go": int32 [B] (episode steps to go)}.
    """
    _check_sampler_args(ds, rng, batch)
    idx = _any_step(ds, rng, batch)  # [B]
    return {
        "image": ds.image[idx],
        "goal": _texts(ds, idx, "goal"),
        "action_text": _texts(ds, idx, "instruction"),
        "steps_to_go": ds.steps_to_go_episode[idx].astype(np.int32),
    }


def sample_goal_policy(
    ds: FlatDataset, rng: np.random.Generator, batch: int, max_horizon: int
) -> dict:
    """Examples for the goal-conditioned policy: image t, goal image t + h, action at t.

    t is uniform over steps with a successor; h is uniform in [1, min(max_horizon, steps left
    in the episode)], so the goal frame is always a real later frame of the same episode.
    Returns {"image", "goal_image": uint8 [B, ..., H, W, 3], "action": float32 [B, A],
    "horizon": int32 [B], "state": the domain's state arrays at t, "goal_state": at t + h}.
    """
    _check_sampler_args(ds, rng, batch)
    if max_horizon < 1:
        raise ValueError(f"max_horizon must be >= 1, got {max_horizon}")
    idx = _step_with_next(ds, rng, batch)  # [B]
    left = ds.episode_end[idx] - idx  # [B], >= 1
    horizon = 1 + rng.integers(0, np.minimum(left, max_horizon))  # [B]
    return {
        "image": ds.image[idx],
        "goal_image": ds.image[idx + horizon],
        "action": ds.action[idx],
        "horizon": horizon.astype(np.int32),
        "state": _state_at(ds, idx),
        "goal_state": _state_at(ds, idx + horizon),
    }


def sample_inverse(ds: FlatDataset, rng: np.random.Generator, batch: int, spacing: int = 1) -> dict:
    """Examples for an inverse-dynamics model on frames `spacing` control steps apart: image t,
    image t + spacing, and the mean of the actions taken at t .. t + spacing - 1 (the action that,
    repeated `spacing` times, moves as the data did; the action at t when spacing is 1).

    t is uniform over steps with `spacing` later steps in their episode. Plan frames are the video
    model's `frame_stride` steps apart, so an inverse model applied to consecutive plan frames is
    trained with spacing = frame_stride.
    Returns {"image", "next_image": uint8 [B, ..., H, W, 3], "action": float32 [B, A],
    "actions": float32 [B, spacing, A] (each action, in order: an action chunk's target),
    "state": the domain's state arrays at t, "goal_state": at t + spacing, "index": int64 [B]
    (the global step t)}.
    """
    _check_sampler_args(ds, rng, batch)
    if not isinstance(spacing, (int, np.integer)) or spacing < 1:
        raise ValueError(f"spacing must be an int >= 1, got {spacing!r}")
    idx = _step_with_successors(ds, rng, batch, int(spacing))  # [B]
    actions = ds.action[idx[:, None] + np.arange(spacing)]  # [B, spacing, A]
    return {
        "image": ds.image[idx],
        "next_image": ds.image[idx + spacing],
        "action": actions.mean(axis=1).astype(np.float32),
        "actions": actions.astype(np.float32),
        "state": _state_at(ds, idx),
        "goal_state": _state_at(ds, idx + spacing),
        "index": idx,
    }


def sample_language_policy(
    ds: FlatDataset, rng: np.random.Generator, batch: int, text: str = "goal"
) -> dict:
    """Examples for a language-conditioned policy baseline: image, text -> action.

    Returns {"image": uint8 [B, ..., H, W, 3], "text": list[str], "action": float32 [B, A],
    "state": the domain's state arrays}.
    """
    _check_sampler_args(ds, rng, batch)
    idx = _any_step(ds, rng, batch)  # [B]
    return {
        "image": ds.image[idx],
        "text": _texts(ds, idx, text),
        "action": ds.action[idx],
        "state": _state_at(ds, idx),
    }


def _state_at(ds: FlatDataset, idx: np.ndarray) -> dict[str, np.ndarray]:
    """The domain's state arrays (the proprioception a policy may read) at steps `idx`."""
    return {key: values[idx] for key, values in ds.state.items()}
