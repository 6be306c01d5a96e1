"""Training samplers: examples drawn from a `FlatDataset` (every step in memory).

Each takes a FlatDataset and a `np.random.Generator` and returns a dict batch; none ever pairs
frames of two different episodes. They index steps, so they serve every domain alike: images keep
the domain's layout, [B, ..., H, W, 3] being [B, H, W, 3] for one view and [B, V, H, W, 3] for V
views, and A is the domain's action_dim. Text stays as Python strings; tokenisation belongs to the
trainer.
"""

from __future__ import annotations

import numpy as np

from vlp_jax.data.flat import FlatDataset


def _check_sampler_args(ds: FlatDataset, rng, batch: int) -> None:
    if not isinstance(ds, FlatDataset):
        raise ValueError(f"expected a FlatDataset, got {type(ds).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a np.random.Generator, got {type(rng).__name__}")
    if not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    if ds.num_steps == 0:
        raise ValueError("the dataset holds no steps")


def _texts(ds: FlatDataset, idx: np.ndarray, text: str) -> list[str]:
    if text == "instruction":
        return [ds.instructions[i] for i in ds.instruction_id[idx]]
    if text == "goal":
        return [ds.goals[i] for i in ds.goal_id[idx]]
    raise ValueError(f"text must be 'instruction' or 'goal', got {text!r}")


def _any_step(ds: FlatDataset, rng: np.random.Generator, batch: int) -> np.ndarray:
    return rng.integers(0, ds.num_steps, size=batch)  # [B]


def _step_with_next(ds: FlatDataset, rng: np.random.Generator, batch: int) -> np.ndarray:
    """[B] global indices, uniform over steps that have a next step in their episode."""
    return _step_with_successors(ds, rng, batch, 1)


def _step_with_successors(
    ds: FlatDataset, rng: np.random.Generator, batch: int, k: int
) -> np.ndarray:
    """[B] global indices, uniform over steps with at least `k` later steps in their episode."""
    # Episode e's valid steps are numbered first_rank[e] onwards among all valid steps, so a
    # uniform rank maps back to a step with one search over episodes.
    valid = np.maximum(ds.episode_length.astype(np.int64) - k, 0)  # [E]
    first_rank = np.cumsum(valid) - valid  # [E]
    num_valid = int(valid.sum())
    if num_valid == 0:
        if k == 1:
            raise ValueError(
                "every episode has one step; this sampler needs steps with a successor"
            )
        raise ValueError(f"no episode has more than {k} steps; this sampler needs {k} successors")
    rank = rng.integers(0, num_valid, size=batch)  # [B]
    # Episodes without valid steps share a rank start with their successor; `side="right"` skips
    # them.
    episode = np.searchsorted(first_rank, rank, side="right") - 1  # [B]
    return ds.episode_start[episode] + rank - first_rank[episode]  # [B]


def sample_video_clips(
    ds: FlatDataset,
    rng: np.random.Generator,
    batch: int,
    num_frames: int,
    frame_stride: int,
    text: str = "instruction",
) -> dict:
    """First frames, the `num_frames` (S) frames after each, and the text that conditions them.

    The first frame is uniform over all steps; clip frame k (1..S) is step t + k * frame_stride,
    clamped by repeating the last frame available. With text="instruction" the clip is clamped
    at the end of the instruction segment the first frame lies in, so a clip never shows the
    next instruction being carried out, and the model learns to hold still once an instruction
    is done. With text="goal" (the UniPi baseline) it is clamped at the episode end.
    Returns {"first_frame": uint8 [B, ..., H, W, 3], "clip": uint8 [B, S, ..., H, W, 3],
    "text": list[str], "index": int64 [B, S + 1] (global step of every frame)}.
    """
    _check_sampler_args(ds, rng, batch)
    if num_frames < 1 or frame_stride < 1:
        raise ValueError(
            f"num_frames and frame_stride must be >= 1, got {num_frames} and {frame_stride}"
        )
    start = _any_step(ds, rng, batch)  # [B]
    texts = _texts(ds, start, text)
    limit = ds.segment_end[start] if text == "instruction" else ds.episode_end[start]  # [B]
    offsets = frame_stride * np.arange(num_frames + 1)  # [S + 1]
    index = np.minimum(start[:, None] + offsets, limit[:, None])  # [B, S + 1]
    return {
        "first_frame": ds.image[index[:, 0]],  # [B, ..., H, W, 3]
        "clip": ds.image[index[:, 1:]],  # [B, S, ..., H, W, 3]
        "text": texts,
        "index": index,
    }


