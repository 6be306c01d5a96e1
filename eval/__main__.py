"""The benchmark tables of an experiment, by its scene's evaluator (`envs.Scene.evaluator`): the
tabletop's five tables (`eval.tabletop`: video-plan accuracy, execution, the budget and horizon
sweeps, action extraction) or the kitchen's execution table (`eval.aloha`).

python -m eval --config cpu --out results/           (`make eval`: the bundle and budget of
python -m eval --config aloha_cpu --out results/      the experiment's `tables` section)
python -m eval --random-models --episodes 2 ...       (no --config: the tabletop, paper's budget)

Every flag is the evaluator's (`python -m eval.tabletop --help`, `python -m eval.aloha --help`).
"""

from __future__ import annotations

import importlib
import sys

import envs
from vlp_jax import errors


def evaluator(argv=None) -> str:
    """The module that evaluates --config's experiment (the tabletop's without one)."""
    scene, _ = envs.from_argv(list(sys.argv[1:] if argv is None else argv))
    return scene.evaluator


def main(argv=None, models=None) -> dict:
    """Runs the experiment's tables with its scene's evaluator; `models` as that one's (tests)."""
    return importlib.import_module(evaluator(argv)).main(argv, models)


if __name__ == "__main__":
    errors.run_main(main)
