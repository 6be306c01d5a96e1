"""Trains the paper's baselines, each a model of the VLP family conditioned differently.

    python -m train --model baselines --config small --workdir workdirs/small

  unipi              UniPi (Du et al., 2023): the video model conditioned on the long-horizon
                     goal instead of a short text action (`data.text = "goal"`), trained by
                     `train.video`; a plan is its clips chained, without search;
  lang_policy        LAVA-style language-conditioned behaviour cloning on the long-horizon goal;
  lang_policy_short  the language policy on short instructions, which executes the text plan of
                     the text-only (no video) planner baseline;
both policies are trained by `train.policy`. Their configs live in `train.configs`.
"""

from __future__ import annotations

import ml_collections

from train import policy, video

MODEL_NAMES = ("unipi", "lang_policy", "lang_policy_short")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    """Trains the baseline config.model_name (one of MODEL_NAMES); returns the final metrics."""
    if config.model_name == "unipi":
        return video.train_and_evaluate(config, workdir)
    if config.model_name in ("lang_policy", "lang_policy_short"):
        return policy.train_and_evaluate(config, workdir)
    raise ValueError(f"train.baselines trains {MODEL_NAMES}, got model_name {config.model_name!r}")
