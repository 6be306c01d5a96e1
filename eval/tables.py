"""Benchmark tables: confidence intervals, the resumable per-episode store, summaries, Markdown and
JSON writers, and the bar charts with their intervals.

Intervals: completion (a success rate) gets the Wilson score interval; reward gets mean +- 1.96
standard errors (sample standard deviation). Both at 95%.

The store is a JSONL file with one line per finished episode, keyed by (kind, method, task, seed,
episode, settings); a run that was stopped continues where it stopped and never counts an episode
twice, and a table is a pure function of the records of its episodes.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence

from PIL import Image, ImageDraw, ImageFont

from vlp_jax import files
from vlp_jax.stats import Z95, mean_ci, wilson  # noqa: F401  (the tables' intervals)

# How our setting differs from the paper's; printed under every table.
SETTING_NOTE = (
    "Setting: a simulated Language-Table-like board (MuJoCo, 8 blocks in 4 colours, one pusher, "
    "24x40 top-down images from an analytic renderer) with small models trained from scratch on "
    "scripted-expert data; the paper used Language Table with PaLM-E 12B and a 24x40 -> 192x320 "
    "video cascade, and rated video plans by people (here: a state probe judges them)."
)


def budget_items(budget: Mapping, setting: str) -> list[str]:
    """The KEY=VALUE overrides of planner `setting` ("video_plans" or "execution") in an
    experiment's evaluation budget (its `tables` section): the shared search fields, then the
    setting's own (for "execution" also the loop's, such as max_steps)."""
    fields = dict(budget.get("search", {})) | dict(budget.get(setting, {}))
    return [f"{k}={v}" for k, v in fields.items()]


# ---------------------------------------------------------------- the per-episode store


def episode_key(kind: str, method: str, task: str, seed: int, episode: int, settings: Mapping):
    return json.dumps([kind, method, task, int(seed), int(episode), settings], sort_keys=True)


# What the summaries read from an episode record, by the kind of its key.
RESULT_FIELDS = {"execution": ("reward", "success"), "video": ("success",)}


def _kind(record: Mapping) -> str:
    try:
        return str(json.loads(record["key"])[0])
    except (ValueError, TypeError, IndexError, KeyError):
        return "?"


def _has_results(record: Mapping) -> bool:
    return all(field in record for field in RESULT_FIELDS.get(_kind(record), ()))


class ResultStore:
    """Per-episode results in a JSONL file; `add` appends and flushes one line per episode.

    Unreadable lines are skipped and a torn last line is repaired on opening (see
    `vlp_jax.files.load_jsonl`); so is a record without the results its kind's summary reads
    (`RESULT_FIELDS`), with one line on stderr: its episode counts as not run and runs again.
    One writer at a time: `python -m eval` holds a lock on OUT."""

    def __init__(self, path: str):
        self.path = path
        # A run killed mid-write leaves a torn last line; load_jsonl cuts it, so the next
        # record starts a line of its own instead of being glued to it (and lost).
        records = [r for r in files.load_jsonl(path) if "key" in r]
        self._records = {r["key"]: r for r in records if _has_results(r)}
        incomplete = sum(not _has_results(r) for r in records)
        if incomplete:
            print(f"{path}: {incomplete} stored episode(s) lack their results "
                  f"({', '.join(sorted({_kind(r) for r in records if not _has_results(r)}))}); "
                  f"they run again", file=sys.stderr)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)

    def __len__(self) -> int:
        return len(self._records)

    def has(self, key: str) -> bool:
        return key in self._records

    def get(self, key: str) -> dict:
        if key not in self._records:
            raise KeyError(f"no stored episode for {key}")
        return self._records[key]

    def add(self, key: str, result: Mapping) -> None:
        if key in self._records:
            raise ValueError(f"episode already stored: {key}")
        record = dict(result, key=key)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        self._records[key] = record


# ---------------------------------------------------------------- summaries


def summarize_execution(records: Iterable[Mapping]) -> dict:
    """{"reward", "completion", "episodes", "ci95": {"reward": [lo, hi], "completion": [lo, hi]}}
    from episode records with "reward" (0-100) and "success"."""
    records = list(records)
    n = len(records)
    successes = sum(bool(r["success"]) for r in records)
    mean, lo, hi = mean_ci([r["reward"] for r in records])
    lo, hi = max(lo, 0.0), min(hi, 100.0)  # the reward's range bounds its interval
    c_lo, c_hi = wilson(successes, n)
    return {
        "reward": mean,
        "completion": successes / n,
        "episodes": n,
        "ci95": {"reward": [lo, hi], "completion": [c_lo, c_hi]},
    }


def summarize_accuracy(records: Iterable[Mapping]) -> dict:
    """{"accuracy", "episodes", "ci95": [lo, hi]} from records with "success" (plan judged good)."""
    records = list(records)
    if not records:
        raise ValueError("summarize_accuracy of no records")
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    return {"accuracy": k / n, "episodes": n, "ci95": list(wilson(k, n))}


# ---------------------------------------------------------------- writers


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def execution_cell(s: Mapping) -> str:
    r_lo, r_hi = s["ci95"]["reward"]
    c_lo, c_hi = s["ci95"]["completion"]
    return (
        f"{s['reward']:.1f} [{r_lo:.1f}, {r_hi:.1f}] / {_pct(s['completion'])}% "
        f"[{_pct(c_lo)}, {_pct(c_hi)}] (n={s['episodes']})"
    )


def accuracy_cell(s: Mapping) -> str:
    lo, hi = s["ci95"]
    return f"{_pct(s['accuracy'])}% [{_pct(lo)}, {_pct(hi)}] (n={s['episodes']})"


def markdown_table(
    title: str,
    rows: Mapping[str, Mapping[str, Mapping]],
    cell,
    header: str,
    about: Sequence[str],
    setting_note: str = SETTING_NOTE,
) -> str:
    """rows: row name -> column (task) -> summary; `cell` formats a summary; `setting_note` says
    how the scene differs from the paper's (default: the tabletop's)."""
    columns = list(dict.fromkeys(c for row in rows.values() for c in row))
    lines = [
        f"# {title}",
        "",
        *about,
        "",
        f"| {header} | " + " | ".join(columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for name, row in rows.items():
        cells = [cell(row[c]) if c in row else "-" for c in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", setting_note, ""]
    return "\n".join(lines)


def write_table(out_dir: str, stem: str, data: Mapping, markdown: str) -> tuple[str, str]:
    """Writes `stem`.json and `stem`.md under out_dir; returns both paths."""
    json_path, md_path = os.path.join(out_dir, f"{stem}.json"), os.path.join(out_dir, f"{stem}.md")
    files.save_json(json_path, data, indent=2)
    with files.open_atomic(md_path) as f:
        f.write(markdown)
    return json_path, md_path


_COLOURS = [
    (90, 90, 90),
    (200, 120, 40),
    (40, 80, 200),
    (30, 150, 60),
    (160, 60, 160),
    (200, 40, 40),
    (20, 150, 150),
    (120, 100, 20),
]


def bar_chart(
    path: str,
    title: str,
    panels: Sequence[tuple[str, float, Mapping[str, Mapping[str, tuple[float, float, float]]]]],
    footer: str = "",
    size=(760, 330),
) -> str:
    """Grouped bars with 95% intervals (PIL), one panel per (y label, y max, data) in `panels`;
    data: group (task) -> series (method) -> (value, lo, hi), in the y label's units. `footer`
    (the budget and hardware) is written under the panels."""
    w, panel_h = size
    top_title, legend_h, foot_h = 24, 18, 16 * (1 + footer.count("\n")) + 6 if footer else 0
    h = top_title + legend_h + panel_h * len(panels) + foot_h
    img = Image.new("RGB", (w, h), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    draw.text((10, 6), title, fill=(0, 0, 0), font=font)
    series = list(dict.fromkeys(s for _, _, d in panels for g in d.values() for s in g))
    colour = {s: _COLOURS[i % len(_COLOURS)] for i, s in enumerate(series)}
    x = 10
    for s in series:
        draw.rectangle([x, top_title + 3, x + 10, top_title + 13], fill=colour[s])
        draw.text((x + 14, top_title + 2), s, fill=(0, 0, 0), font=font)
        x += 20 + 7 * len(s)
    left, right, bottom = 56, 14, 34
    for p, (ylabel, ymax, data) in enumerate(panels):
        y0 = top_title + legend_h + p * panel_h + 10  # panel top
        y1 = y0 + panel_h - bottom - 10  # axis
        yv = lambda v, y0=y0, y1=y1, ymax=ymax: (
            y1 - max(0.0, min(float(v), ymax)) / ymax * (y1 - y0)
        )
        draw.line([(left, y0), (left, y1), (w - right, y1)], fill=(0, 0, 0))
        for k in range(5):
            tick = ymax * k / 4
            draw.line([(left - 4, yv(tick)), (left, yv(tick))], fill=(0, 0, 0))
            draw.text((6, yv(tick) - 6), f"{tick:g}", fill=(0, 0, 0), font=font)
        draw.text((left + 6, y0 - 2), ylabel, fill=(0, 0, 0), font=font)
        groups = list(data)
        gw = (w - left - right) / max(len(groups), 1)
        for g, group in enumerate(groups):
            bars = data[group]
            bw = gw * 0.8 / max(len(series), 1)
            gx = left + g * gw + gw * 0.1
            for i, s in enumerate(series):
                if s not in bars:
                    continue
                value, lo, hi = bars[s]
                bx = gx + i * bw
                draw.rectangle([bx + 1, yv(value), bx + bw - 1, y1], fill=colour[s])
                cx = bx + bw / 2
                draw.line([(cx, yv(hi)), (cx, yv(lo))], fill=(0, 0, 0), width=1)
                for yy in (yv(hi), yv(lo)):
                    draw.line([(cx - 3, yy), (cx + 3, yy)], fill=(0, 0, 0))
            draw.text(
                (left + g * gw + gw / 2 - 3 * len(group), y1 + 8), group, fill=(0, 0, 0), font=font
            )
    if footer:
        draw.multiline_text((10, h - foot_h + 2), footer, fill=(60, 60, 60), font=font)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    img.save(path)
    return path


def line_chart(
    path: str,
    title: str,
    panels: Sequence[tuple[str, Mapping[str, Sequence[tuple[float, float]]], float | None]],
    footer: str = "",
    size=(760, 220),
) -> str:
    """Lines against a log10 x axis (PIL), one panel per (y label, series -> [(x, y)], baseline);
    the baseline (a trivial method's value) is drawn dashed. `footer` names the run and hardware."""
    w, panel_h = size
    top, foot_h = 24, 16 * (1 + footer.count("\n")) + 6 if footer else 0
    h = top + panel_h * len(panels) + foot_h
    img = Image.new("RGB", (w, h), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    draw.text((10, 6), title, fill=(0, 0, 0), font=font)
    xs = [x for _, d, _ in panels for s in d.values() for x, _ in s if x > 0]
    lo_x, hi_x = (math.log10(min(xs)), math.log10(max(xs))) if xs else (0.0, 1.0)
    lo_x, hi_x = math.floor(lo_x), max(math.ceil(hi_x), math.floor(lo_x) + 1)
    left, right, bottom = 56, 110, 30
    for p, (ylabel, series, baseline) in enumerate(panels):
        y0, y1 = top + p * panel_h + 14, top + (p + 1) * panel_h - bottom
        values = [y for s in series.values() for _, y in s] + (
            [baseline] if baseline is not None else [])
        ymin, ymax = min(values), max(values)
        pad = 0.08 * (ymax - ymin or abs(ymax) or 1.0)
        ymin, ymax = ymin - pad, ymax + pad
        xv = lambda x: left + (math.log10(max(x, 1e-12)) - lo_x) / (hi_x - lo_x) * (
            w - left - right)
        yv = lambda v, y0=y0, y1=y1, ymin=ymin, ymax=ymax: y1 - (v - ymin) / (ymax - ymin) * (
            y1 - y0)
        draw.line([(left, y0), (left, y1), (w - right, y1)], fill=(0, 0, 0))
        for k in range(5):
            tick = ymin + (ymax - ymin) * k / 4
            draw.line([(left - 4, yv(tick)), (left, yv(tick))], fill=(0, 0, 0))
            draw.text((4, yv(tick) - 6), f"{tick:.3g}", fill=(0, 0, 0), font=font)
        for e in range(lo_x, hi_x + 1):
            draw.line([(xv(10**e), y1), (xv(10**e), y1 + 4)], fill=(0, 0, 0))
            draw.text((xv(10**e) - 10, y1 + 6), f"1e{e}", fill=(0, 0, 0), font=font)
        draw.text((left + 6, y0 - 12), ylabel + "  (x: clips seen)", fill=(0, 0, 0), font=font)
        if baseline is not None:
            for x in range(left, w - right, 10):
                draw.line([(x, yv(baseline)), (x + 5, yv(baseline))], fill=(200, 40, 40))
            draw.text((w - right + 4, yv(baseline) - 6), "copy first", fill=(200, 40, 40),
                      font=font)
        for i, (name, pts) in enumerate(series.items()):
            colour = _COLOURS[(i + 2) % len(_COLOURS)]
            xy = [(xv(x), yv(y)) for x, y in sorted(pts) if x > 0]
            if len(xy) > 1:
                draw.line(xy, fill=colour, width=2)
            for cx, cy in xy:
                draw.ellipse([cx - 2, cy - 2, cx + 2, cy + 2], fill=colour)
            if xy:
                draw.text((w - right + 4, xy[-1][1] - 6), name, fill=colour, font=font)
    if footer:
        draw.multiline_text((10, h - foot_h + 2), footer, fill=(60, 60, 60), font=font)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    img.save(path)
    return path


def execution_panels(data: Mapping[str, Mapping[str, Mapping]]) -> list:
    """bar_chart panels (reward 0-100, completion %) of row -> task -> summarize_execution."""
    by_task = lambda f: {
        t: {m: f(row[t]) for m, row in data.items() if t in row}
        for t in dict.fromkeys(t for row in data.values() for t in row)
    }
    reward = by_task(lambda s: (s["reward"], *s["ci95"]["reward"]))
    completion = by_task(
        lambda s: tuple(100 * v for v in (s["completion"], *s["ci95"]["completion"]))
    )
    return [("reward (0-100)", 100.0, reward), ("completion (%)", 100.0, completion)]


def accuracy_panels(data: Mapping[str, Mapping[str, Mapping]]) -> list:
    """bar_chart panel (accuracy %) of row -> task -> summarize_accuracy."""
    tasks = dict.fromkeys(t for row in data.values() for t in row)
    acc = {
        t: {
            m: tuple(100 * v for v in (row[t]["accuracy"], *row[t]["ci95"]))
            for m, row in data.items()
            if t in row
        }
        for t in tasks
    }
    return [("plan accuracy (%)", 100.0, acc)]
