"""Exports a training workdir as a small inference bundle: EMA params only, optionally in bfloat16.

    python -m train.export --workdir workdirs/small --out bundles/small --dtype bfloat16

The result has the workdir's layout (`<out>/<model>/checkpoints/<step>/`), holding per model the
`ema_params` item, the config and the tokenizer, so `vlp_jax.load(out)` reads it like a workdir.
Optimiser state and raw params are dropped (they are 3x the EMA params); bfloat16 halves the rest.
Loading casts floating params back to float32.
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp

from vlp_jax import checkpoint
from vlp_jax.bundle import INFERENCE_PARAMS
from vlp_jax.registry import MODEL_NAMES


def export(workdir: str, out: str, dtype: str = "bfloat16") -> list[str]:
    """Writes every trained model of `workdir` into `out`; returns the exported model names."""
    cast = jnp.dtype(dtype)
    exported = []
    for name in MODEL_NAMES:
        ckpt_dir = checkpoint.checkpoint_dir(os.path.join(workdir, name))
        if not os.path.isdir(ckpt_dir) or checkpoint.latest_step(ckpt_dir) is None:
            continue
        restored = checkpoint.restore_params(ckpt_dir, items=(INFERENCE_PARAMS,))
        params = jax.tree.map(
            lambda x: x.astype(cast) if jnp.issubdtype(x.dtype, jnp.floating) else x,
            restored.state[INFERENCE_PARAMS],
        )
        manager = checkpoint.make_manager(
            checkpoint.checkpoint_dir(os.path.join(out, name)), max_to_keep=1
        )
        checkpoint.save(
            manager,
            restored.step,
            {INFERENCE_PARAMS: params},
            config=restored.config,
            extras=restored.extras,
        )
        manager.wait_until_finished()
        _drop_commit_markers(os.path.join(out, name))
        exported.append(name)
    if not exported:
        raise FileNotFoundError(f"no trained model under {workdir}")
    return exported


def _drop_commit_markers(directory: str) -> None:
    """Removes Orbax's commit_success.txt files: each records the writer's absolute path, which a
    bundle shipped in a repository must not carry, and a local checkpoint is committed by an
    atomic rename that loading checks instead."""
    for root, _, files in os.walk(directory):
        if "commit_success.txt" in files:
            os.remove(os.path.join(root, "commit_success.txt"))


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16", "float32"))
    args = parser.parse_args(argv)
    names = export(args.workdir, args.out, args.dtype)
    print(f"exported {', '.join(names)} to {args.out}")


if __name__ == "__main__":
    main()