def sample_vlm(ds: FlatDataset, rng: np.random.Generator, batch: int) -> dict:
    """Examples for the VLM policy (image, goal -> instruction) and value (-> steps to go).

    Returns {"image": uint8 [B, ..., H, W, 3], "goal": list[str], "action_text": list[str] (the
    instruction active at the step), "steps_to_go": int32 [B] (episode steps to go)}.
    """
    _check_sampler_args(ds, rng, batch)
    idx = _any_step(ds, rng, batch)  # [B]
    return {
        "image": ds.image[idx],
        "goal": _texts(ds, idx, "goal"),
        "action_text": _texts(ds, idx, "instruction"),
        "steps_to_go": ds.steps_to_go_episode[idx].astype(np.int32),
    }


def sample_goal_policy(
    ds: FlatDataset, rng: np.random.Generator, batch: int, max_horizon: int
) -> dict:
    """Examples for the goal-conditioned policy: image t, goal image t + h, action at t.

    t is uniform over steps with a successor; h is uniform in [1, min(max_horizon, steps left
    in the episode)], so the goal frame is always a real later frame of the same episode.
    Returns {"image", "goal_image": uint8 [B, ..., H, W, 3], "action": float32 [B, A],
    "horizon": int32 [B], "state": the domain's state arrays at t, "goal_state": at t + h,
    "index": int64 [B] (the global step t)}.
    """
    _check_sampler_args(ds, rng, batch)
    if max_horizon < 1:
        raise ValueError(f"max_horizon must be >= 1, got {max_horizon}")
    idx = _step_with_next(ds, rng, batch)  # [B]
    left = ds.episode_end[idx] - idx  # [B], >= 1
    horizon = 1 + rng.integers(0, np.minimum(left, max_horizon))  # [B]
    return {
        "image": ds.image[idx],
        "goal_image": ds.image[idx + horizon],
        "action": ds.action[idx],
        "horizon": horizon.astype(np.int32),
        "state": _state_at(ds, idx),
        "goal_state": _state_at(ds, idx + horizon),
        "index": idx,
    }


def sample_inverse(ds: FlatDataset, rng: np.random.Generator, batch: int, spacing: int = 1) -> dict:
    """Examples for an inverse-dynamics model on frames `spacing` control steps apart: image t,
    image t + spacing, and the mean of the actions taken at t .. t + spacing - 1 (the action that,
    repeated `spacing` times, moves as the data did; the action at t when spacing is 1).

    t is uniform over steps with `spacing` later steps in their episode. Plan frames are the video
    model's `frame_stride` steps apart, so an inverse model applied to consecutive plan frames is
    trained with spacing = frame_stride.
    Returns {"image", "next_image": uint8 [B, ..., H, W, 3], "action": float32 [B, A],
    "actions": float32 [B, spacing, A] (each action, in order: an action chunk's target),
    "state": the domain's state arrays at t, "goal_state": at t + spacing, "index": int64 [B]
    (the global step t)}.
    """
    _check_sampler_args(ds, rng, batch)
    if not isinstance(spacing, (int, np.integer)) or spacing < 1:
        raise ValueError(f"spacing must be an int >= 1, got {spacing!r}")
    idx = _step_with_successors(ds, rng, batch, int(spacing))  # [B]
    actions = ds.action[idx[:, None] + np.arange(spacing)]  # [B, spacing, A]
    return {
        "image": ds.image[idx],
        "next_image": ds.image[idx + spacing],
        "action": actions.mean(axis=1).astype(np.float32),
        "actions": actions.astype(np.float32),
        "state": _state_at(ds, idx),
        "goal_state": _state_at(ds, idx + spacing),
        "index": idx,
    }


def sample_language_policy(
    ds: FlatDataset, rng: np.random.Generator, batch: int, text: str = "goal"
) -> dict:
    """Examples for a language-conditioned policy baseline: image, text -> action.

    Returns {"image": uint8 [B, ..., H, W, 3], "text": list[str], "action": float32 [B, A],
    "state": the domain's state arrays, "index": int64 [B] (the global step)}.
    """
    _check_sampler_args(ds, rng, batch)
    idx = _any_step(ds, rng, batch)  # [B]
    return {
        "image": ds.image[idx],
        "text": _texts(ds, idx, text),
        "action": ds.action[idx],
        "state": _state_at(ds, idx),
        "index": idx,
    }


def _state_at(ds: FlatDataset, idx: np.ndarray) -> dict[str, np.ndarray]:
    """The domain's state arrays (the proprioception a policy may read) at steps `idx`."""
    return {key: values[idx] for key, values in ds.state.items()}
