"""Algorithm 1 written plainly: Python loops, one model call per candidate, no scan, no sharding.

It consumes exactly the keys plan/search.py documents (problem_keys, step_keys), so for the same
rng it returns the same Plan as the jitted planner. It is the yardstick the jitted program is tested
and benchmarked against."""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from plan.config import PlanConfig, value_clip_in_steps
from plan.search import (
    Plan,
    assemble_plan,
    frames_to_uint8,
    prepare_inputs,
    problem_keys,
    step_keys,
)
from vlp_jax.bundle import Bundle


@functools.lru_cache(maxsize=32)
def _jitted(propose_fn, video_fn, value_fn):
    """Each model function compiled on its own, so a call is one candidate's model call."""
    return (
        jax.jit(propose_fn, static_argnums=(4,)),
        jax.jit(video_fn, static_argnums=(4, 5)),
        None if value_fn is None else jax.jit(value_fn),
    )


def _plan_one(bundle: Bundle, image, goal, key, config: PlanConfig) -> dict:
    """One problem: image f32 [h, w, C], goal int32 [1, Lg], key a typed key -> raw outputs."""
    propose, video, value = _jitted(bundle.propose_fn, bundle.video_fn, bundle.value_fn)
    params = bundle.params
    B, A, D, H = config.beams, config.text_branch, config.video_branch, config.horizon
    clip_steps = value_clip_in_steps(config, bundle)  # the threshold in steps to go

    def value_of(frame):  # [h, w, C] -> np.float32
        return np.float32(value(params, frame[None], goal)[0])

    initial = value_of(image) if config.use_value else np.float32(np.nan)
    beams = [
        dict(
            last=image,
            value=initial,
            frames=[],
            tokens=[],
            values=[],
            path_beam=[],
            path_candidate=[],
        )
        for _ in range(B)
    ]
    tree = {
        k: []
        for k in (
            "actions",
            "values",
            "kept",
            "discarded",
            "forced",
            "choice",
            "beam_values",
            "replaced",
            "clips",
        )
    }
    for t in range(H):
        k_propose, k_video, k_pick = step_keys(key, t, config)
        step = {k: [] for k in tree}
        for b, beam in enumerate(beams):
            actions = [
                np.asarray(
                    propose(params, k_propose[b, a], beam["last"][None], goal, config.temperature)[
                        0
                    ]
                )
                for a in range(A)
            ]
            clips, values = [], []
            for a in range(A):
                for d in range(D):
                    clip = video(
                        params,
                        k_video[b, a, d],
                        beam["last"][None],
                        actions[a][None],
                        config.ddim_steps,
                        config.guidance,
                    )[0]  # [S, h, w, C]
                    clips.append(clip)
                    values.append(value_of(clip[-1]) if config.use_value else np.float32(np.nan))
            discarded = [False] * (A * D)
            forced = False
            if config.use_value:
                jumps = [np.float32(v - beam["value"]) for v in values]
                discarded = [bool(j > clip_steps) for j in jumps]
                survivors = [c for c in range(A * D) if not discarded[c]]
                if survivors:
                    choice = survivors[0]
                    for c in survivors:
                        if values[c] > values[choice]:
                            choice = c
                else:
                    forced = True
                    choice = 0
                    for c in range(A * D):
                        if jumps[c] < jumps[choice]:
                            choice = c
                kept = [not x for x in discarded]
                kept[choice] = True
            else:
                choice = int(jax.random.randint(k_pick[b], (), 0, D))  # first action, a random clip
                kept = [True] * (A * D)
            chosen = clips[choice]
            beam.update(last=chosen[-1], value=values[choice])
            beam["frames"].append(np.asarray(frames_to_uint8(chosen)))
            beam["tokens"].append(actions[choice // D])
            beam["values"].append(values[choice])
            beam["path_beam"].append(b)
            beam["path_candidate"].append(choice)
            step["actions"].append(np.stack(actions))
            step["values"].append(np.asarray(values, np.float32).reshape(A, D))
            step["kept"].append(np.asarray(kept).reshape(A, D))
            step["discarded"].append(np.asarray(discarded).reshape(A, D))
            step["forced"].append(forced)
            step["choice"].append(choice)
            step["beam_values"].append(beam["value"])
            step["clips"].append(
                np.asarray(frames_to_uint8(jnp.stack(clips))).reshape((A, D) + chosen.shape)
            )
        replaced = [False] * B
        if config.use_value and (t + 1) % config.replace_every == 0:
            beam_values = [beam["value"] for beam in beams]
            best = int(np.argmax(beam_values))
            worst = int(np.argmin(beam_values))
            if best != worst:
                beams[worst] = copy.deepcopy(beams[best])
                replaced[worst] = True
        step["replaced"] = replaced
        for k in tree:
            tree[k].append(np.asarray(step[k]))
    best = int(np.argmax([beam["value"] for beam in beams])) if config.use_value else 0
    beam = beams[best]
    return dict(
        video=np.concatenate([np.asarray(frames_to_uint8(image))[None]] + beam["frames"]),
        tokens=np.stack(beam["tokens"]),
        values=np.asarray(beam["values"], np.float32),
        best_beam=np.int32(best),
        path_beam=np.asarray(beam["path_beam"], np.int32),
        path_candidate=np.asarray(beam["path_candidate"], np.int32),
        initial_values=initial,
        tree={k: np.stack(v) for k, v in tree.items()},
    )


def plan_reference(bundle: Bundle, images, goals: Sequence[str], config: PlanConfig, rng) -> Plan:
    """Same contract as plan.search.plan, computed one candidate at a time."""
    images, goal_tokens = prepare_inputs(bundle, images, goals, config)
    keys = problem_keys(rng, images.shape[0])
    per_problem = [
        _plan_one(
            bundle, jnp.asarray(images[n]), jnp.asarray(goal_tokens[n : n + 1]), keys[n], config
        )
        for n in range(images.shape[0])
    ]
    raw = jax.tree.map(lambda *xs: np.stack(xs), *per_problem)
    if not config.keep_tree_clips:
        del raw["tree"]["clips"]
    return assemble_plan(raw, bundle.tokenizer, config.keep_tree_clips)
