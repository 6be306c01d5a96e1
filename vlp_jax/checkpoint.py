"""Orbax checkpoints of a learner: named pytrees plus a JSON config and JSON extras.

A checkpoint directory holds one sub-directory per saved step. Each step holds one Orbax item
per named pytree of the learner (for the shared trainer: `params`, `ema_params`, `opt_state`
and `progress`, the step counter with the rng) and two JSON items: `config` (the run's config
as a plain dict) and `extras` (anything else a loader needs, e.g. a tokenizer's vocabulary).
Because pytrees are separate items, inference restores `params`/`ema_params` alone without
knowing the optimiser.

Every array is digested when saved: the extras record a sha256 per array (`DIGESTS_KEY`: item
-> array path -> hex digest of its dtype, shape and bytes), and a restore recomputes the digests
of what it read and raises `CorruptCheckpointError` naming the item and array that differ, so
bytes damaged after the save (Orbax stores arrays without a checksum) are an error, not a model
that computes garbage. The two JSON items are digested too (`JSON_DIGESTS_KEY`: "config" and
"extras" -> sha256 of their canonical JSON, the extras' without the digests), since a changed
digit of a config or a letter of a tokenizer's vocabulary still parses and would load as another
model. A checkpoint written before digests existed has none and reads as before (the shipped
bundles have the arrays' but not the JSON items'). Callers never see the keys: `Restored.extras`
holds only what they saved.

Saves are asynchronous; call `wait(manager)` before reading what was written. A save that fails
(a full disk) is one `SaveError` naming the directory, raised by `wait` or the next `save`; the
pages of tracebacks Orbax's background threads log for it are dropped, since the error they
report is the one raised.

Arrays are written replica by replica: a replicated array goes to disk from one of its copies,
not split into one slice per device. Orbax's replica-parallel default (on CPU) slices every
array per device with a jitted op per shape, a compilation per distinct leaf shape and a dispatch
per slice, which dominates a first save under several devices. It is already off by default on
GPU.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import numbers
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from vlp_jax import files

PyTree = Any

CONFIG_ITEM = "config"
EXTRAS_ITEM = "extras"
_JSON_ITEMS = (CONFIG_ITEM, EXTRAS_ITEM)
DIGESTS_KEY = "array_digests"  # of the extras: item name -> array path -> sha256 hex
JSON_DIGESTS_KEY = "json_digests"  # of the extras: "config" / "extras" -> sha256 hex
INFERENCE_ITEMS = ("params", "ema_params")
CHECKPOINT_SUBDIR = "checkpoints"
SET_ASIDE_SUFFIX = "-set-aside"
_REASON_CHARS = 300  # of a low-level error, in a CorruptCheckpointError's message


class CheckpointNotFoundError(FileNotFoundError):
    """There is no checkpoint directory, or it holds no finished checkpoint."""


class CorruptCheckpointError(RuntimeError):
    """A checkpoint exists but cannot be read back."""


class SaveError(OSError):
    """A checkpoint could not be written (a full disk, a file-size limit, a vanished folder)."""


class ConfigMismatchError(ValueError):
    """A saved config differs from the current one in keys that must agree."""


class Restored(NamedTuple):
    step: int
    state: dict[str, PyTree]  # item name -> pytree
    config: dict
    extras: dict


def checkpoint_dir(workdir: str | os.PathLike) -> str:
    """Where a training run in `workdir` keeps its checkpoints."""
    return os.path.join(os.path.abspath(workdir), CHECKPOINT_SUBDIR)


def _as_json(value: Mapping, what: str) -> dict:
    """`value` as JSON would give it back (tuples become lists), or a clear TypeError."""
    try:
        return json.loads(json.dumps(dict(value)))
    except TypeError as e:
        raise TypeError(f"checkpoint {what} must be JSON-serialisable: {e}") from e


def tree_digests(tree: PyTree) -> dict[str, str] | None:
    """Array path (`jax.tree_util.keystr`) -> `files.array_digest` of every leaf of `tree`; None
    when an array is not whole on this process (a multi-host shard), which goes undigested."""
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    if not all(getattr(leaf, "is_fully_addressable", True) for _, leaf in leaves):
        return None
    return {
        jax.tree_util.keystr(path): files.array_digest(np.asarray(jax.device_get(leaf)))
        for path, leaf in leaves
    }


def _verify_digests(where: str, name: str, tree: PyTree, recorded: Mapping | None) -> None:
    """Raises CorruptCheckpointError when an array of item `name` differs from its digest."""
    if not recorded:
        return
    actual = tree_digests(tree)
    if actual is None:
        return
    bad = [k for k in sorted(recorded.keys() | actual.keys())
           if recorded.get(k) != actual.get(k)]
    if bad:
        raise CorruptCheckpointError(
            f"checkpoint at {where} is corrupt: {len(bad)} array(s) of {os.path.join(where, name)} "
            f"differ from the sha256 recorded when it was saved (first: {name}{bad[0]}); the "
            f"files were damaged after the save"
        )


def _json_digest(value: Mapping) -> str:
    """sha256 hex of `value`'s canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _verify_json(where: str, name: str, value: Mapping, recorded: str | None) -> None:
    """Raises CorruptCheckpointError when JSON item `name` differs from its recorded digest."""
    if recorded is not None and recorded != _json_digest(value):
        raise CorruptCheckpointError(
            f"checkpoint at {where} is corrupt: its {name} ({os.path.join(where, name)}) differs "
            f"from the sha256 recorded when it was saved; the files were damaged after the save"
        )


