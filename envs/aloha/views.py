"""A figure of one kitchen episode's four views at a few moments, with the sub-step active then.

    python -m envs.aloha.views --data data/aloha_tiny --out results/aloha_views.png

The default --out is under workdirs/results/, never over the shipped figure in results/.

Rows are moments (evenly spaced dataset steps, first and last included), columns the views (top,
front, left wrist, right wrist), each view upscaled.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from PIL import Image, ImageDraw

from envs.aloha import constants as C
from vlp_jax import checks, data, errors


def figure(episode: dict, moments: int = 5, scale: int = 4) -> Image.Image:
    """RGB image of `moments` rows of the episode's views [T, 4, H, W, 3], captioned."""
    images = episode["image"]
    steps = np.linspace(0, len(images) - 1, moments).round().astype(int)
    _, v, h, w, _ = images.shape
    caption = 12
    out = Image.new("RGB", (v * w * scale, moments * (h * scale + caption) + caption), "white")
    draw = ImageDraw.Draw(out)
    for col, name in enumerate(C.CAMERAS):
        draw.text((col * w * scale + 2, 0), name, fill="black")
    for row, t in enumerate(steps):
        y = caption + row * (h * scale + caption)
        draw.text((2, y), f"step {t}: {episode['instruction'][t]}", fill="black")
        tiles = np.concatenate(list(images[t]), axis=1)  # [H, 4W, 3]
        tiles = np.repeat(np.repeat(tiles, scale, axis=0), scale, axis=1)
        out.paste(Image.fromarray(tiles), (0, y + caption))
    return out


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/aloha_tiny", help="a kitchen dataset")
    parser.add_argument("--episode", type=checks.nonnegative_int, default=0)
    parser.add_argument("--moments", type=checks.positive_int, default=5)
    parser.add_argument("--out", default="workdirs/results/aloha_views.png")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    reader = data.open_dataset(args.data)
    if reader.domain.views != len(C.CAMERAS):
        raise ValueError(f"{args.data} is not a kitchen dataset (views: {reader.domain.views})")
    if args.episode >= len(reader):
        raise ValueError(f"--episode {args.episode}: {args.data} has {len(reader)} episodes")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    figure(reader[args.episode], args.moments).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    errors.run_main(main)
