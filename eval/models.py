"""Every model the evaluation runs, in one object, with batched numpy-facing action functions.

`EvalModels` holds the planner's Bundle (VLM policy, video model, VLM value), the low-level
policies (goal-conditioned, inverse dynamics, language-conditioned on long-horizon goals for the
LAVA-style baseline, language-conditioned on short instructions for the text-only planner) and the
UniPi video model (conditioned on the long-horizon goal). A method only needs the parts it uses;
a missing part raises a clear error when that method runs.

`random_models` builds every part with randomly initialised tiny networks (tests, smoke runs);
`load_models(workdir)` reads the trained ones (`vlp_jax.bundle.load`, `load_policies`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

import configs as experiments
import envs
from vlp_jax import bundle as bundle_lib
from vlp_jax import registry
from vlp_jax.bundle import Bundle
from vlp_jax.models import policy as policy_model
from vlp_jax.models import video as video_model
from vlp_jax.models import vlm as vlm_model
from vlp_jax.text import Tokenizer, with_vocab_size


@dataclasses.dataclass(frozen=True)
class Part:
    """Params and config of one trained network."""

    params: Any
    config: ml_collections.ConfigDict
    tokenizer: Tokenizer | None = None  # the tokenizer its text inputs are encoded with
    # Inverse dynamics: control steps between the two frames it was trained on.
    spacing: int = 1
    name: str | None = None  # the registry model it is, for errors

    def _finite(self, out, what: str):
        """`out`, unless it holds a NaN or inf: then FloatingPointError naming the model (an
        action or clip made of them would be executed or judged as if it meant something)."""
        if not bool(jnp.all(jnp.isfinite(out))):
            label = self.name or (f"{self.config.kind} policy" if "kind" in self.config
                                  else "video")
            raise FloatingPointError(
                f"the {label} model's {what} went non-finite (NaN or inf); its params may be "
                f"damaged: reload or retrain it"
            )
        return out

    def _jit_policy(self, fn):
        """fn(params, config, image, condition, state) jitted with this part's config."""
        config = self.config
        return jax.jit(lambda params, image, condition, state: fn(
            params, config, image, condition, state
        ))

    @functools.cached_property
    def _act(self):
        return self._jit_policy(policy_model.act)

    def _state(self, obs):
        """The proprioception the policy reads, from the env's observation dict (or None)."""
        if not policy_model.option(self.config, "state_keys"):
            return None
        if obs is None:
            raise ValueError(
                f"the {self.config.kind!r} policy reads the state "
                f"{list(policy_model.option(self.config, 'state_keys'))}; pass the observation"
            )
        return policy_model.stack_state(self.config, obs)

    @property
    def chunk(self) -> int:
        """Actions the policy predicts per call (1, or an action chunk's length)."""
        return int(policy_model.option(self.config, "chunk"))

    @functools.cached_property
    def _act_chunk(self):
        return self._jit_policy(policy_model.act_chunk)

    def act_chunk_images(self, images, goal_images, obs=None) -> np.ndarray:
        """As `act_images`, every action of the policy's chunk: [N, chunk, A] (chunk 1 too)."""
        out = self._finite(np.asarray(
            self._act_chunk(
                self.params, _float_images(images), _float_images(goal_images), self._state(obs)
            )
        ), "actions")
        return out if self.chunk > 1 else out[:, None]

    def act_images(self, images, goal_images, obs=None) -> np.ndarray:
        """A goal or inverse policy: images, goal (or next) images [N, H, W, C] and the env's
        observation dict (its state arrays, where the policy reads them) -> actions [N, A] (the
        tabletop's 2 deltas in metres, the kitchen's 14 joint targets)."""
        return self._finite(np.asarray(
            self._act(
                self.params, _float_images(images), _float_images(goal_images), self._state(obs)
            )
        ), "actions")

    @functools.cached_property
    def _sample(self):
        config = self.config
        return jax.jit(
            lambda params, key, first, text, num_steps, guidance: video_model.sample(
                params, config, key, first, text, num_steps, guidance
            ),
            static_argnums=4,
        )

    def sample_video(self, key, first_frames, text_tokens, num_steps: int, guidance: float):
        """A video model: first frames f32 [N, H, W, C], tokens [N, L] -> f32 [N, S, H, W, C]."""
        return self._finite(
            self._sample(self.params, key, first_frames, text_tokens, num_steps, guidance), "clips"
        )

    def act_text(self, images, texts, obs=None) -> np.ndarray:
        """A language policy: images [N, H, W, C], N texts and the env's observation dict (where
        the policy reads its state) -> actions [N, A]."""
        tokens = np.asarray(self.tokenizer.encode(list(texts), self.config.text_len), np.int32)
        return self._finite(np.asarray(
            self._act(
                self.params, _float_images(images), jnp.asarray(tokens), self._state(obs)
            )
        ), "actions")


def _trained(model: str):
    """A part that `load_models` fills with the registry model `model` trained in the workdir."""
    return dataclasses.field(default=None, metadata={"model": registry.get(model).name})