def _save_type_handlers() -> ocp.type_handlers.TypeHandlerRegistry:
    """Orbax's default type handlers, but jax.Arrays without replica-parallel slicing.

    Everything else about the array handler (its array metadata store, the on-disk format) is
    the default's, so checkpoints read back exactly as before.
    """
    default = ocp.type_handlers.get_type_handler(jax.Array)
    arrays = ocp.type_handlers.ArrayHandler(
        use_replica_parallel=False,
        array_metadata_store=getattr(default, "_array_metadata_store", None),
    )
    return ocp.type_handlers.create_type_handler_registry(
        *(
            (ty, arrays if ty is jax.Array else ocp.type_handlers.get_type_handler(ty))
            for ty in ocp.type_handlers.supported_types()
        )
    )


class _BackgroundSaveErrorFilter(logging.Filter):
    """Drops the error logs (each with its traceback) of Orbax's background save threads: the
    failure they report is raised again by `wait` or the next `save`, as one SaveError."""

    _MESSAGES = ("raised an exception", "in background save thread", "Save Finalize thread")

    def filter(self, record: logging.LogRecord) -> bool:
        return not (
            record.levelno >= logging.ERROR
            and "orbax" in record.pathname
            and any(m in record.getMessage() for m in self._MESSAGES)
        )


_BACKGROUND_SAVE_ERRORS = _BackgroundSaveErrorFilter()


def _save_error(manager: ocp.CheckpointManager, error: Exception) -> SaveError:
    reason = (str(error).strip().splitlines() or [""])[0][:_REASON_CHARS]
    return SaveError(
        f"saving a checkpoint in {manager.directory} failed (is the disk full?): "
        f"{type(error).__name__}: {reason}"
    )


def wait(manager: ocp.CheckpointManager) -> None:
    """Blocks until the manager's saves are on disk; a failed one raises SaveError."""
    try:
        manager.wait_until_finished()
    except Exception as e:  # Orbax/tensorstore raise many types for a failed write.
        raise _save_error(manager, e) from e


def make_manager(
    directory: str | os.PathLike, *, max_to_keep: int | None = None
) -> ocp.CheckpointManager:
    """A writing manager for `directory` (created if absent) that keeps the last `max_to_keep`.

    Leftovers of saves that were interrupted (a killed process) are removed on creation.
    """
    logging.getLogger("absl").addFilter(_BACKGROUND_SAVE_ERRORS)  # once: a filter set is a set
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=True
    )
    # Pytree items (any name) are written by one handler with the type handlers above; the
    # format is StandardCheckpointHandler's (it wraps this handler), so `_reader` reads them.
    registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
    registry.add(
        None,
        ocp.args.PyTreeSave,
        ocp.PyTreeCheckpointHandler(
            save_concurrent_gb=96, restore_concurrent_gb=96,  # StandardCheckpointHandler's
            type_handler_registry=_save_type_handlers(),
        ),
    )
    return ocp.CheckpointManager(
        os.path.abspath(directory), options=options, handler_registry=registry
    )


