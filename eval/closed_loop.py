"""Receding-horizon execution in N worlds of a batched environment at once (the paper's closed
loop).

A method is a replanner: given the worlds' current observations it returns a `Chunk`, a number of
control steps and an action function for them (for the video planners: the goal-conditioned policy
toward each of the first K plan frames for `calls_per_frame` steps each; the paper uses every frame
of the first 16, 4 calls per frame). The loop runs the chunk, asks for the next one, and stops at
success or at the step budget (paper: 1500). A world that succeeds stops acting: from then on it
gets the environment's idle action (zeros on the tabletop) and its reward and success are frozen
at that step.

The environment is any scene's batch env, the contract `envs.base.BatchEnv` that every scene
implements in full (`num_envs`, `image_shape`, `channels`, `action_size`, `goals`, `reset`, `step`,
`score`, `idle_actions`, `expert`, `expert_video`), so nothing here asks which scene it runs.

`video_chunk` turns a video plan into a chunk with one of three action extractions:
  every_frame       policy toward plan frame k for calls_per_frame steps, k = 1..K (default);
  last_frame        policy toward plan frame K for all K * calls_per_frame steps;
  inverse_dynamics  inverse model on consecutive plan frames (k-1, k) (and the state when
                    frame k's steps begin), its action repeated calls_per_frame times. The
                    model is trained on frames `spacing` control steps apart to predict the mean
                    action between them (`vlp_jax.data.sample_inverse`),
                    so it is applied only where plan frames are that far apart: calls_per_frame
                    must equal its spacing, or the chunk is refused.

`execution_loop` is the paper's execution setting (Table 2), sized by the loaded models.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import numpy as np

from envs.base import BatchEnv

EXTRACTIONS = ("every_frame", "last_frame", "inverse_dynamics")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Closed-loop settings. Defaults are the paper's Language Table settings."""

    max_steps: int = 1500  # control-step budget per episode
    frames_per_plan: int = 16  # K: plan frames executed before replanning
    calls_per_frame: int = 4  # policy calls (control steps) per plan frame
    extraction: str = "every_frame"
    text_steps: int = 16  # text-only planner: control steps per sampled text action

    def validate(self) -> LoopConfig:
        for name in ("max_steps", "frames_per_plan", "calls_per_frame", "text_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LoopConfig.{name} must be an int >= 1, got {value!r}")
        if self.extraction not in EXTRACTIONS:
            raise ValueError(
                f"unknown action extraction {self.extraction!r}; known: {', '.join(EXTRACTIONS)}"
            )
        return self


