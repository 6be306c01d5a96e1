"""The one training loop every learned model of vlp-jax goes through.

A model entry point binds its model to three functions and calls `train_and_evaluate`:

    init_fn(rng) -> params
    loss_fn(params, batch, rng) -> (scalar loss, dict of scalar metrics)
    batch_fn(np_rng, batch_size) -> dict of numpy arrays, leading axis batch_size

The loop owns everything else: AdamW with linear warmup and cosine decay, global-norm clipping,
an EMA of the params, one jitted update with the batch sharded over every device (params
replicated, or FSDP-sharded with `config.fsdp`), logging (tqdm, TensorBoard events,
`metrics.jsonl`), periodic Orbax checkpoints and exact resumption.

Config keys (an `ml_collections.ConfigDict`; model keys may sit beside these):
  num_steps         total optimiser steps; also the length of the LR schedule.
  batch_size        global batch size (all hosts); a multiple of the device count.
  lr                peak learning rate, reached after warmup.
  warmup_steps      steps of linear warmup from 0 to `lr`; cosine decay to 0 follows.
  weight_decay      AdamW decoupled weight decay.
  grad_clip         maximum global gradient norm (clipped before AdamW).
  ema_decay         per-step decay of the params' exponential moving average, in [0, 1).
  log_every         steps between log lines (train metrics are means over those steps).
  eval_every        steps between calls of `eval_fn` (also called after the last step).
  ckpt_every        steps between checkpoints (one is also written after the last step).
  keep_checkpoints  how many of the newest checkpoints to keep.
  seed              seeds params, the per-step rng stream and the data stream.
  fsdp (optional)   shard large params and optimiser moments over devices (default False).
  frozen (optional) names of top-level param subtrees no step changes (no update, no weight
                    decay): a pretrained part, e.g. the "reader" of a read-then-act policy.

Workdir layout: `checkpoints/<step>/` (Orbax), `tensorboard/` (event files), `metrics.jsonl`
(one JSON object per log or eval point), `final_metrics.json` (written atomically) and `.lock`.

One run per workdir: process 0 holds an exclusive lock on `workdir/.lock` while it trains, and a
second run in the same workdir is refused with `vlp_jax.files.LockedError`. Two models train
side by side only in two workdirs.

Resumption is exact: the learner is one pytree (`TrainState`, with its rng) saved whole, and
the batch for step s is drawn from a numpy generator seeded by (seed, s, process), so a run
killed at any point and restarted produces the same params as one that never stopped.
"""

from __future__ import annotations

import contextlib
import contextvars
import glob
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct
from tensorboardX import SummaryWriter
from tqdm import tqdm

from vlp_jax import checkpoint, checks, errors, files, sharding

PyTree = Any
Batch = Mapping[str, Any]

REQUIRED_KEYS = (
    "num_steps", "batch_size", "lr", "warmup_steps", "weight_decay", "grad_clip",
    "ema_decay", "log_every", "eval_every", "ckpt_every", "keep_checkpoints", "seed",
)
# Keys that change only logging and saving cadence; a run may resume with different values.
# Every other key (model, optimiser, schedule length, seed, batch size) must match on resume.
BOOKKEEPING_KEYS = ("log_every", "eval_every", "ckpt_every", "keep_checkpoints")
# A config's own list of dotted keys its run does not depend on, beside the bookkeeping (a
# read-then-act policy's reader run carries the whole policy config; the head's keys may change
# without retraining the reader).
RESUME_IGNORE = "resume_ignore"
LOCK_FILE = ".lock"
FINAL_METRICS = "final_metrics.json"


class TrainState(struct.PyTreeNode):
    """Everything the learner carries between steps, checkpointed as a unit."""

    step: jax.Array  # [] int32: updates applied so far
    params: PyTree
    ema_params: PyTree
    opt_state: optax.OptState
    rng: jax.Array  # [2] uint32: source of the per-step rngs given to loss_fn


