"""Every trainable model, by name: the one table the loaders, trainers, configs and evaluation read.

    from vlp_jax import registry
    spec = registry.get("lang_policy")    # a Model: module, kind, text, trainer, make target
    spec.required_keys(config.model)       # the keys its network reads
    spec.optional_keys                     # keys it reads where present, with their defaults
    registry.names(group="baselines")      # ("unipi", "lang_policy", "lang_policy_short")

A name is also the model's sub-directory of a training workdir and its `config.model_name`.
`trainer` is the module path of the entry point that trains the model (`train_and_evaluate(config,
workdir)`); it is a string because this library does not import `train` (the `train` package
resolves it). `group` is what `python -m train --model GROUP` and `make train-GROUP` train together.
Adding a model of an existing family is one entry here and one in `models` of each experiment file
in `configs/`.
"""

from __future__ import annotations

import dataclasses
import types

import ml_collections

from vlp_jax.models import policy, video, vlm


@dataclasses.dataclass(frozen=True)
class Model:
    """One trainable model: which network it is, what conditions it, and what trains it."""

    name: str
    module: types.ModuleType  # the Flax model's module (`init(config, rng)`, its config function)
    # The dataset text that conditions it: "instruction" (short-horizon), "goal" (long-horizon),
    # or None for models without text input or with fixed roles (the VLM reads both).
    text: str | None
    trainer: str  # module path of its entry point, e.g. "train.video"
    group: str  # `python -m train --model GROUP`, `make train-GROUP`
    kind: str | None = None  # policies: `vlp_jax.models.policy.KINDS`
    summary: str = ""

    @property
    def family(self) -> str:
        """The network family, the module's short name: "video", "vlm" or "policy"."""
        return self.module.__name__.rsplit(".", 1)[-1]

    @property
    def make_target(self) -> str:
        return f"train-{self.group}"

    def __post_init__(self):
        if (self.module is policy) != (self.kind in policy.KINDS):
            raise ValueError(f"model {self.name!r}: a policy needs a kind in {policy.KINDS}, "
                             f"other models none; got kind {self.kind!r}")
        if self.text not in (None, "instruction", "goal"):
            raise ValueError(f"model {self.name!r}: text must be None, 'instruction' or 'goal'")

    def required_keys(self, config: ml_collections.ConfigDict) -> set[str]:
        """The dotted keys the model's network reads from `config` (its experiment's
        `models.<name>.model`); the loaders compare a saved config against them."""
        return self.module.required_keys(config)

    @property
    def optional_keys(self) -> dict[str, object]:
        """The dotted keys the network reads where a config has them, with the value it takes
        where one has not (the module's OPTIONAL_KEYS); a saved config may hold them or not."""
        return dict(self.module.OPTIONAL_KEYS)


_MODELS = (
    Model("video", video, "instruction", "train.video", "video",
          summary="f(x, a) -> x_{1:S}, the planner's video model, on short instructions"),
    Model("vlm", vlm, None, "train.vlm", "vlm",
          summary="the VLM policy pi(x, g) -> a and value H(x, g) = -(steps to go)"),
    Model("goal_policy", policy, None, "train.policy", "policy", kind="goal",
          summary="pi_c(x_t, x_{t+h}) -> u_t, executes each frame of a video plan"),
    Model("inverse", policy, None, "train.policy", "policy", kind="inverse",
          summary="inverse dynamics (x_t, x_{t+k}) -> u, the other way to execute a plan"),
    Model("unipi", video, "goal", "train.video", "baselines",
          summary="UniPi: the video model on the long-horizon goal; a plan is its clips chained"),
    Model("lang_policy", policy, "goal", "train.policy", "baselines", kind="language",
          summary="LAVA-style behaviour cloning on the long-horizon goal"),
    Model("lang_policy_short", policy, "instruction", "train.policy", "baselines",
          kind="language",
          summary="the language policy on short instructions, for the text-only planner"),
)
MODELS: dict[str, Model] = {m.name: m for m in _MODELS}
MODEL_NAMES: tuple[str, ...] = tuple(MODELS)
GROUPS: tuple[str, ...] = tuple(dict.fromkeys(m.group for m in _MODELS))


def get(name: str) -> Model:
    """The registered model `name`; ValueError naming the known ones otherwise."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(MODEL_NAMES)}")
    return MODELS[name]


def names(*, group: str | None = None, trainer: str | None = None) -> tuple[str, ...]:
    """The registered names, in registry order, of one group and/or one trainer."""
    return tuple(
        m.name for m in _MODELS
        if (group is None or m.group == group) and (trainer is None or m.trainer == trainer)
    )
