"""Records the arrays' digests in a bundle written before digests existed, arrays untouched.

    python scripts/bundle_digests.py bundles/cpu bundles/aloha_cpu

For every model's checkpoint step it reads the arrays as they are on disk, computes
`vlp_jax.checkpoint.tree_digests` of each item and adds them to the step's extras (the JSON file
Orbax keeps at `<step>/extras/metadata`), where `train.export` records them for a new bundle and
every restore checks them. A step that already has digests is verified instead, so a rerun
changes nothing. Only the extras file is rewritten (atomically); no array file is touched.
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vlp_jax import checkpoint, files  # noqa: E402
from vlp_jax.bundle import INFERENCE_PARAMS  # noqa: E402


def add_digests(bundle: str) -> list[str]:
    """Adds digests to every model step of `bundle`; returns the step directories changed."""
    changed = []
    for name in sorted(os.listdir(bundle)):
        ckpt_dir = checkpoint.checkpoint_dir(os.path.join(bundle, name))
        step = checkpoint.latest_step(ckpt_dir)
        if step is None:
            continue
        restored = checkpoint.restore_params(ckpt_dir, step=step, items=(INFERENCE_PARAMS,))
        extras_file = os.path.join(ckpt_dir, str(step), checkpoint.EXTRAS_ITEM, "metadata")
        with open(extras_file) as f:
            extras = json.load(f)
        if checkpoint.DIGESTS_KEY in extras:
            continue  # restore_params above verified them
        extras[checkpoint.DIGESTS_KEY] = {
            INFERENCE_PARAMS: checkpoint.tree_digests(restored.state[INFERENCE_PARAMS])
        }
        with files.open_atomic(extras_file) as f:
            f.write(json.dumps(extras))
        changed.append(os.path.join(ckpt_dir, str(step)))
    return changed


if __name__ == "__main__":
    for path in sys.argv[1:]:
        for step_dir in add_digests(path):
            print(f"recorded digests in {step_dir}")