def make_optimizer(config: ml_collections.ConfigDict) -> tuple[optax.GradientTransformation,
                                                               optax.Schedule]:
    """AdamW under a warmup + cosine LR schedule, after global-norm clipping; and the schedule."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.lr,
        warmup_steps=config.warmup_steps,
        # The cosine phase needs at least one step, even when warmup covers the whole run.
        decay_steps=max(config.num_steps, config.warmup_steps + 1),
    )
    tx = optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(schedule, weight_decay=config.weight_decay),
    )
    frozen = tuple(config.get("frozen", ()))
    if frozen:
        def labels(params):
            missing = sorted(set(frozen) - set(params))
            if missing:
                raise ValueError(
                    f"config.frozen names {missing}, which the params do not have (top-level "
                    f"subtrees: {sorted(params)})"
                )
            return {k: jax.tree.map(lambda _, k=k: "frozen" if k in frozen else "train", v)
                    for k, v in params.items()}

        tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
    return tx, schedule


def create_train_state(
    params: PyTree, tx: optax.GradientTransformation, rng: jax.Array
) -> TrainState:
    """A fresh learner: step 0, EMA equal to `params`, a new optimiser state."""
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=jax.tree.map(jnp.copy, params),
        opt_state=tx.init(params),
        rng=rng,
    )


def make_train_step(
    loss_fn: Callable[[PyTree, Batch, jax.Array], tuple[jax.Array, dict]],
    tx: optax.GradientTransformation,
    schedule: optax.Schedule,
    ema_decay: float,
) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """The pure update `(state, batch) -> (state, metrics)`; jit and shard it as you like.

    Metrics are the loss_fn's plus `loss`, `grad_norm` (before clipping) and `lr` (of this step).
    """

    def train_step(state: TrainState, batch: Batch) -> tuple[TrainState, dict]:
        rng, step_rng = jax.random.split(state.rng)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, batch, step_rng
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema_params = optax.incremental_update(params, state.ema_params, 1.0 - ema_decay)
        metrics = {
            **metrics,
            "loss": loss,
            # Spelled out: optax renamed its tree-norm helper across the versions we support.
            "grad_norm": jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads))),
            "lr": schedule(state.step),
        }
        new_state = state.replace(
            step=state.step + 1, params=params, ema_params=ema_params, opt_state=opt_state,
            rng=rng,
        )
        return new_state, metrics

    return train_step


def check_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first loop key (see the module doc) that is missing or whose
    value no training should run with: a count below 1, a learning rate or clip norm that is
    not a finite number > 0 (a negative rate climbs the loss), a negative warmup or weight decay,
    an EMA decay outside [0, 1), a seed outside 32 bits. Called before anything else runs."""
    missing = [k for k in REQUIRED_KEYS if k not in config]
    if missing:
        raise ValueError(f"training config lacks required keys {missing}")
    for key in ("num_steps", "batch_size", "log_every", "eval_every", "ckpt_every",
                "keep_checkpoints"):
        if not _is_int(config[key]) or config[key] < 1:
            raise ValueError(f"config.{key} must be a positive int, got {config[key]!r}")
    if not _is_int(config.warmup_steps) or config.warmup_steps < 0:
        raise ValueError(f"config.warmup_steps must be an int >= 0, got {config.warmup_steps!r}")
    for key, low in (("lr", "> 0"), ("grad_clip", "> 0"), ("weight_decay", ">= 0")):
        value = config[key]
        ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
              and math.isfinite(value) and (value > 0 if low == "> 0" else value >= 0))
        if not ok:
            raise ValueError(f"config.{key} must be a finite number {low}, got {value!r}")
    frozen = config.get("frozen", ())
    if isinstance(frozen, str) or not all(isinstance(k, str) for k in frozen):
        raise ValueError(f"config.frozen must be a list of param names, got {frozen!r}")
    if not 0.0 <= config.ema_decay < 1.0:
        raise ValueError(f"config.ema_decay must be in [0, 1), got {config.ema_decay}")
    checks.check_seed(config.seed, "config.seed")
    if config.batch_size % jax.process_count():
        raise ValueError(
            f"batch_size {config.batch_size} is not divisible by the "
            f"{jax.process_count()} processes"
        )


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _state_items(state: TrainState) -> dict[str, PyTree]:
    """The checkpoint items of a state; the bare step and rng arrays travel as one item."""
    return {
        "params": state.params,
        "ema_params": state.ema_params,
        "opt_state": state.opt_state,
        "progress": {"step": state.step, "rng": state.rng},
    }


def _state_from_items(items: Mapping[str, PyTree]) -> TrainState:
    return TrainState(
        step=items["progress"]["step"],
        params=items["params"],
        ema_params=items["ema_params"],
        opt_state=items["opt_state"],
        rng=items["progress"]["rng"],
    )


