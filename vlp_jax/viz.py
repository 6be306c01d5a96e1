"""Images and videos a person looks at: captioned GIFs and frame grids (PIL only).

A frame of V camera views has 3V channels (the views' RGB images concatenated along channels);
`grid` and `write_gif` show it as the V views side by side (`views_side_by_side`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

_FONT = ImageFont.load_default()


def to_uint8(frames) -> np.ndarray:
    """float in [0, 1] or uint8 -> uint8, same shape."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    return (np.clip(frames, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def views_side_by_side(frames) -> np.ndarray:
    """[..., H, W, 3V] -> [..., H, V * W, 3]: the V views of each frame left to right, in channel
    order (a 3-channel frame comes back unchanged)."""
    frames = np.asarray(frames)
    *lead, h, w, c = frames.shape
    if c % 3 or c == 0:
        raise ValueError(f"expected frames [..., H, W, 3V] (3 per view), got {frames.shape}")
    views = np.moveaxis(frames.reshape(*lead, h, w, c // 3, 3), -2, -3)  # [..., H, V, W, 3]
    return views.reshape(*lead, h, (c // 3) * w, 3)


def upscale(frame: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscaling of [H, W, 3] so that 24x40 frames are visible."""
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def caption(frame: np.ndarray, text: str, line_height: int = 12) -> np.ndarray:
    """Adds a black band under a uint8 [H, W, 3] frame with `text`, one band line per text line."""
    h, w, _ = frame.shape
    lines = text.split("\n")
    img = Image.new("RGB", (w, h + line_height * len(lines) + 2), (0, 0, 0))
    img.paste(Image.fromarray(frame), (0, 0))
    draw = ImageDraw.Draw(img)
    for i, line in enumerate(lines):
        draw.text((2, h + 1 + i * line_height), line, fill=(255, 255, 255), font=_FONT)
    return np.asarray(img)


def grid(frames: np.ndarray, cols: int, pad: int = 2) -> np.ndarray:
    """[N, H, W, 3V] uint8 -> one image with `cols` columns, each frame's views side by side."""
    frames = views_side_by_side(frames)  # [N, H, V*W, 3]
    n, h, w, c = frames.shape
    rows = -(-n // cols)
    out = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, c), 255, np.uint8)
    for i in range(n):
        r, k = divmod(i, cols)
        out[
            pad + r * (h + pad) : pad + r * (h + pad) + h,
            pad + k * (w + pad) : pad + k * (w + pad) + w,
        ] = frames[i]
    return out


def write_gif(
    path: str,
    frames,
    captions: Sequence[str] | None = None,
    fps: float = 8.0,
    scale: int = 8,
) -> str:
    """Writes frames [T, H, W, 3V] (uint8 or float in [0, 1]) as a looping GIF, each frame's V
    views side by side, with one caption per frame if given ("\n" starts a new caption line).
    Returns the path."""
    frames = to_uint8(frames)
    if frames.ndim != 4:
        raise ValueError(f"write_gif expects frames [T, H, W, 3V], got shape {frames.shape}")
    frames = views_side_by_side(frames)  # [T, H, V*W, 3]
    if captions is not None and len(captions) != len(frames):
        raise ValueError(f"{len(captions)} captions for {len(frames)} frames")
    images = []
    for t, frame in enumerate(frames):
        frame = upscale(frame, scale)
        if captions is not None:
            frame = caption(frame, captions[t])
        images.append(Image.fromarray(frame))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=int(1000 / fps),
        loop=0,
        optimize=True,
    )
    return path
