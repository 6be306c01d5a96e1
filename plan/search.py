"""Algorithm 1 of Video Language Planning as one jitted XLA program.

Parallel hill climbing over B beams for H steps. Per step, for every problem n and beam b the VLM
policy proposes A text actions from the beam's last frame; the video model rolls out D clips per
action, all N * B * A * D clips in one batched call (chunked with `lax.map` only when
`max_candidates_per_call` asks); the VLM value scores every clip's last frame; clips whose value
jumps by more than the value clip over the beam's value are discarded (the clip is in clips of
progress, `plan.config.value_clip_in_steps` turns it into the value's steps to go over the
bundle's clip span; if all of a beam's clips are,
the smallest jump is kept and the step is marked forced); each beam appends its best clip; every
`replace_every` steps the worst beam becomes a copy of the best. The best-valued beam is returned.

Random keys (shared with plan/reference.py, which so returns the same plan for the same keys):
  problem n:            k_n = rng[n] if N keys are given, else split(rng, N)[n]
  step t:               k_nt = fold_in(k_n, t);  k_propose, k_video, k_pick = split(k_nt, 3)
  action (b, a):        split(k_propose, B * A)[b * A + a]
  clip (b, a, d):       split(k_video, B * A * D)[(b * A + a) * D + d]
  random clip of b:     split(k_pick, B)[b]   (use_value=False only)
Each model call sees one row with its own key (the batched program vmaps the models over rows), so
a candidate's sample depends on its key alone, never on its place in the batch.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from plan.config import PlanConfig, value_clip_in_steps
from vlp_jax.bundle import Bundle
from vlp_jax.sharding import DATA_AXIS, make_mesh


@dataclasses.dataclass
class Plan:
    """A video plan and its search tree (numpy arrays; strings in lists / object arrays).

    Shapes: N problems, H horizon steps, B beams, A text branch, D video branch, S clip length,
    La action tokens, image h x w with C channels (the bundle's; 3 per camera view)."""

    video: np.ndarray  # uint8 [N, 1 + H * S, h, w, C], first frame + the chosen beam's clips
    text: list[list[str]]  # N x H sub-plan of the chosen beam
    values: np.ndarray  # f32 [N, H], value of the chosen beam after each step (NaN without values)
    best_beam: np.ndarray  # int32 [N], the beam slot returned
    path_beam: np.ndarray  # int32 [N, H], beam slot whose candidate the plan took at each step
    path_candidate: np.ndarray  # int32 [N, H], that candidate's flat index a * D + d
    tree_action_tokens: np.ndarray  # int32 [N, H, B, A, La]
    tree_actions: np.ndarray  # object [N, H, B, A], decoded action text
    tree_values: np.ndarray  # f32 [N, H, B, A, D] (NaN without values)
    tree_kept: (
        np.ndarray
    )  # bool [N, H, B, A, D], eligible for selection (filter survivors, or forced)
    tree_discarded: np.ndarray  # bool [N, H, B, A, D], removed by the value-jump filter
    tree_forced: np.ndarray  # bool [N, H, B], every candidate discarded; smallest jump taken
    beam_choice: np.ndarray  # int32 [N, H, B], candidate a * D + d appended to each beam
    beam_values: np.ndarray  # f32 [N, H, B], beam values after appending, before replacement
    replaced: np.ndarray  # bool [N, H, B], beam overwritten by a copy of the best after step t
    initial_values: np.ndarray  # f32 [N], value of the first image (NaN without values)
    tree_clips: np.ndarray | None  # uint8 [N, H, B, A, D, S, h, w, C] when keep_tree_clips


def frames_to_uint8(frames: jax.Array) -> jax.Array:
    """f32 in [0, 1] -> uint8, rounding to nearest (same rule as vlp_jax.viz.to_uint8)."""
    return (jnp.clip(frames, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)


def problem_keys(rng, num_problems: int) -> jax.Array:
    """One key per problem: `rng` is a key (split N ways) or already N keys. Typed keys [N]."""
    if not jnp.issubdtype(jnp.asarray(rng).dtype, jax.dtypes.prng_key):
        raw = np.asarray(rng)
        if raw.dtype != np.uint32 or raw.ndim not in (1, 2) or raw.shape[-1] != 2:
            raise ValueError(
                f"rng must be a key (jax.random.key(seed)), {num_problems} keys, or raw uint32 "
                f"key data [2] / [{num_problems}, 2]; got {type(rng).__name__} {raw.dtype} of "
                f"shape {raw.shape}"
            )
        rng = jax.random.wrap_key_data(jnp.asarray(rng, jnp.uint32))
    if rng.ndim == 0:
        return jax.random.split(rng, num_problems)
    if rng.shape != (num_problems,):
        raise ValueError(f"rng must be one key or {num_problems} keys, got key shape {rng.shape}")
    return rng


def step_keys(problem_key: jax.Array, t, config: PlanConfig):
    """Keys of planning step t for one problem: propose [B, A], video [B, A, D], pick [B]."""
    b, a, d = config.beams, config.text_branch, config.video_branch
    k_propose, k_video, k_pick = jax.random.split(jax.random.fold_in(problem_key, t), 3)
    return (
        jax.random.split(k_propose, b * a).reshape(b, a),
        jax.random.split(k_video, b * a * d).reshape(b, a, d),
        jax.random.split(k_pick, b),
    )


def select(values: jax.Array, beam_value: jax.Array, value_clip_steps: float):
    """The value-jump filter and choice of Algorithm 1 for any leading batch shape [...].

    values [..., C] of a beam's C = A * D candidates, beam_value [...] the beam's current value,
    both in steps to go (negated). A candidate is discarded when values - beam_value >
    value_clip_steps. The choice is the first
    highest-valued survivor; with no survivor it is the first smallest jump (forced).
    Returns choice int32 [...], kept bool [..., C], discarded bool [..., C], forced bool [...]."""
    jump = values - beam_value[..., None]
    discarded = jump > value_clip_steps
    forced = jnp.all(discarded, axis=-1)
    best_kept = jnp.argmax(jnp.where(discarded, -jnp.inf, values), axis=-1)
    choice = jnp.where(forced, jnp.argmin(jump, axis=-1), best_kept).astype(jnp.int32)
    chosen = jax.nn.one_hot(choice, values.shape[-1], dtype=bool)
    kept = ~discarded | (forced[..., None] & chosen)
    return choice, kept, discarded, forced


def prepare_inputs(bundle: Bundle, images, goals: Sequence[str], config: PlanConfig):
    """Checks everything plan() receives. Returns images f32 [N, h, w, C] in [0, 1] and goal tokens
    int32 [N, Lg] as numpy arrays. Raises ValueError saying what was expected and what came."""
    if not isinstance(config, PlanConfig):
        raise ValueError(f"config must be a PlanConfig, got {type(config).__name__}")
    config.validate()
    if not isinstance(bundle, Bundle):
        raise ValueError(f"bundle must be a vlp_jax.bundle.Bundle, got {type(bundle).__name__}")
    bundle.validate(need_value=config.use_value)
    images = np.asarray(images)
    h, w, c = *bundle.image_shape, bundle.channels
    if images.ndim != 4 or images.shape[1:] != (h, w, c) or images.shape[0] < 1:
        raise ValueError(
            f"images must be [N, {h}, {w}, {c}] with N >= 1 problems (the bundle's image_shape "
            f"and channels), got {images.shape}"
        )
    if images.dtype == np.uint8:
        images = images.astype(np.float32) / 255.0
    elif images.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(images)) or images.min() < 0.0 or images.max() > 1.0:
            raise ValueError("float images must be finite and in [0, 1]")
        images = images.astype(np.float32)
    else:
        raise ValueError(f"images must be uint8 or float32 in [0, 1], got dtype {images.dtype}")
    if isinstance(goals, str) or not all(isinstance(g, str) for g in goals):
        raise ValueError(f"goals must be a list of strings, got {type(goals).__name__}")
    goals = list(goals)
    if len(goals) != images.shape[0]:
        raise ValueError(
            f"got {len(goals)} goals for {images.shape[0]} images (one goal per image)"
        )
    for i, g in enumerate(goals):
        if not g.strip():
            raise ValueError(f"goal {i} is empty; every problem needs a language goal")
    goal_tokens = np.asarray(bundle.tokenizer.encode(goals, bundle.goal_len), np.int32)
    if goal_tokens.shape != (len(goals), bundle.goal_len):
        raise ValueError(
            f"tokenizer.encode gave shape {goal_tokens.shape}, "
            f"expected {(len(goals), bundle.goal_len)}"
        )
    return images, goal_tokens


def _check_shape(name: str, array, expected: tuple):
    if tuple(array.shape) != tuple(expected):
        raise ValueError(f"{name} returned shape {tuple(array.shape)}, expected {tuple(expected)}")


def bundle_program(bundle: Bundle, config: PlanConfig, devices: tuple):
    """The jitted search (`_program`) of `bundle`'s models at `config`, its value clip in the
    bundle's steps to go, sharded over `devices`."""
    return _program(bundle.propose_fn, bundle.video_fn, bundle.value_fn, bundle.clip_len,
                    value_clip_in_steps(config, bundle), config, tuple(devices))


@functools.lru_cache(maxsize=32)
def _program(
    propose_fn, video_fn, value_fn, clip_len: int, value_clip_steps: float, config: PlanConfig,
    devices: tuple,
):
    """The whole search, jitted once per (models, value clip in steps to go, config, devices);
    jax.jit caches per shape."""
    B, A, D, H, S = config.beams, config.text_branch, config.video_branch, config.horizon, clip_len
    mesh = make_mesh(devices)

    def shard(x, chunked: bool = False):  # the flat candidate axis over the mesh's one axis
        spec = P(None, DATA_AXIS) if chunked else P(DATA_AXIS)
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    def propose_row(params, key, image, goal):  # image [h, w, C], goal [Lg] -> [La]
        out = propose_fn(params, key, image[None], goal[None], config.temperature)
        if out.ndim != 2 or out.shape[0] != 1:
            raise ValueError(f"propose_fn returned shape {out.shape}, expected [M, La]")
        return out[0].astype(jnp.int32)

    def video_row(params, key, first, action):  # first [h, w, C], action [La] -> [S, h, w, C]
        out = video_fn(params, key, first[None], action[None], config.ddim_steps, config.guidance)
        _check_shape("video_fn", out, (1, S) + first.shape)
        return out[0].astype(jnp.float32)

    def videos(params, keys, firsts, actions):  # keys [M], firsts [M, h, w, C], actions [M, La]
        m = firsts.shape[0]
        rows = jax.vmap(video_row, in_axes=(None, 0, 0, 0))
        chunk = config.max_candidates_per_call
        if chunk is None or chunk >= m:
            return shard(rows(params, shard(keys), shard(firsts), shard(actions)))
        num_chunks = -(-m // chunk)
        pad = jnp.minimum(jnp.arange(num_chunks * chunk), m - 1)  # repeat the last row as padding

        def chunked(x):
            return shard(x[pad].reshape((num_chunks, chunk) + x.shape[1:]), chunked=True)

        out = jax.lax.map(
            lambda c: shard(rows(params, *c)), (chunked(keys), chunked(firsts), chunked(actions))
        )
        return out.reshape((num_chunks * chunk,) + out.shape[2:])[:m]

    def values_of(params, images, goals):  # images [M, h, w, C], goals [M, Lg] -> [M]
        out = value_fn(params, shard(images), shard(goals))
        _check_shape("value_fn", out, images.shape[:1])
        return out.astype(jnp.float32)

    def program(params, images, goal_tokens, keys):
        # images [N, h, w, C] f32, goal_tokens [N, Lg] int32, keys [N]
        n = images.shape[0]
        lg = goal_tokens.shape[-1]
        frame = images.shape[1:]  # (h, w, C)
        if config.use_value:
            initial = values_of(params, images, goal_tokens)  # [N]
        else:
            initial = jnp.full((n,), jnp.nan, jnp.float32)
        la = jax.eval_shape(
            lambda: jax.vmap(propose_row, in_axes=(None, 0, 0, 0))(
                params, keys, images, goal_tokens
            )
        ).shape[-1]
        carry = dict(
            last=jnp.broadcast_to(images[:, None], (n, B) + frame),  # [N, B, h, w, C]
            value=jnp.broadcast_to(initial[:, None], (n, B)),  # [N, B]
            frames=jnp.zeros((n, B, H * S) + frame, jnp.uint8),  # [N, B, H*S, h, w, C]
            tokens=jnp.zeros((n, B, H, la), jnp.int32),  # [N, B, H, La]
            values=jnp.full((n, B, H), jnp.nan, jnp.float32),  # [N, B, H]
            path_beam=jnp.zeros((n, B, H), jnp.int32),  # [N, B, H]
            path_candidate=jnp.zeros((n, B, H), jnp.int32),  # [N, B, H]
        )

        def step(carry, t):
            k_propose, k_video, k_pick = jax.vmap(lambda k: step_keys(k, t, config))(keys)
            # k_propose [N, B, A], k_video [N, B, A, D], k_pick [N, B]
            goals_nba = jnp.broadcast_to(goal_tokens[:, None, None], (n, B, A, lg))
            images_nba = jnp.broadcast_to(carry["last"][:, :, None], (n, B, A) + frame)
            actions = jax.vmap(propose_row, in_axes=(None, 0, 0, 0))(
                params,
                shard(k_propose.reshape(-1)),
                shard(images_nba.reshape((-1,) + frame)),
                shard(goals_nba.reshape(-1, lg)),
            ).reshape(n, B, A, la)  # [N, B, A, La]
            firsts = jnp.broadcast_to(carry["last"][:, :, None, None], (n, B, A, D) + frame)
            actions_d = jnp.broadcast_to(actions[:, :, :, None], (n, B, A, D, la))
            clips = videos(
                params,
                k_video.reshape(-1),
                firsts.reshape((-1,) + frame),
                actions_d.reshape(-1, la),
            )  # [M = N*B*A*D, S, h, w, C]
            if config.use_value:
                goals_m = jnp.broadcast_to(goal_tokens[:, None, None, None], (n, B, A, D, lg))
                cand_values = values_of(params, clips[:, -1], goals_m.reshape(-1, lg))
                cand_values = cand_values.reshape(n, B, A * D)  # [N, B, A*D]
                choice, kept, discarded, forced = select(
                    cand_values, carry["value"], value_clip_steps
                )
            else:
                cand_values = jnp.full((n, B, A * D), jnp.nan, jnp.float32)
                pick = jax.vmap(jax.vmap(lambda k: jax.random.randint(k, (), 0, D)))(k_pick)
                choice = pick.astype(jnp.int32)  # the policy's first action (a = 0), a random clip
                kept = jnp.ones((n, B, A * D), bool)
                discarded = jnp.zeros((n, B, A * D), bool)
                forced = jnp.zeros((n, B), bool)
            clips = clips.reshape((n, B, A * D, S) + frame)  # [N, B, A*D, S, h, w, C]
            chosen = jnp.take_along_axis(clips, choice[:, :, None, None, None, None, None], 2)[
                :, :, 0
            ]
            chosen_action = jnp.take_along_axis(actions, (choice // D)[:, :, None, None], 2)[
                :, :, 0
            ]
            new_value = jnp.take_along_axis(cand_values, choice[:, :, None], 2)[:, :, 0]  # [N, B]
            beam_ids = jnp.broadcast_to(jnp.arange(B, dtype=jnp.int32), (n, B))
            carry = dict(
                last=chosen[:, :, -1],
                value=new_value,
                frames=jax.lax.dynamic_update_slice_in_dim(
                    carry["frames"], frames_to_uint8(chosen), t * S, axis=2
                ),
                tokens=carry["tokens"].at[:, :, t].set(chosen_action),
                values=carry["values"].at[:, :, t].set(new_value),
                path_beam=carry["path_beam"].at[:, :, t].set(beam_ids),
                path_candidate=carry["path_candidate"].at[:, :, t].set(choice),
            )
            beam_values = new_value
            # Replacement: after every replace_every-th step the worst beam copies the best.
            best = jnp.argmax(new_value, axis=1)  # [N]
            worst = jnp.argmin(new_value, axis=1)  # [N]
            due = config.use_value & ((t + 1) % config.replace_every == 0)
            replaced = jax.nn.one_hot(worst, B, dtype=bool) & (due & (best != worst))[:, None]
            source = jnp.where(replaced, best[:, None], beam_ids)  # [N, B]
            carry = jax.tree.map(
                lambda x: jnp.take_along_axis(x, source.reshape((n, B) + (1,) * (x.ndim - 2)), 1),
                carry,
            )
            tree = dict(
                actions=actions,
                values=cand_values.reshape(n, B, A, D),
                kept=kept.reshape(n, B, A, D),
                discarded=discarded.reshape(n, B, A, D),
                forced=forced,
                choice=choice,
                beam_values=beam_values,
                replaced=replaced,
            )
            if config.keep_tree_clips:
                tree["clips"] = frames_to_uint8(clips.reshape((n, B, A, D, S) + frame))
            # Per problem: did every clip and value of this step stay finite? [N]
            tree["finite_video"] = jnp.isfinite(clips).reshape(n, -1).all(axis=1)
            tree["finite_value"] = jnp.isfinite(cand_values).reshape(n, -1).all(axis=1)
            return carry, tree

        carry, tree = jax.lax.scan(step, carry, jnp.arange(H))
        tree = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), tree)  # [H, N, ...] -> [N, H, ...]
        if config.use_value:
            best = jnp.argmax(carry["value"], axis=1).astype(jnp.int32)  # [N]
        else:
            best = jnp.zeros((n,), jnp.int32)
        pick = lambda x: jnp.take_along_axis(x, best.reshape((n, 1) + (1,) * (x.ndim - 2)), 1)[:, 0]
        video = jnp.concatenate([frames_to_uint8(images)[:, None], pick(carry["frames"])], axis=1)
        finite = dict(video=tree.pop("finite_video").all(axis=1))  # [N]
        if config.use_value:
            finite["value"] = tree.pop("finite_value").all(axis=1) & jnp.isfinite(initial)
        else:
            tree.pop("finite_value")  # NaN by design: planning without values
        return dict(
            finite=finite,
            video=video,  # [N, 1 + H*S, h, w, C]
            tokens=pick(carry["tokens"]),  # [N, H, La]
            values=pick(carry["values"]),  # [N, H]
            best_beam=best,
            path_beam=pick(carry["path_beam"]),
            path_candidate=pick(carry["path_candidate"]),
            initial_values=initial,
            tree=tree,
        )

    # Inputs and outputs replicated on the mesh (params are placed there by place_params): left
    # to XLA, their shardings may split an axis in a way a 1-D mesh cannot name (e.g. 2 problems
    # over 2 x 4 devices), which jit rejects once an argument is on the mesh. Inside, the
    # candidate axis is sharded as before.
    replicated = NamedSharding(mesh, P())
    return jax.jit(program, in_shardings=replicated, out_shardings=replicated)


def assemble_plan(raw: dict, tokenizer, keep_tree_clips: bool) -> Plan:
    """Host side: numpy arrays of the program's outputs plus decoded text -> Plan."""
    raw = jax.tree.map(np.asarray, raw)
    tree = raw["tree"]
    n, h = raw["tokens"].shape[:2]
    text = tokenizer.decode(raw["tokens"].reshape(n * h, -1))
    actions = tree["actions"]  # [N, H, B, A, La]
    tree_text = tokenizer.decode(actions.reshape(-1, actions.shape[-1]))
    return Plan(
        video=raw["video"],
        text=[list(text[i * h : (i + 1) * h]) for i in range(n)],
        values=raw["values"].astype(np.float32),
        best_beam=raw["best_beam"].astype(np.int32),
        path_beam=raw["path_beam"].astype(np.int32),
        path_candidate=raw["path_candidate"].astype(np.int32),
        tree_action_tokens=actions.astype(np.int32),
        tree_actions=np.asarray(tree_text, dtype=object).reshape(actions.shape[:-1]),
        tree_values=tree["values"].astype(np.float32),
        tree_kept=tree["kept"].astype(bool),
        tree_discarded=tree["discarded"].astype(bool),
        tree_forced=tree["forced"].astype(bool),
        beam_choice=tree["choice"].astype(np.int32),
        beam_values=tree["beam_values"].astype(np.float32),
        replaced=tree["replaced"].astype(bool),
        initial_values=raw["initial_values"].astype(np.float32),
        tree_clips=tree["clips"] if keep_tree_clips else None,
    )


# The last params placed by `place_params`: (source leaves, treedef, devices, placed params).
_placed = None
_placed_lock = threading.Lock()


def place_params(params, devices: Sequence[jax.Device]):
    """`params` replicated on every device of the planner's mesh over `devices`.

    The program's inputs must sit on its mesh; a Bundle's params may sit anywhere (committed to
    one device, as `vlp_jax.checkpoint.restore_params` gives them, uncommitted, or already on
    the mesh, when this copies nothing). The last result is kept (as is its source) while the
    same params (the same jax.Array leaves) are planned with on the same devices, so repeated
    plan() calls copy them once. Leaves that are not jax.Arrays (numpy, which may change in
    place) are placed anew on every call.
    """
    global _placed
    devices = tuple(devices)
    leaves, treedef = jax.tree.flatten(params)
    cacheable = all(isinstance(x, jax.Array) for x in leaves)
    with _placed_lock:
        hit = _placed
    if (
        cacheable
        and hit is not None
        and hit[1] == treedef
        and hit[2] == devices
        and len(hit[0]) == len(leaves)
        and all(a is b for a, b in zip(hit[0], leaves, strict=True))
    ):
        return hit[3]
    placed = jax.device_put(params, NamedSharding(make_mesh(devices), P()))
    if cacheable:
        with _placed_lock:
            _placed = (leaves, treedef, devices, placed)
    return placed


def plan(
    bundle: Bundle,
    images,
    goals: Sequence[str],
    config: PlanConfig,
    rng,
    devices: Sequence[jax.Device] | None = None,
) -> Plan:
    """Plans for N problems at once: images [N, h, w, C] (uint8, or f32 in [0, 1]; C the bundle's
    channels), goals (N texts).

    `rng` is one key (split over the problems) or N keys, one per problem (then problem n's plan
    equals the plan of that problem alone with key rng[n]). The flat candidate axis is sharded over
    `devices` (default: every visible device), over which the bundle's params are replicated
    first, wherever they sit (see `place_params`). Returns the best-valued beam's Plan; raises
    FloatingPointError naming the model when a clip or value of the search went non-finite."""
    images, goal_tokens = prepare_inputs(bundle, images, goals, config)
    keys = problem_keys(rng, images.shape[0])
    devices = tuple(jax.devices() if devices is None else devices)
    program = bundle_program(bundle, config, devices)
    params = place_params(bundle.params, devices)
    raw = program(params, jnp.asarray(images), jnp.asarray(goal_tokens), keys)
    refuse_nonfinite(raw.pop("finite"))
    return assemble_plan(raw, bundle.tokenizer, config.keep_tree_clips)


# What each finiteness flag of the program watches, in the words of the error.
_WATCHED = {"video": "video model's clips", "value": "VLM value's values"}


def refuse_nonfinite(finite: dict) -> None:
    """Raises FloatingPointError naming the model whose output went NaN or inf, given the
    program's per-problem flags (name -> bool [N]); a plan made of such output is garbage."""
    for name in _WATCHED:  # the video model first: the value of a NaN clip is NaN too
        if name not in finite:
            continue
        bad = np.flatnonzero(~np.asarray(finite[name]))
        if bad.size:
            raise FloatingPointError(
                f"the {_WATCHED[name]} went non-finite (NaN or inf) for problem(s) "
                f"{bad[:5].tolist()}; its params may be damaged: reload or retrain that model"
            )