class _MetricsLog:
    """Writes metrics as JSON lines and TensorBoard scalars, on process 0 only."""

    def __init__(self, workdir: str, start_step: int):
        self.enabled = jax.process_index() == 0
        if not self.enabled:
            return
        self.path = os.path.join(workdir, "metrics.jsonl")
        # Records past the resumed step came from a run that died; they are recomputed. From
        # step 0 that is every record, and the dead run's event files go too.
        if os.path.exists(self.path):
            kept = [r for r in files.load_jsonl(self.path) if r.get("step", 0) <= start_step]
            with files.open_atomic(self.path) as f:
                f.writelines(json.dumps(r) + "\n" for r in kept)
        if not start_step:
            for events in glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*")):
                os.remove(events)
        self.writer = SummaryWriter(
            os.path.join(workdir, "tensorboard"), purge_step=start_step or None
        )

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")
        for name, value in metrics.items():
            self.writer.add_scalar(name, value, step)
        self.writer.flush()

    def close(self) -> None:
        if self.enabled:
            self.writer.close()


def _raise_if_nonfinite(window: list[dict], last_step: int, manager) -> None:
    """Fail on the first non-finite loss among the steps in `window` (ending at `last_step`)."""
    losses = np.asarray(jax.device_get([m["loss"] for m in window]), np.float64)  # [len(window)]
    bad = np.flatnonzero(~np.isfinite(losses))
    if bad.size:
        step = last_step - len(window) + 1 + int(bad[0])
        checkpoint.wait(manager)  # the last good checkpoint is complete before we report it
        raise FloatingPointError(
            f"loss is {losses[bad[0]]} at step {step}; training stopped without saving, so the "
            f"latest checkpoint in {manager.directory} (step {manager.latest_step()}) is intact"
        )


def _mean_metrics(window: list[dict]) -> dict[str, float]:
    host = jax.device_get(window)
    return {k: float(np.mean([m[k] for m in host])) for k in host[0]}


def _restore_latest_good(
    ckpt_dir: str, target: TrainState, config_dict: dict
) -> tuple[int, TrainState] | None:
    """(step, state) of the newest checkpoint that reads back whole; None when there is none.

    A newest checkpoint that cannot be read (disk full, a file damaged after its save) is moved
    out of the way with `checkpoint.set_aside`, one line on stderr says so, and the one before it
    is tried. A checkpoint of another config still raises `ConfigMismatchError`. With several
    processes nothing is moved (they would race), so the error is raised instead.
    """
    while (step := checkpoint.latest_step(ckpt_dir)) is not None:
        try:
            saved = checkpoint.restore_params(ckpt_dir, step=step, items=())
            ignore = BOOKKEEPING_KEYS + (RESUME_IGNORE,) + tuple(
                config_dict.get(RESUME_IGNORE, ()))
            checkpoint.check_config_matches(
                saved.config, config_dict, ignore=ignore, where=ckpt_dir
            )
            restored = checkpoint.restore(ckpt_dir, _state_items(target), step=step)
            state = _state_from_items(restored.state)
            if int(state.step) != step:
                raise checkpoint.CorruptCheckpointError(
                    f"checkpoint at {ckpt_dir}/{step} is incomplete or corrupt: "
                    f"it holds step {int(state.step)}"
                )
            return step, state
        except checkpoint.CorruptCheckpointError as error:
            if jax.process_count() > 1:
                raise
            aside = checkpoint.set_aside(ckpt_dir, step)
            print(f"{errors.one_line(error)}; moved it to {aside} and trying the previous one",
                  file=sys.stderr)
    return None


# Set by `retrain_damaged()`: a run whose every checkpoint was set aside trains again from 0.
_RETRAIN_DAMAGED = contextvars.ContextVar("retrain_damaged", default=False)
DAMAGED_RUN = "damaged-run"  # where a retrained-over run's files go, inside its workdir


@contextlib.contextmanager
def retrain_damaged():
    """Within the block, `train_and_evaluate` retrains a workdir whose every checkpoint is
    unreadable (`python -m train --retrain`) instead of refusing; the damaged run's files are
    moved to `<workdir>/damaged-run/` first, not deleted."""
    token = _RETRAIN_DAMAGED.set(True)
    try:
        yield
    finally:
        _RETRAIN_DAMAGED.reset(token)