@dataclasses.dataclass(frozen=True)
class EvalModels:
    """The planner bundle, low-level policies and baselines (any may be None; see module doc)."""

    bundle: Bundle | None = None
    goal_policy: Part | None = _trained("goal_policy")  # pi_c(x, x_goal) -> u
    inverse: Part | None = _trained("inverse")  # (x_t, x_{t+1}) -> u
    lava: Part | None = _trained("lang_policy")  # (x, long-horizon goal text) -> u
    instruction_policy: Part | None = _trained("lang_policy_short")  # (x, instruction text) -> u
    unipi: Part | None = _trained("unipi")  # video model with text = long-horizon goal
    frame_stride: int = 4  # control steps between the planner's video frames

    def digest(self) -> str:
        """16 hex digits of a hash over every part's params (names, shapes, dtypes, values)
        and the other fields (frame_stride).

        Retrained models in the same workdir give another digest, so results stored for the
        old ones are never taken for theirs."""
        h = hashlib.sha256()

        def params(tree):
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
                array = np.asarray(leaf)
                h.update(f"{jax.tree_util.keystr(path)} {array.dtype} {array.shape}".encode())
                h.update(np.ascontiguousarray(array).tobytes())

        for field in dataclasses.fields(self):
            part = getattr(self, field.name)
            h.update(f"[{field.name}]".encode())
            if part is None:
                continue
            if isinstance(part, Part):
                params(part.params)
                h.update(f"spacing {getattr(part, 'spacing', None)}".encode())
            elif isinstance(part, Bundle):
                # What the planner computes with; never a repr, which holds the addresses of
                # the bundle's functions and so differs from process to process.
                params(part.params)
                words = getattr(part.tokenizer, "words", None)
                h.update(repr((words, part.goal_len, part.image_shape, part.clip_len)).encode())
            else:  # a setting such as frame_stride
                h.update(repr(part).encode())
        return h.hexdigest()[:16]

    def need(self, *names: str) -> None:
        """Raises ValueError naming the parts a method needs that are missing."""
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise ValueError(f"this method needs model parts {missing}, which were not loaded")


def _float_images(images) -> jax.Array:
    images = np.asarray(images)
    if images.dtype == np.uint8:
        return jnp.asarray(images, jnp.float32) / 255.0
    return jnp.asarray(images, jnp.float32)


def vlm_bundle(vlm: Part, video: Part, tokenizer: Tokenizer, frame_stride: int) -> Bundle:
    """The planner's Bundle from a VLM (policy + value) and a text-action video model whose
    clips' frames are `frame_stride` control steps apart."""
    return bundle_lib.from_models(
        vlm.params, vlm.config, video.params, video.config, tokenizer, frame_stride=frame_stride
    )


def random_models(seed: int = 0, size: str = "tiny") -> EvalModels:
    """Every part, randomly initialised at the networks of experiment `size` (its scene's frame
    channels and action size: "aloha_tiny" gives the kitchen's 12-channel, 14-action parts), with
    a tokenizer over the scene's texts and the experiment's frame stride.

    Untrained, so their actions are noise: for testing the evaluation machinery, not for results.
    Parts of one architecture share one init (goal policy and inverse dynamics; the two language
    policies; the planner's video model and UniPi's), which halves the start-up time."""
    experiment = experiments.load(size)
    tokenizer = Tokenizer.build(envs.get(experiment.data.domain).texts())
    k_vlm, k_video, k_goal, k_text = jax.random.split(jax.random.PRNGKey(seed), 4)

    networks = experiment.models

    def network(name):
        return with_vocab_size(networks[name], tokenizer.vocab_size).model

    def policy(name, key):
        c = network(name)
        return Part(policy_model.init(c, key), c, tokenizer, name=name)

    vc = network("video")
    video = Part(video_model.init(vc, k_video), vc, tokenizer, name="video")
    mc = network("vlm")
    vlm = Part(vlm_model.init(mc, k_vlm), mc, name="vlm")
    goal, language = policy("goal_policy", k_goal), policy("lang_policy", k_text)
    return EvalModels(
        bundle=vlm_bundle(vlm, video, tokenizer, experiment.frame_stride),
        goal_policy=goal,
        inverse=dataclasses.replace(goal, spacing=experiment.frame_stride, name="inverse"),
        lava=language,
        instruction_policy=language,
        unipi=video,
        frame_stride=experiment.frame_stride,
    )


def load_models(workdir: str) -> EvalModels:
    """The trained planner bundle and every trained low-level policy and baseline in `workdir`
    (parts never trained there are None; the methods needing them say so when run)."""
    from vlp_jax import bundle as bundle_module
    from vlp_jax.checkpoint import CheckpointNotFoundError

    try:
        planner = bundle_module.load(workdir)
    except CheckpointNotFoundError as error:
        print(f"no planner bundle ({error}); vlp, vlp_no_value and text_planner will not run")
        planner = None
    models = {
        f.name: f.metadata["model"] for f in dataclasses.fields(EvalModels) if "model" in f.metadata
    }  # EvalModels field -> registry model
    try:
        trained = bundle_module.load_policies(workdir, tuple(models.values()))
    except CheckpointNotFoundError as error:
        print(f"no low-level policies ({error})")
        trained = {}
    # Inverse dynamics records the frame spacing it was trained on; the other parts, and an
    # inverse model saved before it recorded one, were trained on consecutive steps.
    parts = {
        field: Part(
            t.params, t.config, t.tokenizer, int(t.data.get("inverse_spacing", 1)), name=name
        )
        for field, name in models.items()
        if (t := trained.get(name)) is not None
    }
    return EvalModels(bundle=planner, frame_stride=_video_frame_stride(workdir), **parts)


def _video_frame_stride(workdir: str, default: int = 4) -> int:
    """data.frame_stride the planner's video model was trained with in `workdir` (or default)."""
    from vlp_jax import checkpoint

    ckpt_dir = checkpoint.checkpoint_dir(os.path.join(workdir, "video"))
    if checkpoint.latest_step(ckpt_dir) is None:
        return default
    data = checkpoint.restore_params(ckpt_dir, items=()).config.get("data") or {}
    return int(data.get("frame_stride", default))
