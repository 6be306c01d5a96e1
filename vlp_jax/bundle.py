"""The bundle: every trained part the planner needs, as parameters plus pure functions.

The planner depends only on this contract, so models can be swapped or replaced by stand-ins:

  propose_fn(params, rng, images [M, H, W, C] f32 in [0, 1], goal_tokens [M, Lg] int32,
             temperature: float) -> action_tokens [M, La] int32          (VLM policy)
  video_fn(params, rng, first_frames [M, H, W, C] f32, action_tokens [M, La] int32,
           num_steps: int (static), guidance: float) -> clips [M, S, H, W, C] f32 in [0, 1]
                                                                          (video model; the S frames
                                                                           after the first)
  value_fn(params, images [M, H, W, C] f32, goal_tokens [M, Lg] int32) -> f32 [M]
                                                                          (VLM value; higher is
                                                                           better: -steps_to_go)
  tokenizer.encode(list[str], max_len) -> int32 [B, L];  tokenizer.decode(int32 [B, L]) -> list[str]

C is `Bundle.channels`, 3 per camera view (a multi-view frame is its views' RGB images
concatenated along channels). Every function takes whole frames; one built by `from_models`
hands each model the channels it reads: the video model all C, the VLM its first
`layers.channels(vlm_config)` (the top and side views, which come first).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from vlp_jax import checkpoint, registry
from vlp_jax.models import layers, video, vlm
from vlp_jax.text import Tokenizer


@dataclasses.dataclass(frozen=True)
class Bundle:
    """Parameters and pure, jit-able model functions for planning (see the module docstring)."""

    params: dict[str, Any]
    propose_fn: Callable | None
    video_fn: Callable | None
    value_fn: Callable | None
    tokenizer: Any
    goal_len: int
    image_shape: tuple[int, int]  # (H, W)
    clip_len: int  # S, frames generated after the first
    configs: dict[str, Any] = dataclasses.field(default_factory=dict)
    channels: int = 3  # C of every frame, 3 per camera view
    frame_stride: int = 1  # control steps between consecutive frames of a clip
    # The planner's value clip the bundle was exported with, in clips of progress (one clip:
    # clip_span steps to go; see plan.config.PlanConfig); None for a bundle exported before
    # bundles recorded one, or a training workdir.
    value_clip: float | None = None

    @property
    def clip_span(self) -> int:
        """Control steps one clip spans: S frames, frame_stride steps apart."""
        return self.clip_len * self.frame_stride

    def validate(self, need_value: bool = True) -> Bundle:
        """Raises ValueError naming the first missing or malformed part; returns self.

        `need_value=False` accepts a bundle without a value model (planning without values)."""
        if self.propose_fn is None:
            raise ValueError("bundle has no VLM policy (propose_fn is None)")
        if self.video_fn is None:
            raise ValueError("bundle has no video model (video_fn is None)")
        if need_value and self.value_fn is None:
            raise ValueError("bundle has no VLM value (value_fn is None)")
        for name in ("propose_fn", "video_fn") + (("value_fn",) if need_value else ()):
            if not callable(getattr(self, name)):
                raise ValueError(f"bundle.{name} must be callable, got {type(getattr(self, name))}")
        if self.tokenizer is None:
            raise ValueError("bundle has no tokenizer (tokenizer is None)")
        for method in ("encode", "decode"):
            if not callable(getattr(self.tokenizer, method, None)):
                raise ValueError(f"bundle.tokenizer has no {method}() method")
        if not isinstance(self.params, dict):
            raise ValueError(f"bundle.params must be a dict pytree, got {type(self.params)}")
        if not (isinstance(self.goal_len, int) and self.goal_len >= 1):
            raise ValueError(f"bundle.goal_len must be a positive int, got {self.goal_len!r}")
        shape = tuple(self.image_shape)
        if len(shape) != 2 or not all(isinstance(s, int) and s >= 1 for s in shape):
            raise ValueError(
                f"bundle.image_shape must be (H, W) positive ints, got {self.image_shape!r}"
            )
        if not (isinstance(self.clip_len, int) and self.clip_len >= 1):
            raise ValueError(f"bundle.clip_len must be a positive int, got {self.clip_len!r}")
        if not (isinstance(self.channels, int) and self.channels >= 3 and self.channels % 3 == 0):
            raise ValueError(f"bundle.channels must be 3 per view (3, 6, ...), got {self.channels}")
        stride = self.frame_stride
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"bundle.frame_stride must be a positive int, got {stride!r}")
        clip = self.value_clip
        if clip is not None and (
            isinstance(clip, bool) or not isinstance(clip, (int, float)) or not 0 < clip < math.inf
        ):
            raise ValueError(
                f"bundle.value_clip must be None or a finite number of clips > 0, got {clip!r}"
            )
        return self


# ---------------------------------------------------------------------------------------------
# Loading trained models from a training workdir (`python -m train ... --workdir WORKDIR`).

# Every trainable model is in `vlp_jax.registry`, by the name of its sub-directory of a workdir.

# Which of the learner's param copies inference uses: the EMA, for every model.
INFERENCE_PARAMS = "ema_params"


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """One trained model as saved by its entry point: name, model config, params, tokenizer."""

    name: str  # one of registry.MODEL_NAMES
    config: ml_collections.ConfigDict  # its network config (models.<name>.model of an experiment)
    params: Any  # the EMA params pytree
    tokenizer: Any  # vlp_jax.text.Tokenizer the model's text inputs were encoded with
    step: int  # training steps of the checkpoint
    data: dict = dataclasses.field(default_factory=dict)  # the training config's data section
    extras: dict = dataclasses.field(default_factory=dict)  # its checkpoint's other extras


def _flat_keys(tree) -> set[str]:
    """Dotted names of the leaf keys of a nested dict."""
    return set(checkpoint._flatten(tree))


def _as_config(tree):
    """A saved (JSON) model config -> ConfigDict, lists back to tuples as the code writes them."""

    def convert(value):
        if isinstance(value, dict):
            return ml_collections.ConfigDict({k: convert(v) for k, v in value.items()})
        if isinstance(value, list):
            return tuple(convert(v) for v in value)
        return value

    return convert(tree)


def _check_params(name: str, config, params, where: str) -> None:
    """Raises ConfigMismatchError naming the params that are missing, unexpected or of another
    shape than the model the code builds from `config`."""
    init = registry.get(name).module.init
    expected = jax.eval_shape(lambda: init(config, jax.random.key(0)))

    def shapes(tree) -> dict[str, tuple]:
        return {
            "/".join(str(getattr(k, "key", k)) for k in path): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
        }

    want, got = shapes(expected), shapes(params)
    problems = {
        "missing": sorted(want.keys() - got.keys()),
        "unexpected": sorted(got.keys() - want.keys()),
        "reshaped": [
            f"{k} {got[k]} != {want[k]}"
            for k in sorted(want.keys() & got.keys())
            if got[k] != want[k]
        ],
    }
    if any(problems.values()):
        details = "; ".join(
            f"{kind} {names[:5]}{' ...' if len(names) > 5 else ''}"
            for kind, names in problems.items()
            if names
        )
        raise checkpoint.ConfigMismatchError(
            f"the {name} params at {where} do not fit the model the code builds from the saved "
            f"config: {details}; retrain with `make {registry.get(name).make_target}`"
        )


def load_model(workdir, name: str, step: int | None = None) -> TrainedModel:
    """Restores model `name` (one of `registry.MODEL_NAMES`) from `workdir/<name>/`: EMA params (as
    float32), config, tokenizer; of the newest checkpoint, or of `step`.

    Raises FileNotFoundError for a missing workdir, `CheckpointNotFoundError` when the model was
    never trained there (naming the make target that trains it), `CorruptCheckpointError` naming
    the model when its files cannot be read or an array differs from the digest recorded at
    save, and `ConfigMismatchError` when the saved config or params do not match what the code
    expects (naming the keys).
    """
    spec = registry.get(name)
    workdir = os.path.abspath(os.fspath(workdir))
    if not os.path.isdir(workdir):
        raise FileNotFoundError(
            f"no training workdir at {workdir}: train the models first (`make train`)"
        )
    model_dir = os.path.join(workdir, name)
    ckpt_dir = checkpoint.checkpoint_dir(model_dir)
    if checkpoint.latest_step(ckpt_dir) is None:
        raise checkpoint.CheckpointNotFoundError(
            f"no trained {name} model at {model_dir}: run `make {spec.make_target}`"
        )
    try:
        restored = checkpoint.restore_params(ckpt_dir, step=step, items=(INFERENCE_PARAMS,))
    except checkpoint.CorruptCheckpointError as e:
        raise checkpoint.CorruptCheckpointError(f"the {name} model is damaged: {e}") from e
    saved, where = restored.config, ckpt_dir
    if saved.get("model_name") != name:
        raise checkpoint.ConfigMismatchError(
            f"checkpoint at {where} holds model_name {saved.get('model_name')!r}, expected {name!r}"
        )
    if not isinstance(saved.get("model"), dict) or "name" not in saved["model"]:
        raise checkpoint.ConfigMismatchError(
            f"checkpoint at {where} has no model config (config key 'model' with a 'name')"
        )
    try:
        required = spec.required_keys(_as_config(saved["model"]))
    except ValueError as e:
        raise checkpoint.ConfigMismatchError(f"checkpoint at {where}: {e}") from e
    missing = sorted(required - _flat_keys(saved["model"]))
    unknown = sorted(_flat_keys(saved["model"]) - required - set(spec.optional_keys))
    if missing or unknown:
        raise checkpoint.ConfigMismatchError(
            f"model config saved at {where} does not match the code's: keys missing "
            f"{['model.' + k for k in missing]}, unknown {['model.' + k for k in unknown]}; "
            f"retrain with `make {spec.make_target}`"
        )
    if "tokenizer" not in restored.extras:
        raise checkpoint.ConfigMismatchError(
            f"checkpoint at {where} has no tokenizer in its extras"
        )
    config = _as_config(saved["model"])
    # Models keep float32 params (they cast for compute); an exported bundle may store bfloat16.
    params = jax.tree.map(
        lambda x: x.astype("float32") if jnp.issubdtype(x.dtype, jnp.floating) else x,
        restored.state[INFERENCE_PARAMS],
    )
    _check_params(name, config, params, where)
    return TrainedModel(
        name,
        config,
        params,
        Tokenizer.from_dict(restored.extras["tokenizer"]),
        restored.step,
        dict(saved.get("data") or {}),
        {k: v for k, v in restored.extras.items() if k != "tokenizer"},
    )


# The VLM checkpoint's extras key under which `train.export` records the bundle's value clip.
VALUE_CLIP_KEY = "value_clip"


def load(workdir) -> Bundle:
    """The planner's Bundle from the trained VLM (policy + value) and video model in `workdir`.

    propose_fn decodes `vlm.action_len` tokens at the planner's temperature; video_fn samples the
    video model's `frames` frames after the first; value_fn is -(predicted steps to go). The
    bundle's configs hold both model configs ("vlm", "video"); its frame_stride is the video
    model's training data's, its value_clip the one export recorded with the VLM (None where
    none is: a workdir, or a bundle exported before). Errors as `load_model`, plus a
    ValueError when the two models were trained with different tokenizers or image sizes.
    """
    vlm_model, video_model = load_model(workdir, "vlm"), load_model(workdir, "video")
    if vlm_model.tokenizer != video_model.tokenizer:
        raise ValueError(
            f"the VLM and video model in {workdir} were trained with different tokenizers "
            f"({vlm_model.tokenizer} vs {video_model.tokenizer}); train both on one dataset"
        )
    if "frame_stride" not in video_model.data:
        raise checkpoint.ConfigMismatchError(
            f"the video model in {workdir} records no data.frame_stride (its clips' spacing); "
            f"retrain it with `make {registry.get('video').make_target}`"
        )
    return from_models(
        vlm_model.params,
        vlm_model.config,
        video_model.params,
        video_model.config,
        vlm_model.tokenizer,
        frame_stride=int(video_model.data["frame_stride"]),
        value_clip=vlm_model.extras.get(VALUE_CLIP_KEY),
    )


def from_models(
    vlm_params, vlm_config, video_params, video_config, tokenizer, frame_stride: int = 1,
    value_clip: float | None = None,
) -> Bundle:
    """Wires a VLM (policy + value) and a text-conditioned video model into the planner's Bundle,
    whose clips' frames are `frame_stride` control steps apart, with the value clip (in clips)
    it ships with.

    The bundle's frames have the video model's channels C; the VLM reads their first
    `layers.channels(vlm_config)`. Raises ValueError when the two disagree on image size, the VLM
    reads more channels than the frames have, or the action length exceeds the video model's text
    length.
    """
    image_shape = tuple(int(s) for s in vlm_config.image_size)
    if image_shape != (video_config.height, video_config.width):
        raise ValueError(
            f"the VLM sees {image_shape} images, the video model makes "
            f"{(video_config.height, video_config.width)} frames; train both at one size"
        )
    channels, vlm_channels = layers.channels(video_config), layers.channels(vlm_config)
    if vlm_channels > channels:
        raise ValueError(
            f"the VLM reads {vlm_channels} channels, the video model makes {channels}-channel "
            f"frames"
        )
    if vlm_config.action_len > video_config.text.max_len:
        raise ValueError(
            f"VLM actions have {vlm_config.action_len} tokens, more than the video model's "
            f"text.max_len {video_config.text.max_len}"
        )

    def propose_fn(params, rng, images, goal_tokens, temperature):
        return vlm.sample_actions(
            params["vlm"],
            vlm_config,
            rng,
            images[..., :vlm_channels],
            goal_tokens,
            temperature,
            vlm_config.action_len,
        )

    def video_fn(params, rng, first_frames, action_tokens, num_steps, guidance):
        return video.sample(
            params["video"], video_config, rng, first_frames, action_tokens, num_steps, guidance
        )

    def value_fn(params, images, goal_tokens):
        images = images[..., :vlm_channels]  # the views the VLM reads
        return -vlm.predict_steps_to_go(params["vlm"], vlm_config, images, goal_tokens)

    return Bundle(
        params={"vlm": vlm_params, "video": video_params},
        propose_fn=propose_fn,
        video_fn=video_fn,
        value_fn=value_fn,
        tokenizer=tokenizer,
        goal_len=int(vlm_config.goal_len),
        image_shape=image_shape,
        clip_len=int(video_config.frames),
        configs={"vlm": vlm_config, "video": video_config},
        channels=channels,
        frame_stride=frame_stride,
        value_clip=value_clip,
    ).validate()


# The low-level policies and the baselines: every model outside the planner's Bundle.
LOW_LEVEL_MODELS = registry.names(group="policy") + registry.names(group="baselines")


def load_policies(workdir, names=LOW_LEVEL_MODELS) -> dict[str, TrainedModel]:
    """The low-level policies and baselines among `names` that were trained in `workdir`.

    Models never trained there are left out; a model whose checkpoint is broken or does not
    match the code raises as in `load_model`. Raises CheckpointNotFoundError if none is there.
    """
    if not os.path.isdir(workdir):
        raise FileNotFoundError(
            f"no training workdir at {os.path.abspath(workdir)}: train the models first "
            f"(`make train`)"
        )
    found = {
        name: load_model(workdir, name)
        for name in names
        if checkpoint.latest_step(checkpoint.checkpoint_dir(os.path.join(workdir, name)))
        is not None
    }
    if not found:
        raise checkpoint.CheckpointNotFoundError(
            f"none of {list(names)} is trained in {os.path.abspath(workdir)}: run "
            + " and ".join(f"`make {t}`" for t in dict.fromkeys(
                registry.get(n).make_target for n in names))
        )
    return found