def _refuse_or_set_aside_a_damaged_run(workdir: str, ckpt_dir: str) -> None:
    """With no readable checkpoint left but some set aside (this run or an earlier one found
    them unreadable), training from step 0 would replace that run's metrics and events: refuse
    with CorruptCheckpointError, or under `retrain_damaged()` move them into DAMAGED_RUN."""
    aside = ckpt_dir + checkpoint.SET_ASIDE_SUFFIX
    if not (os.path.isdir(aside) and os.listdir(aside)):
        return
    if not _RETRAIN_DAMAGED.get():
        raise checkpoint.CorruptCheckpointError(
            f"no checkpoint of the run in {workdir} reads back; they are kept in {aside} with the "
            f"run's metrics and events; pass --retrain to train it again from step 0 (the old "
            f"files go to {os.path.join(workdir, DAMAGED_RUN)})"
        )
    target, suffix = os.path.join(workdir, DAMAGED_RUN), 1
    while os.path.exists(target):
        target, suffix = os.path.join(workdir, f"{DAMAGED_RUN}.{suffix}"), suffix + 1
    os.makedirs(target)
    for name in (os.path.basename(aside), "metrics.jsonl", FINAL_METRICS, "tensorboard"):
        if os.path.exists(os.path.join(workdir, name)):
            os.rename(os.path.join(workdir, name), os.path.join(target, name))
    print(f"retraining {workdir} from step 0; the damaged run's files are in {target}",
          file=sys.stderr)


def _read_final(workdir: str, num_steps: int) -> dict | None:
    """The final metrics a finished run wrote, or None when absent, unreadable or not final."""
    try:
        with open(os.path.join(workdir, FINAL_METRICS)) as f:
            final = json.load(f)
    except (OSError, json.JSONDecodeError):
        return None
    return final if isinstance(final, dict) and final.get("step") == num_steps else None


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike,
    *,
    init_fn: Callable[[jax.Array], PyTree],
    loss_fn: Callable[[PyTree, Batch, jax.Array], tuple[jax.Array, dict]],
    batch_fn: Callable[[np.random.Generator, int], Mapping[str, np.ndarray]],
    eval_fn: Callable[[PyTree, PyTree, int], Mapping[str, float]] | None = None,
    extras: Mapping | None = None,
) -> dict[str, float]:
    """Train (or resume training) in `workdir` up to `config.num_steps`; see the module doc.

    `eval_fn(params, ema_params, step)` returns held-out metrics; `extras` (JSON) is stored in
    every checkpoint beside the config. Raises `LockedError` when another run holds `workdir`,
    `ConfigMismatchError` when `workdir` holds a checkpoint of a run with different
    non-bookkeeping config, and `FloatingPointError` on a non-finite loss (nothing is saved from
    that point on). An unreadable newest checkpoint is set aside and the previous one resumed
    (see `_restore_latest_good`); when none is left, `CorruptCheckpointError` keeps the run's
    files as they are, unless called within `retrain_damaged()`. Returns the final train
    metrics (`train/...`, means over the last log window), eval metrics (`eval/...`), `step`,
    `samples_per_s` (training only: compile, eval and checkpoint time excluded; absent when no
    step ran), `compile_s` and `wall_s`; the same dict is written to
    `workdir/final_metrics.json`. Rerunning a finished run (in one process) returns that file's
    dict as it is, and writes and logs nothing.
    """
    check_config(config)
    workdir = os.path.abspath(workdir)
    os.makedirs(workdir, exist_ok=True)
    held = (
        files.lock(os.path.join(workdir, LOCK_FILE), what=f"training workdir {workdir}")
        if jax.process_index() == 0
        else contextlib.nullcontext()
    )
    with held:
        return _train_and_evaluate(
            config, workdir, init_fn=init_fn, loss_fn=loss_fn, batch_fn=batch_fn,
            eval_fn=eval_fn, extras=extras,
        )