def save(
    manager: ocp.CheckpointManager,
    step: int,
    state: Mapping[str, PyTree],
    *,
    config: Mapping,
    extras: Mapping | None = None,
) -> None:
    """Start an asynchronous save of `state` (item name -> pytree), `config` and `extras` at `step`.

    Each item must be a container pytree (a dict, tuple, ...), not a bare array.
    The config and extras must be JSON-serialisable dicts. The step becomes visible to readers
    only once fully written, so a crash mid-save leaves the previous checkpoints intact.
    """
    reserved = set(state) & set(_JSON_ITEMS)
    if reserved:
        raise ValueError(f"state item names {sorted(reserved)} are reserved for JSON items")
    for name, tree in state.items():
        if tree is None or isinstance(tree, (jax.Array, np.ndarray, numbers.Number)):
            raise ValueError(
                f"state item {name!r} must be a container pytree (a dict, tuple, ...), "
                f"got {type(tree).__name__}"
            )
    extras = _as_json(extras or {}, "extras")
    config = _as_json(config, "config")
    reserved = sorted({DIGESTS_KEY, JSON_DIGESTS_KEY} & set(extras))
    if reserved:
        raise ValueError(f"extras keys {reserved} are reserved for the digests")
    json_digests = {CONFIG_ITEM: _json_digest(config), EXTRAS_ITEM: _json_digest(extras)}
    digests = {name: tree_digests(tree) for name, tree in state.items()}
    extras[DIGESTS_KEY] = {name: d for name, d in digests.items() if d is not None}
    extras[JSON_DIGESTS_KEY] = json_digests
    args = {name: ocp.args.PyTreeSave(tree) for name, tree in state.items()}
    args[CONFIG_ITEM] = ocp.args.JsonSave(config)
    args[EXTRAS_ITEM] = ocp.args.JsonSave(extras)
    try:
        manager.save(int(step), args=ocp.args.Composite(**args), force=True)
    except Exception as e:  # the previous save's failure surfaces here
        raise _save_error(manager, e) from e


def _reader(directory: str | os.PathLike, items: Iterable[str]) -> ocp.CheckpointManager:
    path = os.path.abspath(directory)
    if not os.path.isdir(path):
        raise CheckpointNotFoundError(f"checkpoint directory {path} does not exist")
    handlers = {name: ocp.StandardCheckpointHandler() for name in items}
    handlers.update({name: ocp.JsonCheckpointHandler() for name in _JSON_ITEMS})
    options = ocp.CheckpointManagerOptions(create=False)
    return ocp.CheckpointManager(path, options=options, item_handlers=handlers)


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest finished step in `directory`, or None when it is absent or holds none."""
    if not os.path.isdir(directory):
        return None
    with _reader(directory, ()) as manager:
        return manager.latest_step()


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Every finished step in `directory`, oldest first ([] when it is absent or holds none)."""
    if not os.path.isdir(directory):
        return []
    with _reader(directory, ()) as manager:
        return sorted(int(s) for s in manager.all_steps())


def set_aside(directory: str | os.PathLike, step: int) -> str:
    """Moves step `step` out of `directory` (into `<directory>-set-aside/`); returns where to.

    The step stays on disk for a person to look at, but no reader or writer of `directory` sees
    it any more, so `latest_step` falls back to the step before it.
    """
    path = os.path.abspath(directory)
    aside = path + SET_ASIDE_SUFFIX
    os.makedirs(aside, exist_ok=True)
    target = os.path.join(aside, str(step))
    suffix = 1
    while os.path.exists(target):
        target = os.path.join(aside, f"{step}.{suffix}")
        suffix += 1
    os.rename(os.path.join(path, str(step)), target)
    return target


def _local_target(manager: ocp.CheckpointManager, step: int, name: str) -> PyTree:
    """Item `name` as saved, shapes and dtypes only, placed whole on this process's first device.

    Restoring without a target would reuse the saving run's device layout, which fails on
    any other topology (a checkpoint trained on 8 devices, loaded on 1).
    """
    metadata = manager.item_metadata(step)[name]
    if metadata is None:
        raise KeyError(f"item {name!r} is missing")
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device),
        getattr(metadata, "tree", metadata),
    )