def execution_loop(clip_len: int = 16, frame_stride: int = 4, **overrides) -> LoopConfig:
    """The paper's execution loop (App., "Execution Evaluation") for a video model of `clip_len`
    frames spaced `frame_stride` control steps apart: the goal policy toward each frame of the
    plan's first clip (paper: the first 16 frames of 16-frame clips) for `frame_stride` steps each
    (paper: 4 calls per frame), 1500 steps, stopping at success. `overrides` are LoopConfig
    fields (a smaller budget)."""
    fields = {f.name for f in dataclasses.fields(LoopConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"LoopConfig has no field(s) {unknown}; fields: {sorted(fields)}")
    base = LoopConfig(max_steps=1500, frames_per_plan=clip_len, calls_per_frame=frame_stride)
    return dataclasses.replace(base, **overrides).validate()


@dataclasses.dataclass
class Chunk:
    """What a method executes until it is asked again.

    act(i, obs) -> actions float32 [N, A] for step i (0-based) of the chunk, given the current
    observations (the env's obs dict). `video` uint8 [N, T, h, w, C] is the plan the chunk follows
    (None for methods without one) and `frame_of_step` int [num_steps] the plan frame each step
    aims at (for visualisation); `text` is the text (sub-)plan per world."""

    num_steps: int
    act: Callable[[int, dict], np.ndarray]
    video: np.ndarray | None = None
    frame_of_step: np.ndarray | None = None
    text: list[list[str]] | None = None


Replanner = Callable[[BatchEnv, dict, jax.Array], Chunk]


@dataclasses.dataclass
class Episodes:
    """Per-world results of one closed-loop run (N worlds).

    reward f32 [N] (0-100, at the end: the step of success, or the budget), success bool [N],
    steps int32 [N] (control steps acted), replans (chunks requested). `record` (when asked) holds
    world 0's executed frames uint8 [T + 1, H, W, C], the plan frame each step aimed at (same shape;
    the current frame where a method has no plan) and the text of each step's chunk."""

    reward: np.ndarray
    success: np.ndarray
    steps: np.ndarray
    replans: int
    record: dict | None = None


def video_chunk(video, goal_policy, inverse, config: LoopConfig, text=None) -> Chunk:
    """A chunk executing the first K frames of a video plan uint8 [N, 1 + T, h, w, C] (frame 0 is
    the current image; C = 3 per view), with `config.extraction` (see the module docstring)."""
    video = np.asarray(video)
    if video.ndim != 5 or video.shape[1] < 2 or video.shape[-1] % 3 or video.shape[-1] == 0:
        raise ValueError(
            f"video plan must be [N, 1 + T, h, w, C] with T >= 1 and C = 3 per view, got "
            f"{video.shape}"
        )
    k = min(config.frames_per_plan, video.shape[1] - 1)
    c = config.calls_per_frame
    steps = np.arange(k * c)
    if config.extraction == "every_frame":
        frame_of_step = 1 + steps // c
        act = lambda i, obs: goal_policy.act_images(
            obs["image"], video[:, frame_of_step[i]], with_goal_steps(obs, c - i % c)
        )
    elif config.extraction == "last_frame":
        frame_of_step = np.full(k * c, k)
        act = lambda i, obs: goal_policy.act_images(
            obs["image"], video[:, k], with_goal_steps(obs, k * c - i)
        )
    else:
        spacing = getattr(inverse, "spacing", 1)
        if spacing != c:
            raise ValueError(
                f"the inverse-dynamics model was trained on frames {spacing} control steps apart "
                f"but the plan frames are executed {c} steps apart (calls_per_frame); train it on "
                f"the plan's frame spacing (`make train-policy`) or set calls_per_frame={spacing}"
            )
        frame_of_step = 1 + steps // c
        # Once per plan frame, on the frame pair (k - 1, k) and the state the world is in when
        # that frame's steps begin (the state of frame k - 1 when the execution keeps pace): the
        # mean action over the frame's `spacing` steps, repeated, as it was trained -- or, for a
        # model that predicts the chunk of those `spacing` actions, each in turn.
        held = {}
        chunked = getattr(inverse, "chunk", 1) > 1

        def act(i, obs):
            f = int(frame_of_step[i])
            if f not in held:
                held[f] = (inverse.act_chunk_images if chunked else inverse.act_images)(
                    video[:, f - 1], video[:, f], obs
                )  # [N, spacing, A] or [N, A]
            return held[f][:, i % c] if chunked else held[f]
    return Chunk(k * c, act, video=video, frame_of_step=frame_of_step, text=text)


def with_goal_steps(obs: dict, steps: int) -> dict:
    """The observation dict with "goal_steps" f32 [N]: the control steps left before the world
    should look like the plan frame the policy aims at (a goal policy with `goal_steps` reads
    it; others ignore it)."""
    n = len(obs["image"])
    return {**obs, "goal_steps": np.full(n, steps, np.float32)}


def check_env_images(env: BatchEnv, image_shape, what: str, channels: int | None = None) -> None:
    """Clear error when a model's image size (or, given, its frames' channels) differs from the
    environment's."""
    if tuple(image_shape) != tuple(env.image_shape):
        raise ValueError(
            f"{what} works on {tuple(image_shape)} images but the environment renders "
            f"{tuple(env.image_shape)}; build the env with image_shape={tuple(image_shape)}"
        )
    env_channels = env.channels
    if channels is not None and channels != env_channels:
        raise ValueError(
            f"{what} works on {channels}-channel frames ({channels // 3} view(s)) but the "
            f"environment renders {env_channels}-channel frames ({env_channels // 3} view(s)): a "
            "model of another scene"
        )


def run_episodes(
    env: BatchEnv,
    seed: int,
    replan: Replanner,
    config: LoopConfig,
    rng: jax.Array,
    record: bool = False,
) -> Episodes:
    """Resets `env` with `seed` and runs `replan`'s chunks until every world succeeded or
    `config.max_steps` control steps passed. `rng` seeds the method (folded with the chunk
    index)."""
    config.validate()
    obs = env.reset(seed)
    n, action_size = env.num_envs, env.action_size
    reward, success = env.score(obs)
    steps = np.zeros(n, np.int32)
    frames, targets, texts = [obs["image"][0]], [], []
    t, replans = 0, 0
    while t < config.max_steps and not success.all():
        chunk = replan(env, obs, jax.random.fold_in(rng, replans))
        replans += 1
        if chunk.num_steps < 1:
            raise ValueError(f"a method returned a chunk of {chunk.num_steps} steps")
        for i in range(min(chunk.num_steps, config.max_steps - t)):
            if record:
                plan_frame = (
                    obs["image"][0]
                    if chunk.video is None
                    else chunk.video[0, chunk.frame_of_step[i]]
                )
                targets.append(plan_frame)
                texts.append(" | ".join(chunk.text[0]) if chunk.text else "")
            actions = np.asarray(chunk.act(i, obs), np.float32)
            if actions.shape != (n, action_size):
                raise ValueError(
                    f"a method returned actions of shape {actions.shape}, not {(n, action_size)}"
                )
            active = ~success
            if not active.all():
                actions = np.where(active[:, None], actions, env.idle_actions())
            actions = actions.astype(np.float32)
            obs, r, s = env.step(actions)
            reward = np.where(active, r, reward).astype(np.float32)
            success = success | (active & np.asarray(s, bool))
            steps += active
            t += 1
            if record:
                frames.append(obs["image"][0])
            if success.all():
                break
    rec = None
    if record:
        targets.append(targets[-1] if targets else frames[-1])
        texts.append(texts[-1] if texts else "")
        rec = {"executed": np.stack(frames), "plan_frame": np.stack(targets), "text": texts}
    return Episodes(reward, success, steps, replans, rec)
