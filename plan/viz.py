"""Pictures of a plan: a captioned GIF of the video plan and a PNG of the search tree (PIL only).

Frames of several camera views (3 channels each) are drawn as the views side by side.
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from plan.search import Plan
from vlp_jax.viz import upscale, views_side_by_side, write_gif

_FONT = ImageFont.load_default()
_CHOSEN = (40, 200, 60)  # border of the candidate each beam appended
_PATH = (255, 200, 0)  # border of the candidates the returned plan went through
_DISCARDED = (220, 40, 40)  # cross over candidates the value-jump filter removed
_FORCED = (255, 140, 0)  # border when every candidate was discarded and the smallest jump taken


def _check_index(plan: Plan, index: int) -> None:
    n = plan.video.shape[0]
    if not 0 <= index < n:
        raise ValueError(f"plan holds {n} problems, got index {index}")


def plan_captions(plan: Plan, index: int = 0, goal: str | None = None) -> list[str]:
    """One caption per frame of plan.video[index]: the sub-plan step and its value."""
    _check_index(plan, index)
    horizon = len(plan.text[index])
    clip_len = (plan.video.shape[1] - 1) // horizon
    first = f"goal: {goal}" if goal else "start"
    captions = [first]
    for t, action in enumerate(plan.text[index]):
        value = plan.values[index, t]
        suffix = "" if np.isnan(value) else f" v={value:.1f}"
        captions += [f"{t + 1}/{horizon} {action}{suffix}"] * clip_len
    return captions


def write_plan_gif(
    path: str, plan: Plan, index: int = 0, goal: str | None = None, fps: float = 8.0, scale: int = 8
) -> str:
    """GIF of problem `index`'s video plan, each frame captioned with its action. Returns path."""
    return write_gif(
        path, plan.video[index], plan_captions(plan, index, goal), fps=fps, scale=scale
    )


def tree_image(plan: Plan, index: int = 0, scale: int = 3) -> np.ndarray:
    """The search tree of problem `index` as uint8 [rows, cols, 3], like the paper's planning tree.

    One block per step, one row per beam, one tile per candidate (its clip's last frame) with its
    action text and value. Green border: the candidate the beam appended; gold: on the returned
    plan's path; red cross: discarded by the value-jump filter; orange border: forced choice."""
    _check_index(plan, index)
    if plan.tree_clips is None:
        raise ValueError("plan has no tree clips (it was made with keep_tree_clips=False)")
    clips = views_side_by_side(plan.tree_clips[index])  # [H, B, A, D, S, h, V*w, 3]
    horizon, beams, text_branch, video_branch = clips.shape[:4]
    h, w = clips.shape[-3] * scale, clips.shape[-2] * scale
    label, pad, border, head = 22, 6, 3, 16
    tile_w, tile_h = w + 2 * border + pad, h + 2 * border + label
    columns = text_branch * video_branch
    width = 90 + columns * tile_w
    height = horizon * (head + beams * tile_h + pad)
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    y = 0
    for t in range(horizon):
        draw.text((4, y + 2), f"step {t + 1}", fill=(0, 0, 0), font=_FONT)
        y += head
        for b in range(beams):
            note = f"beam {b}" + (" (replaced)" if plan.replaced[index, t, b] else "")
            draw.text((4, y + h // 2), note, fill=(0, 0, 0), font=_FONT)
            for c in range(columns):
                a, d = divmod(c, video_branch)
                x = 90 + c * tile_w
                chosen = plan.beam_choice[index, t, b] == c
                on_path = plan.path_beam[index, t] == b and plan.path_candidate[index, t] == c
                color = (
                    _PATH
                    if on_path
                    else (
                        _FORCED
                        if chosen and plan.tree_forced[index, t, b]
                        else _CHOSEN
                        if chosen
                        else (200, 200, 200)
                    )
                )
                draw.rectangle([x, y, x + w + 2 * border - 1, y + h + 2 * border - 1], fill=color)
                frame = upscale(clips[t, b, a, d, -1], scale)
                canvas.paste(Image.fromarray(frame), (x + border, y + border))
                if plan.tree_discarded[index, t, b, a, d]:
                    x0, y0 = x + border, y + border
                    draw.line([x0, y0, x0 + w, y0 + h], fill=_DISCARDED, width=2)
                    draw.line([x0, y0 + h, x0 + w, y0], fill=_DISCARDED, width=2)
                action = str(plan.tree_actions[index, t, b, a])
                value = plan.tree_values[index, t, b, a, d]
                ty = y + h + 2 * border
                draw.text((x, ty), action[: w // 6], fill=(0, 0, 0), font=_FONT)
                if not np.isnan(value):
                    draw.text((x, ty + 10), f"v={value:.1f}", fill=(0, 0, 0), font=_FONT)
            y += tile_h
        y += pad
    return np.asarray(canvas)


def write_tree_png(path: str, plan: Plan, index: int = 0, scale: int = 3) -> str:
    """Writes tree_image(plan, index) as a PNG. Returns the path."""
    image = tree_image(plan, index, scale)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(image).save(path)
    return path