class _UnrequestedItemFilter(logging.Filter):
    """Drops Orbax's warning for each saved item a reader did not ask to restore.

    Inference restores params without the optimiser state on purpose, and Orbax says so twice
    per item and model (a dozen lines per `vlp_jax.load`) in words that read like a failure.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return "was found in the checkpoint, but could not be restored" not in record.getMessage()


@contextlib.contextmanager
def _quiet_unrequested_items():
    absl_logger, quiet = logging.getLogger("absl"), _UnrequestedItemFilter()
    absl_logger.addFilter(quiet)
    try:
        yield
    finally:
        absl_logger.removeFilter(quiet)


def _restore(
    directory: str | os.PathLike, targets: Mapping[str, Any], step: int | None
) -> Restored:
    """Restore the items named in `targets` (name -> abstract pytree or None) plus the JSON ones."""
    path = os.path.abspath(directory)
    with _reader(path, targets) as manager, _quiet_unrequested_items():
        steps = manager.all_steps()
        if not steps:
            raise CheckpointNotFoundError(f"no finished checkpoint in {path}")
        if step is None:
            step = max(steps)
        elif step not in steps:
            raise CheckpointNotFoundError(
                f"no checkpoint for step {step} in {path} (have {sorted(steps)})"
            )
        try:
            targets = {
                name: _local_target(manager, step, name) if target is None else target
                for name, target in targets.items()
            }
            args = {
                name: ocp.args.StandardRestore(target) for name, target in targets.items()
            }
            args.update({name: ocp.args.JsonRestore() for name in _JSON_ITEMS})
            out = manager.restore(step, args=ocp.args.Composite(**args))
            restored = {name: out[name] for name in (*targets, *_JSON_ITEMS)}
        except Exception as e:  # Orbax/tensorstore raise many types for unreadable files.
            # Tensorstore's messages run to hundreds of lines; the cause keeps them all.
            reason = (str(e).strip().splitlines() or [""])[0][:_REASON_CHARS]
            raise CorruptCheckpointError(
                f"checkpoint at {os.path.join(path, str(step))} is incomplete or corrupt "
                f"(or does not match the expected structure): {type(e).__name__}: {reason}"
            ) from e
    missing = [name for name, tree in restored.items() if tree is None]
    if missing:
        raise CorruptCheckpointError(
            f"checkpoint at {os.path.join(path, str(step))} is incomplete or corrupt: "
            f"items {missing} are missing"
        )
    extras = dict(restored[EXTRAS_ITEM])
    digests = extras.pop(DIGESTS_KEY, None) or {}
    json_digests = extras.pop(JSON_DIGESTS_KEY, None) or {}
    where = os.path.join(path, str(step))
    _verify_json(where, CONFIG_ITEM, restored[CONFIG_ITEM], json_digests.get(CONFIG_ITEM))
    _verify_json(where, EXTRAS_ITEM, extras, json_digests.get(EXTRAS_ITEM))
    state = {name: restored[name] for name in targets}
    for name, tree in state.items():
        _verify_digests(where, name, tree, digests.get(name))
    return Restored(int(step), state, restored[CONFIG_ITEM], extras)


def restore(
    directory: str | os.PathLike, target: Mapping[str, PyTree], *, step: int | None = None
) -> Restored:
    """Restore the latest (or given) step exactly, shaped and sharded like `target`.

    `target` maps item names to pytrees of arrays or `jax.ShapeDtypeStruct`s (with shardings);
    the restored pytrees have the same structure, dtypes and shardings. Use this to resume.
    """
    abstract = {
        name: jax.tree.map(ocp.utils.to_shape_dtype_struct, tree) for name, tree in target.items()
    }
    return _restore(directory, abstract, step)


def restore_params(
    directory: str | os.PathLike,
    *,
    step: int | None = None,
    items: Sequence[str] = INFERENCE_ITEMS,
) -> Restored:
    """Restore `items` (default params and ema_params) of the latest (or given) step for inference.

    Needs neither the optimiser nor the model: pytrees come back as saved (nested dicts of
    arrays on the default device), alongside the saved config and extras. `items=()` reads
    only the config and extras.
    """
    return _restore(directory, {name: None for name in items}, step)


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def config_diff(saved: Mapping, current: Mapping, *, ignore: Iterable[str] = ()) -> list[str]:
    """Dotted names of the leaf keys whose values differ (or exist in only one), sorted.

    Both configs are compared as JSON would store them (tuples equal lists). A key in `ignore`
    (dotted, e.g. "log_every" or "model.dropout") and everything under it is skipped.
    """
    ignore = tuple(ignore)
    a = _flatten(_as_json(saved, "config"))
    b = _flatten(_as_json(current, "config"))
    skipped = lambda k: any(k == i or k.startswith(i + ".") for i in ignore)
    absent = object()
    return sorted(
        k for k in a.keys() | b.keys() if not skipped(k) and a.get(k, absent) != b.get(k, absent)
    )


def check_config_matches(
    saved: Mapping, current: Mapping, *, ignore: Iterable[str] = (), where: str = ""
) -> None:
    """Raise `ConfigMismatchError` naming every differing key (see `config_diff`)."""
    keys = config_diff(saved, current, ignore=ignore)
    if keys:
        a, b = _flatten(_as_json(saved, "config")), _flatten(_as_json(current, "config"))
        details = ", ".join(f"{k}: saved {a.get(k, '<absent>')!r} != {b.get(k, '<absent>')!r}"
                            for k in keys)
        location = f" at {where}" if where else ""
        raise ConfigMismatchError(
            f"config differs from the checkpoint{location} in {keys} ({details})"
        )
