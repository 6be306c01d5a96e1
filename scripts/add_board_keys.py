"""Adds the board settings (eval.runner.board_settings: seed base, stride, phrasing digest) to the
keys of episodes stored before the key carried them, so they are read back rather than rerun.

    python scripts/add_board_keys.py results/episodes.jsonl --scene tabletop
    python scripts/add_board_keys.py results/aloha_episodes.jsonl --scene aloha

Only valid for stores written with today's seed base, stride and phrasings (checked for the
committed stores when the key gained them: the phrasings predate every stored episode). Records
that already carry board settings are left as they are; the file is rewritten atomically.
"""

from __future__ import annotations

import argparse
import json

from vlp_jax import errors, files


def scene_boards(scene: str) -> dict:
    """The board settings the scene's evaluation puts in its keys (its `boards()`)."""
    if scene == "tabletop":
        from eval import tabletop

        return tabletop.boards()
    if scene == "aloha":
        from eval import aloha

        return aloha.boards()
    raise ValueError(f"unknown scene {scene!r}; known: tabletop, aloha")


def add_boards(records: list[dict], boards: dict) -> int:
    """Adds `boards` to the settings of every record key without them (in place); the count."""
    n = 0
    for r in records:
        key = json.loads(r["key"])
        if "boards" not in key[-1]:
            key[-1]["boards"] = boards
            r["key"] = json.dumps(key, sort_keys=True)
            n += 1
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("paths", nargs="+")
    p.add_argument("--scene", required=True, choices=("tabletop", "aloha"))
    a = p.parse_args(argv)
    boards, total = scene_boards(a.scene), 0
    for path in a.paths:
        records = files.load_jsonl(path)
        n = add_boards(records, boards)
        with files.open_atomic(path) as f:
            for r in records:
                f.write(json.dumps(r) + "\n")
        print(f"{path}: {n} of {len(records)} keys given the board settings")
        total += n
    return total


if __name__ == "__main__":
    errors.run_main(main)
