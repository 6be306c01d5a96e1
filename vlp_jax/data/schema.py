"""What a dataset's steps hold: `Domain`, the split names, the format constants, and the checks
every writer applies to an episode, whichever layout it writes.

Domains. What a step holds beyond what every scene shares is described by a `Domain`: the number
of camera views (0: one image uint8 [H, W, 3] per step; V: uint8 [V, H, W, 3]), the scene's state
arrays (key -> path inside the RLDS step, dtype, per-step shape) and the action size. A scene
declares its own `Domain` in the code that writes its episodes (this library imports no
environment) and passes it to the writers. Readers need no declaration: the marker records the
domain as JSON (`Domain.to_json`) and `Domain.from_json` rebuilds it, so there is no registry of
domains to look a name up in.

Why `TABLETOP` is defined here and not in envs: a marker written before domains existed records
none, and such a dataset holds tabletop episodes; the reader (`directory._read_marker`) must
rebuild that domain while importing nothing from envs, so the library keeps it. It is also the
default `domain` of every writer and of `episode_features`, which the callers written before
domains rely on. Every later scene is the scene's own declaration, never named here.

Splits. "train" (`TRAIN_SPLIT`) is for training; "validation" (`EVAL_SPLIT`) holds the held-out
episodes that evaluation and validation losses use. Write both in one call.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Mapping, Sequence

import numpy as np

TRAIN_SPLIT = "train"
EVAL_SPLIT = "validation"
VERSION = "1.0.0"
MARKER = "COMPLETE.json"
_FORMAT = 1
STORAGES = ("rlds", "flat")  # the marker's "storage"; a marker without one is "rlds"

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


# The tabletop's episodes as every dataset written before domains existed stores them (see the
# module docstring): 8 blocks of (x, y, yaw). The scene's own constants are envs' to keep; this is
# the stored layout, which a reader must rebuild without importing the scene.
TABLETOP = Domain(
    name="tabletop",
    views=0,
    state={
        "effector_translation": (("observation", "effector_translation"), np.float32, (2,)),
        "effector_target": (("observation", "effector_target"), np.float32, (2,)),
        "block_poses": (("observation", "block_poses"), np.float32, (8, 3)),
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


def _check_split_names(splits: Mapping) -> None:
    if not splits or not all(isinstance(s, str) and re.fullmatch(r"\w+", s) for s in splits):
        raise ValueError(f"splits must map split names to episode iterables, got {list(splits)}")


def _check_domain_and_name(domain: Domain, name: str | None) -> str:
    """The dataset's name (the domain's unless given), once `domain` is known to be a Domain."""
    if not isinstance(domain, Domain):
        raise ValueError(f"domain must be a vlp_jax.data.Domain, got {type(domain).__name__}")
    return domain.name if name is None else name
