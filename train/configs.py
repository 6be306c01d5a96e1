"""One model's training config from an experiment file: `get_config(model, name)`.

    python -m train --model all   --config tiny  --workdir workdirs/tiny    # CPU
    python -m train --model video --config configs/small.py --workdir workdirs/small
    python -m train --model video --config cpu --config.num_steps=10 --config.model.dit.depth=2

`name` is an experiment of `configs/` (tiny, cpu, small, paper, ...) or a path to such a file; its
`models.<model>` section holds the loop keys of `train.loop` (num_steps, batch_size, lr, ...),
`model` (the network's config) and `eval` (held-out evaluation). This adds
  model_name   the registry name; the loader rebuilds the model from it;
  data         the dataset (`data/<experiment>`, generated from the experiment's `data` section
               when absent), the text that conditions the model (from the registry), the clip
               `frame_stride` (a plan's frames are that many control steps apart) and the goal
               policy's `max_horizon` (twice it).
The clip length S is `model.frames`, so a clip spans S * frame_stride control steps.
"""

from __future__ import annotations

import ml_collections

import configs as experiments
from vlp_jax import registry


def config_names() -> tuple[str, ...]:
    """The experiments of `configs/`, by name."""
    return experiments.names()


def data_config(experiment: ml_collections.ConfigDict, text: str | None):
    """The dataset section of a model's config in `experiment`."""
    d = ml_collections.ConfigDict()
    d.name = experiment.name  # the experiment whose `data` section generates the dataset
    d.path = f"data/{experiment.name}"
    # The text that conditions a video model or language policy: "instruction" (short-horizon)
    # or "goal" (long-horizon); None for models without text input or with fixed roles (VLM).
    d.text = text
    d.frame_stride = experiment.frame_stride
    # A plan frame is `frame_stride` steps ahead when the executor keeps pace, more when it lags:
    # the goal policy sees goals up to two frames ahead.
    d.max_horizon = 2 * experiment.frame_stride
    return d


def get_config(model: str, name: str, overrides=()) -> ml_collections.ConfigDict:
    """The training config of `model` (one of `registry.MODEL_NAMES`) in experiment `name`, with
    "KEY=VALUE" `overrides` of its keys (`num_steps=10`, `model.width=64`, `data.path=...`)."""
    spec = registry.get(model)
    experiment = experiments.load(name)
    if model not in experiment.models:
        raise ValueError(f"experiment {experiment.name!r} has no model {model!r}")
    c = ml_collections.ConfigDict(experiment.models[model].to_dict())
    c.model_name = model
    c.data = data_config(experiment, spec.text)
    c = experiments.override(c, overrides, section=f"{model} config of {experiment.name!r}")
    check_kinds(c, model, name)
    return c


# The experiment whose values show each key's kind: it holds every model and runs in the tests.
REFERENCE = "tiny"


def _kind(value) -> str | None:
    """What sort of value a config key holds (None: any; an int may stand for a float)."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "str"
    if isinstance(value, (tuple, list)):
        return "sequence"
    return type(value).__name__


def _leaves(tree, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, (dict, ml_collections.ConfigDict)):
            out |= _leaves(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def check_kinds(config: ml_collections.ConfigDict, model: str, name: str) -> None:
    """Raises ValueError naming the experiment file and the key of `model`'s config whose value
    is of another kind (number, string, bool, sequence) than the same key's in the `REFERENCE`
    experiment, so `frames = "four"` is refused where it is read, not deep inside training."""
    if name == REFERENCE or model not in experiments.load(REFERENCE).models:
        return
    want = _leaves(get_config(model, REFERENCE).to_dict())
    for key, value in _leaves(config.to_dict()).items():
        expected = want.get(key)
        if None not in (_kind(value), _kind(expected)) and _kind(value) != _kind(expected):
            label = key if key.startswith("data.") else f"models.{model}.{key}"
            raise ValueError(
                f"{experiments.path_of(name)}: {label} is {value!r}, expected a "
                f"{_kind(expected)} like {expected!r} (the {REFERENCE!r} experiment's)"
            )
