"""How closely the low-level policies follow the expert on its own frames: gain and direction.

    python -m eval.follow --workdir bundles/cpu --data data/cpu --out results/follow_cpu.json

On held-out expert pairs (validation split), for the goal policy at goal offsets of 1 step, one
plan frame (`frame_stride` steps, the spacing at which the closed loop presents plan frames) and
two plan frames, and for inverse dynamics at its trained spacing, it compares the policy's action
with the expert's:

  gain       least-squares slope of the policy's action on the expert's, sum(p . e) / sum(e . e):
             1 is full size, 0.2 is a fifth of the expert's motion;
  agreement  the share of pairs whose actions point the same way (cosine > 0), over pairs where
             the expert moves (|e| > 1 mm; the kitchen: > 1 mrad);
  mae        mean absolute error per action dimension, beside the trivial baseline's (the zero
             action on the tabletop, holding the joints in the kitchen).

Actions are compared as motions: the tabletop's setpoint deltas as they are, the kitchen's joint
targets as offsets from the joints (what "hold still" leaves at zero), whatever the policy
regresses. Prints a table and writes
the JSON (stamped with the command, models, data and hardware).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from eval.models import load_models
from vlp_jax import checks, data, errors
from vlp_jax.files import save_json

MOVING = 1e-3  # |expert motion| below which a pair has no direction to agree with


def compare(pred: np.ndarray, expert: np.ndarray) -> dict:
    """Gain, direction agreement and MAE of motions pred, expert [N, A] (see module doc)."""
    pred, expert = np.asarray(pred, np.float64), np.asarray(expert, np.float64)
    moving = np.linalg.norm(expert, axis=-1) > MOVING
    dot = np.sum(pred * expert, axis=-1)
    norms = np.linalg.norm(pred, axis=-1) * np.linalg.norm(expert, axis=-1)
    cosine = dot / np.maximum(norms, 1e-12)
    return {
        "pairs": int(len(pred)),
        "moving_pairs": int(moving.sum()),
        "gain": float(dot.sum() / max(np.sum(expert * expert), 1e-12)),
        "agreement": float(np.mean(cosine[moving] > 0)) if moving.any() else float("nan"),
        "policy_norm": float(np.mean(np.linalg.norm(pred, axis=-1))),
        "expert_norm": float(np.mean(np.linalg.norm(expert, axis=-1))),
        "mae": float(np.mean(np.abs(pred - expert))),
        "baseline_mae": float(np.mean(np.abs(expert))),
    }


def _motion(action, state: dict):
    """An action [N, A] as a motion: a joint target's offset from the joints (a scene whose
    actions are joint targets, as `eval.train_report.hold_joints_mae` tells them), else itself."""
    joints = state.get("joints")
    if joints is not None and joints.shape[1:] == action.shape[1:]:
        return action - joints
    return action


def measure(models, ds: data.FlatDataset, frame_stride: int, num_pairs: int, seed: int) -> dict:
    """{row name: compare(...)} for the goal policy at 1, frame_stride and 2 * frame_stride steps
    ahead, and inverse dynamics at its spacing."""
    rows = {}
    part = models.goal_policy
    if part is not None:
        for h in (1, frame_stride, 2 * frame_stride):
            # The inverse sampler's pairs, h steps apart, with the action at t (the goal
            # policy's target) rather than the mean over the h steps.
            idx = data.sample_inverse(ds, np.random.default_rng((seed, h)), num_pairs, h)
            t = idx["index"]
            b = {"image": ds.image[t], "goal_image": ds.image[t + h], "action": ds.action[t],
                 "state": {k: v[t] for k, v in ds.state.items()}
                 | {"goal_steps": np.full(len(t), h, np.float32)}}
            pred = _batched(part, b["image"], b["goal_image"], b["state"])
            rows[f"goal_policy, goal {h} steps ahead"] = compare(
                _motion(pred, b["state"]), _motion(b["action"], b["state"])
            )
    part = models.inverse
    if part is not None:
        rng = np.random.default_rng((seed, 0))
        b = data.sample_inverse(ds, rng, num_pairs, part.spacing)
        if part.chunk > 1:  # each action of its chunk against the expert's
            pred = _batched(part, b["image"], b["next_image"], b["state"], chunk=True)
            k = pred.shape[1]
            state = {key: np.repeat(v, k, axis=0) for key, v in b["state"].items()}
            flat = lambda a: a.reshape(-1, a.shape[-1])  # [N * k, A]
            rows[f"inverse, chunk of the {k} actions between frames {part.spacing} steps apart"] = (
                compare(_motion(flat(pred), state), _motion(flat(b["actions"]), state))
            )
        else:
            pred = _batched(part, b["image"], b["next_image"], b["state"])
            rows[f"inverse, frames {part.spacing} steps apart"] = compare(
                _motion(pred, b["state"]), _motion(b["action"], b["state"])
            )
    return rows


def _batched(part, images, goals, state, size: int = 256, chunk: bool = False) -> np.ndarray:
    """part.act_images (with chunk: act_chunk_images) over `size` pairs at a time -> actions
    [N, A] ([N, chunk, A])."""
    fn = part.act_chunk_images if chunk else part.act_images
    out = []
    for s in range(0, len(images), size):
        i = slice(s, s + size)
        out.append(fn(images[i], goals[i], {k: v[i] for k, v in state.items()}))
    return np.concatenate(out)


def table(rows: dict) -> str:
    lines = [
        "| policy, pairs | gain | agreement (cos > 0) | policy / expert motion | MAE (baseline) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name}, n = {r['moving_pairs']} | {r['gain']:.2f} | {100 * r['agreement']:.1f}% "
            f"| {r['policy_norm']:.4f} / {r['expert_norm']:.4f} | {r['mae']:.4f} "
            f"({r['baseline_mae']:.4f}) |"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.follow", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", required=True, help="bundle or training workdir with the policies")
    p.add_argument("--data", required=True, help="dataset whose validation split holds the pairs")
    p.add_argument("--pairs", type=int, default=2048, help="pairs per row")
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument("--out", help="JSON to write (default: print only)")
    args = p.parse_args(argv)
    if args.pairs < 1:
        raise ValueError(f"--pairs must be >= 1, got {args.pairs}")
    if not os.path.isdir(args.workdir):
        raise FileNotFoundError(f"no workdir at {args.workdir}")
    models = load_models(args.workdir)
    if models.goal_policy is None and models.inverse is None:
        raise ValueError(f"{args.workdir} holds neither a goal policy nor inverse dynamics")
    ds = data.views_on_channels(data.load_flat(args.data, "validation", progress=False))
    rows = measure(models, ds, models.frame_stride, args.pairs, args.seed)
    print(table(rows))
    out = {
        "rows": rows,
        "_meta": {
            "command": "python -m eval.follow " + " ".join(sys.argv[1:] if argv is None else argv),
            "workdir": os.path.normpath(args.workdir),
            "data": os.path.normpath(args.data),
            "frame_stride": models.frame_stride,
            "seed": args.seed,
            "hardware": _hardware(),
        },
    }
    if args.out:
        save_json(args.out, out)
        print(f"wrote {args.out}")
    return out


def _hardware() -> str:
    from train.common import device_description

    return device_description()


if __name__ == "__main__":
    errors.run_main(main)