def _train_and_evaluate(config, workdir, *, init_fn, loss_fn, batch_fn, eval_fn, extras):
    """`train_and_evaluate` once the workdir is held."""
    wall_start = time.perf_counter()
    ckpt_dir = checkpoint.checkpoint_dir(workdir)
    config_dict = config.to_dict()
    num_steps = config.num_steps

    mesh = sharding.make_mesh()
    host_batch_size = config.batch_size // jax.process_count()

    def get_batch(step: int) -> dict[str, jax.Array]:
        np_rng = np.random.default_rng((config.seed, step, jax.process_index()))
        batch = batch_fn(np_rng, host_batch_size)
        if not isinstance(batch, Mapping):
            raise TypeError(f"batch_fn must return a dict of arrays, got {type(batch).__name__}")
        return sharding.shard_batch(batch, mesh)

    tx, schedule = make_optimizer(config)
    init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
    create = lambda init_rng, train_rng: create_train_state(init_fn(init_rng), tx, train_rng)
    abstract_state = jax.eval_shape(create, init_rng, train_rng)
    state_shardings = sharding.param_shardings(
        abstract_state, mesh, fsdp=bool(config.get("fsdp", False))
    )

    target = jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
        abstract_state, state_shardings,
    )
    resumed = _restore_latest_good(ckpt_dir, target, config_dict)
    if resumed is None:
        _refuse_or_set_aside_a_damaged_run(workdir, ckpt_dir)
        start_step = 0
        state = jax.jit(create, out_shardings=state_shardings)(init_rng, train_rng)
    else:
        start_step, state = resumed
        # Every process must take the same branch; only a single one is sure to see the file.
        if start_step == num_steps and jax.process_count() == 1:
            final = _read_final(workdir, num_steps)
            if final is not None:
                return final

    manager = checkpoint.make_manager(ckpt_dir, max_to_keep=config.keep_checkpoints)
    log = _MetricsLog(workdir, start_step)
    bar = tqdm(total=num_steps, initial=start_step, desc="train",
               disable=jax.process_index() != 0)
    train_metrics: dict[str, float] = {}
    eval_metrics: dict[str, float] = {}
    # A finished run that lost its final metrics is evaluated again to rebuild them.
    last_eval, last_save = None, start_step
    compile_s = train_s = 0.0

    def evaluate(state: TrainState, step: int) -> dict[str, float]:
        metrics = {f"eval/{k}": float(v)
                   for k, v in eval_fn(state.params, state.ema_params, step).items()}
        log.write(step, metrics)
        return metrics

    def save(state: TrainState, step: int) -> None:
        checkpoint.save(manager, step, _state_items(state), config=config_dict, extras=extras)

    try:
        if start_step < num_steps:
            batch = get_batch(start_step)
            compile_start = time.perf_counter()
            train_step = jax.jit(
                make_train_step(loss_fn, tx, schedule, config.ema_decay),
                in_shardings=(state_shardings, sharding.batch_sharding(mesh)),
                out_shardings=(state_shardings, sharding.replicated(mesh)),
                donate_argnums=0,
            ).lower(state, batch).compile()
            compile_s = time.perf_counter() - compile_start

        window: list[dict] = []  # device metrics of the steps since the last log line
        window_start, window_paused = time.perf_counter(), 0.0
        for step in range(start_step, num_steps):
            if step > start_step:
                batch = get_batch(step)
            state, metrics = train_step(state, batch)
            window.append(metrics)
            done = step + 1
            bar.update(1)

            if done % config.log_every == 0 or done == num_steps:
                _raise_if_nonfinite(window, done, manager)
                train_metrics = {f"train/{k}": v for k, v in _mean_metrics(window).items()}
                seconds = time.perf_counter() - window_start - window_paused
                train_s += seconds
                train_metrics["train/samples_per_s"] = len(window) * config.batch_size / seconds
                log.write(done, train_metrics)
                bar.set_postfix(loss=f"{train_metrics['train/loss']:.4g}")
                window, window_start, window_paused = [], time.perf_counter(), 0.0

            want_eval = eval_fn is not None and (done % config.eval_every == 0 or done == num_steps)
            want_save = done % config.ckpt_every == 0 or done == num_steps
            if want_eval or want_save:
                if window:
                    _raise_if_nonfinite(window, done, manager)
                pause_start = time.perf_counter()
                if want_eval:
                    eval_metrics, last_eval = evaluate(state, done), done
                if want_save:
                    save(state, done)
                    last_save = done
                window_paused += time.perf_counter() - pause_start

        if eval_fn is not None and last_eval != num_steps:
            eval_metrics = evaluate(state, num_steps)
        if last_save != num_steps:
            save(state, num_steps)
    finally:
        bar.close()
        try:
            checkpoint.wait(manager)
        finally:
            manager.close()
            log.close()

    final = {"step": num_steps, **train_metrics, **eval_metrics, "compile_s": compile_s}
    if train_s:
        final["samples_per_s"] = (num_steps - start_step) * config.batch_size / train_s
    final["wall_s"] = time.perf_counter() - wall_start
    if jax.process_index() == 0:
        files.save_json(os.path.join(workdir, FINAL_METRICS), final, indent=2)
    return final
