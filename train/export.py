"""Exports a training workdir as a small inference bundle: EMA params only, optionally in bfloat16.

    python -m train.export --workdir workdirs/small --out bundles/small --dtype bfloat16

The result has the workdir's layout (`<out>/<model>/checkpoints/<step>/`), holding per model the
`ema_params` item, the config and the tokenizer, so `vlp_jax.load(out)` reads it like a workdir.
Optimiser state and raw params are dropped (they are 3x the EMA params); bfloat16 halves the rest.
Loading casts floating params back to float32. Each array's digest is recorded beside it
(`vlp_jax.checkpoint`), so a bundle damaged later is refused when loaded.

The bundle records the planner's value clip it ships with, in clips of progress (one clip: the
video model's S frames x frame stride control steps; `plan.config.PlanConfig.value_clip`), in
the VLM's extras (`vlp_jax.bundle.VALUE_CLIP_KEY`): `--value-clip`, by default the `plan`
section's of the experiment the VLM was trained in (`configs/<name>.py`), else (no clip set,
no experiment recorded) the paper's 50 / (16 x 4) = 0.78125.

The whole bundle is written to a temporary sibling of `out` and swapped in once complete
(`vlp_jax.files.atomic_directory`): a bundle holds the models of one workdir, never a mix of two,
a killed export leaves `out` as it was, and rerunning replaces `out` cleanly. An existing `out`
is replaced only when it is empty or a bundle (every entry a model directory); the command says
which of the replaced bundle's models the new one lacks.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp

import configs as experiments
from plan.config import PAPER_VALUE_CLIP, check_value_clip
from vlp_jax import checkpoint, errors, files
from vlp_jax.bundle import INFERENCE_PARAMS, VALUE_CLIP_KEY
from vlp_jax.registry import MODEL_NAMES


def export(
    workdir: str, out: str, dtype: str = "bfloat16", keep_float32=(), value_clip=None
) -> list[str]:
    """Writes every trained model of `workdir` as the bundle `out` (replacing a bundle there);
    returns the exported model names. The models named in `keep_float32` keep float32 params
    (the `cpu` goal policy: its reader's sub-centimetre readings lose to bfloat16). The VLM
    records `value_clip` (clips; None: the VLM's experiment's, see `experiment_value_clip`).

    Raises FileNotFoundError when `workdir` does not exist or holds no trained model,
    FileExistsError when `out` holds something other than a bundle, ValueError when one of the
    two lies inside the other or the value clip is not a number of clips in range, and
    `LockedError` while another export writes `out`."""
    if value_clip is not None:
        value_clip = check_value_clip(value_clip, "--value-clip")
    cast = jnp.dtype(dtype)
    unknown = sorted(set(keep_float32) - set(MODEL_NAMES))
    if unknown:
        raise ValueError(f"--float32: unknown models {unknown}; known: {', '.join(MODEL_NAMES)}")
    workdir, out = os.path.abspath(workdir), os.path.abspath(out)
    if not os.path.isdir(workdir):
        raise FileNotFoundError(f"no training workdir at {workdir}: train the models first")
    if _inside(out, workdir) or _inside(workdir, out):
        raise ValueError(f"the bundle {out} and the workdir {workdir} must not contain each other")
    trained = [
        name for name in MODEL_NAMES
        if checkpoint.latest_step(checkpoint.checkpoint_dir(os.path.join(workdir, name)))
        is not None
    ]
    if not trained:
        raise FileNotFoundError(f"no trained model under {workdir}")
    with files.atomic_directory(out, what=f"bundle {out}", check=_check_replaceable) as (_, tmp):
        for name in trained:
            restored = checkpoint.restore_params(
                checkpoint.checkpoint_dir(os.path.join(workdir, name)), items=(INFERENCE_PARAMS,)
            )
            to = jnp.dtype("float32") if name in keep_float32 else cast
            params = jax.tree.map(
                lambda x, to=to: x.astype(to) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                restored.state[INFERENCE_PARAMS],
            )
            extras = restored.extras
            if name == "vlm":  # the value the clip bounds is the VLM's
                clip = value_clip
                if clip is None:
                    clip = experiment_value_clip((restored.config.get("data") or {}).get("name"))
                extras = extras | {VALUE_CLIP_KEY: clip}
            manager = checkpoint.make_manager(
                checkpoint.checkpoint_dir(os.path.join(tmp, name)), max_to_keep=1
            )
            checkpoint.save(
                manager,
                restored.step,
                {INFERENCE_PARAMS: params},
                config=restored.config,
                extras=extras,
            )
            checkpoint.wait(manager)
            manager.close()
            _drop_commit_markers(os.path.join(tmp, name))
    return trained


def experiment_value_clip(name) -> float:
    """The value clip (clips) of experiment `name`'s `plan` section; the paper's where it sets
    none or no experiment is named (None). Raises ValueError when `name` is no experiment of
    `configs/` (pass --value-clip) or its clip is out of range."""
    if name is None:
        return PAPER_VALUE_CLIP
    if name not in experiments.names():
        raise ValueError(
            f"the VLM was trained in experiment {name!r}, not one of configs/ "
            f"({', '.join(experiments.names())}): pass --value-clip CLIPS"
        )
    plan = experiments.load(name).get("plan") or {}
    clip = plan.get("value_clip")
    if clip is None:
        return PAPER_VALUE_CLIP
    return check_value_clip(clip, f"configs/{name}.py plan.value_clip")


def _inside(path: str, folder: str) -> bool:
    return os.path.commonpath([path, folder]) == folder


def _check_replaceable(out: str) -> None:
    """Raises FileExistsError unless `out` is absent, empty or a bundle (model directories)."""
    if not os.path.lexists(out):
        return
    if not os.path.isdir(out) or os.path.islink(out):
        raise FileExistsError(f"refusing to replace {out}: it is not a bundle directory")
    others = sorted(
        entry for entry in os.listdir(out)
        if entry not in MODEL_NAMES or not os.path.isdir(os.path.join(out, entry))
    )
    if others:
        raise FileExistsError(
            f"refusing to replace {out}: it is not a bundle (it holds {others[:5]}); choose "
            f"another --out or remove it"
        )


def _models_in(out: str) -> list[str]:
    """The models of the bundle at `out`, in registry order ([] when there is none)."""
    return [name for name in MODEL_NAMES if os.path.isdir(os.path.join(out, name))]


def _drop_commit_markers(directory: str) -> None:
    """Removes Orbax's commit_success.txt files: each records the writer's absolute path, which a
    bundle shipped in a repository must not carry, and a local checkpoint is committed by an
    atomic rename that loading checks instead."""
    for root, _, names in os.walk(directory):
        if "commit_success.txt" in names:
            os.remove(os.path.join(root, "commit_success.txt"))


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16", "float32"))
    parser.add_argument("--float32", nargs="*", default=[], metavar="MODEL",
                        help="models kept in float32 whatever --dtype says")
    parser.add_argument("--value-clip", type=float, default=None, metavar="CLIPS",
                        help="the planner's value clip the bundle records, in clips of progress "
                             "(default: the VLM's experiment's plan.value_clip, else the "
                             f"paper's {PAPER_VALUE_CLIP})")
    args = parser.parse_args(argv)
    before = _models_in(args.out)
    names = export(args.workdir, args.out, args.dtype, tuple(args.float32), args.value_clip)
    print(f"exported {', '.join(names)} to {args.out}")
    dropped = [name for name in before if name not in names]
    if dropped:
        print(f"note: {args.out} no longer holds {', '.join(dropped)} (the bundle it replaced "
              f"did; {args.workdir} has not trained them)", file=sys.stderr)


if __name__ == "__main__":
    errors.run_main(main, prog="python -m train.export")
