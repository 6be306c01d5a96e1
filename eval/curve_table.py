"""Learning curves side by side: a recipe-ablation table from `eval.video_curve` JSONs.

    python -m eval.curve_table results/gpu/video_ablate/*.json --out results/gpu/video_ablate.md

For each curve (one training run, its checkpoints measured on the same held-out clips) it prints
the run's recipe (the training command's overrides), its data and sharing notes where the JSON has
them, and the checkpoint with the lowest probed last-frame block error beside the last one:
clips seen, block error, named-block error, PSNR and SSIM, each against copy-the-first-frame (the
baseline rows of the JSON). A best point that is not the last says the run got worse with more
clips. Writes markdown with --out (and prints it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from vlp_jax import errors

MEASURES = ("block_error_m", "named_block_error_m", "psnr", "ssim")


def _cells(point: dict) -> list[str]:
    return [f"{point['clips_seen'] / 1e3:.0f}k (step {point['step']})",
            f"{100 * point['block_error_m']:.2f}", f"{100 * point['named_block_error_m']:.2f}",
            f"{point['psnr']:.2f}", f"{point['ssim']:.3f}"]


def _recipe(command: str) -> str:
    """The training command's overrides of its experiment: every `--config.KEY=VALUE`, and every
    `--config FILE` after the first (a variant config laid over the experiment)."""
    words, kept, configs = command.split(), [], 0
    for i, w in enumerate(words):
        if w.startswith("--config."):
            kept.append(w)
        elif w == "--config" and i + 1 < len(words):
            configs += 1
            if configs > 1:
                kept.append(os.path.basename(words[i + 1]))
    return " ".join(kept) or "as configured"


def rows(curves: dict[str, dict]) -> list[list[str]]:
    """One row per (curve, best / last point) of `curves` (name -> video_curve JSON)."""
    out = []
    for name, c in curves.items():
        points = c.get("points") or []
        if not points:
            raise ValueError(f"{name}: the curve has no measured points")
        best = min(points, key=lambda p: p["block_error_m"])
        recipe = (c.get("run") or {}).get("command", c.get("command", ""))
        recipe = _recipe(recipe)
        info = [recipe, str(c.get("episodes", "?")), str(c.get("device", "?"))]
        out.append([name, *info, "best", *_cells(best)])
        if best is not points[-1]:
            out.append(["", "", "", "", "last", *_cells(points[-1])])
    return out


def table(curves: dict[str, dict]) -> str:
    """The markdown table (module doc) of `curves`, with each distinct copy baseline below."""
    head = ["run", "recipe (overrides of `cpu`)", "episodes", "device", "point", "clips seen",
            "block error (cm)", "named block (cm)", "PSNR", "SSIM"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows(curves)]
    copies = {json.dumps(c["baselines"], sort_keys=True) for c in curves.values()}
    for text in sorted(copies):
        b = json.loads(text)
        lines.append(
            f"\ncopy the first frame: block error {100 * b['copy_block_error_m']:.2f} cm, named "
            f"block {100 * b['copy_named_block_error_m']:.2f} cm, PSNR {b['copy_psnr']:.2f}, "
            f"SSIM {b['copy_ssim']:.3f}; the judge on the true last frames "
            f"{100 * b['judge_error_on_true_frames_m']:.2f} cm.")
    notes = sorted({f"{n}: {c[k]}" for n, c in curves.items() for k in ("sharing", "name_note")
                    if k in c})
    if notes:
        lines.append("\n" + "\n".join(f"- {n}" for n in notes))
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    p = argparse.ArgumentParser(prog="python -m eval.curve_table",
                                description=__doc__.split("\n")[0])
    p.add_argument("curves", nargs="+", help="eval.video_curve JSONs")
    p.add_argument("--out", help="markdown to write")
    a = p.parse_args(argv)
    curves = {}
    for path in a.curves:
        with open(path) as f:
            curves[os.path.splitext(os.path.basename(path))[0]] = json.load(f)
    text = table(curves)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            args = " ".join(sys.argv[1:] if argv is None else argv)
            f.write(f"Command: `python -m eval.curve_table {args}`\n\n")
            f.write(text)
    return text


if __name__ == "__main__":
    errors.run_main(main)
