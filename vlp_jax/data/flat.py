"""The "flat" layout and `FlatDataset`: every step of a split in contiguous arrays.

    <path>/COMPLETE.json             the marker (`directory`), with "storage": "flat"
    <path>/flat-<split>.npz          the `FlatDataset` arrays of each split (uncompressed), the
                                     domain's state arrays under "state.<key>"; the marker's
                                     "digests" hold each array's sha256 (`files.array_digest`),
                                     which `load_flat` checks where they are recorded

`write_flat` writes it and `load_flat` reads either layout into a `FlatDataset`. The flat layout
needs neither tensorflow-datasets nor array_record, so a bare accelerator machine generates its
training set, stores it and trains on it with only NumPy; RLDS tooling cannot read it, so it is a
training cache, not an export. A flat dataset whose marker records no domain predates the
"state.<key>" names; `load_flat` refuses it with the command that regenerates it.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from vlp_jax import files
from vlp_jax.data.directory import _atomic_directory, _read_marker, _write_marker
from vlp_jax.data.rlds import open_dataset
from vlp_jax.data.schema import (
    MARKER,
    TABLETOP,
    TRAIN_SPLIT,
    Domain,
    _check_domain_and_name,
    _check_episode,
    _check_split_names,
    _step_arrays,
)

_FLAT_STATE = "state."  # prefix of the state arrays' names in a flat .npz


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
