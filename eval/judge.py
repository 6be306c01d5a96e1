"""The automatic video-plan judge: a state probe reads block positions off a frame and decides
whether the frame is a valid board at all; a plan succeeds when one of its valid frames satisfies
the goal by the probed positions.

This replaces the paper's human raters for Table 1 (video-plan accuracy). The probe (`ProbeNet`)
finds each block as a keypoint: full-resolution convs give one heatmap per block, and the block's
position is the soft-argmax of its heatmap over the pixel centres' board coordinates; a validity
head reads the keypoints' heatmap statistics and how close each keypoint is to the nearest other.
It is trained on frames rendered by the environment's own renderer: random layouts
(`envs.tabletop.env.sample_layout`) mixed, block by block, with layouts that solve a task (blocks on
the centre line, pairs side by side, blocks in a corner), so the probe sees solved, partly solved
and unsolved boards. No dataset is needed.

Why a validity head: a position regressor always answers 8 positions, so an empty board or the
average of many boards (which a diffusion model can produce) got probed positions that solved the
task. The validity head is trained on clean frames (lightly blurred and noised, as a good sample
of a video model is) against the degenerate kinds in `DEGENERATE`: blank boards (no blocks, or a
constant colour), blurred boards (Gaussian blur of 1.5 px or more), averaged boards (the mean of 3
to 64 boards), mixed boards (two boards blended), noisy boards (Gaussian noise of 0.15 or more),
partly erased boards (1 to 7 blocks removed or faded to under 40%) and faded frames (the whole
board blended toward an empty board or a flat colour). Training draws erased boards more often,
half of them with a single block removed (the hardest kind); the held-out report draws every kind
and every count evenly. A frame is valid when the head's probability exceeds `VALID_THRESHOLD`.

    python -m eval.judge --out results/judge.npz --steps 3000 --batch 64   (make judge)
        trains, validates and saves the judge; writes results/judge.json: success agreement with
        ground truth on held-out clean frames, the share of clean frames accepted, and per
        degenerate kind the share accepted as valid (the false-positive rate).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import time
import zipfile
import zlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util
from tqdm import tqdm

from envs.tabletop import constants as C
from envs.tabletop import expert as E
from envs.tabletop import tasks as T
from envs.tabletop.env import sample_layout
from envs.tabletop.render import pixel_centres, render
from vlp_jax import checks, errors, files, hardware

_CENTRE = np.array(C.BOARD_CENTER, np.float32)
_HALF = np.array([(C.X_MAX - C.X_MIN) / 2, (C.Y_MAX - C.Y_MIN) / 2], np.float32)

# Frame kinds: index 0 is a clean (valid) board, the others are the degenerate kinds.
DEGENERATE = ("blank", "blurred", "averaged", "mixed", "noisy", "erased", "faded")
KINDS = ("clean",) + DEGENERATE
VALID_THRESHOLD = 0.5
# The training mix: erased boards drawn this many times as often as each other degenerate kind,
# and this share of them with exactly one block removed.
_TRAIN_KIND_WEIGHT = {"erased": 3.0}
_TRAIN_ONE_REMOVED = 0.5
_FORMAT = 3  # saved-judge format: 1 had no validity head, 2 regressed positions from a dense layer


class ProbeNet(nn.Module):
    """f32 images [M, H, W, 3] in [0, 1] -> (positions [M, 8, 2] in board units (-1..1 over the
    board's extent), validity logits [M]).

    Keypoints by spatial soft-argmax: full-resolution (dilated) convs give one heatmap per block;
    a block's position is the expectation of its heatmap's softmax over the pixel centres' board
    coordinates (exact for the orthographic camera), so it is translation-equivariant and resolves
    a fraction of a pixel. The validity head reads, per block, the distance to the nearest other
    keypoint (a missing block's heatmap lands on its same-coloured twin), the heatmap's peak,
    log-sum-exp and spread (a faded block has a weak peak, a ghosted one a wide spread) beside the
    pooled features."""

    width: int = 32

    @nn.compact
    def __call__(self, images):
        m, h, w, _ = images.shape
        x = images * 2.0 - 1.0
        for dilation in (1, 1, 2, 2):
            x = nn.relu(nn.Conv(self.width, (3, 3), kernel_dilation=dilation)(x))
        heat = nn.Conv(C.NUM_BLOCKS, (1, 1), name="heatmaps")(x).reshape(m, h * w, C.NUM_BLOCKS)
        grid = (pixel_centres(h, w, 1).reshape(h * w, 2) - _CENTRE) / _HALF  # [P, 2]
        prob = jax.nn.softmax(heat, axis=1)  # [M, P, 8]
        positions = jnp.einsum("mpk,pc->mkc", prob, grid)
        offsets = grid[None, :, None] - positions[:, None]  # [M, P, 8, 2]
        spread = jnp.einsum("mpk,mpk->mk", prob, jnp.sum(offsets**2, -1))
        # Blocks cannot overlap, so two keypoints close together mean one block is missing (its
        # heatmap found the block of the same colour) or ghosted: each block's nearest other one.
        gap = jnp.linalg.norm(positions[:, :, None] - positions[:, None] + 1e-6, axis=-1)
        gap = jnp.min(gap + 10.0 * jnp.eye(C.NUM_BLOCKS), axis=-1)  # [M, 8], board units
        features = jnp.concatenate(
            [
                gap,
                heat.max(axis=1),
                jax.scipy.special.logsumexp(heat, axis=1) - np.log(h * w),
                jnp.sqrt(spread + 1e-6),
                x.mean(axis=(1, 2)),
                x.max(axis=(1, 2)),
            ],
            -1,
        )
        hidden = nn.relu(nn.Dense(2 * self.width)(features))
        validity = nn.Dense(1, name="validity")(hidden)[:, 0]
        return positions, validity


class StateProbe:
    """A trained judge: `predict(images uint8 [M, H, W, 3]) -> block (x, y) [M, 8, 2] metres`,
    `validity(images) -> probability [M]` that a frame is a valid board with 8 distinguishable
    blocks."""

    def __init__(self, params, image_shape=(24, 40), width: int = 32):
        self.params, self.image_shape, self.width = params, tuple(image_shape), int(width)
        net = ProbeNet(self.width)
        self._apply = jax.jit(lambda p, x: net.apply({"params": p}, x))

    def _outputs(self, images):
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[1:] != self.image_shape + (3,):
            raise ValueError(
                f"the probe reads [M, {self.image_shape[0]}, {self.image_shape[1]}, 3] frames, "
                f"got {images.shape}"
            )
        x = jnp.asarray(images, jnp.float32) / (255.0 if images.dtype == np.uint8 else 1.0)
        positions, logits = self._apply(self.params, x)
        return np.asarray(positions) * _HALF + _CENTRE, np.asarray(jax.nn.sigmoid(logits))

    def digest(self) -> str:
        """16 hex digits of a hash over the params and settings: a retrained judge gives another,
        so plan verdicts stored under the old one are not reused."""
        h = hashlib.sha256(repr((self.image_shape, self.width, _FORMAT)).encode())
        for path, leaf in jax.tree_util.tree_leaves_with_path(self.params):
            array = np.asarray(leaf)
            h.update(f"{jax.tree_util.keystr(path)} {array.dtype} {array.shape}".encode())
            h.update(np.ascontiguousarray(array).tobytes())
        return h.hexdigest()[:16]

    def predict(self, images) -> np.ndarray:
        return self._outputs(images)[0]

    def validity(self, images) -> np.ndarray:
        return self._outputs(images)[1]

    def read(self, images) -> tuple[np.ndarray, np.ndarray]:
        """(positions [M, 8, 2] metres, valid bool [M]) in one pass."""
        positions, p = self._outputs(images)
        return positions, p > VALID_THRESHOLD

    def save(self, path: str) -> str:
        """Writes params and settings to one .npz file; returns the path."""
        flat = traverse_util.flatten_dict(jax.device_get(self.params), sep="/")
        meta = json.dumps(
            {"image_shape": list(self.image_shape), "width": self.width, "format": _FORMAT}
        )
        # Atomic: a probe killed mid-save would otherwise be loaded, torn, by the next run.
        with files.open_atomic(path, "wb") as f:
            np.savez(f, __meta__=np.array(meta), **{k: np.asarray(v) for k, v in flat.items()})
        return path

    @classmethod
    def load(cls, path: str) -> StateProbe:
        if not os.path.exists(path):
            raise FileNotFoundError(f"no judge at {path}; train one with python -m eval.judge")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["__meta__"]))
                flat = {k: jnp.asarray(data[k]) for k in data.files if k != "__meta__"}
        except (OSError, KeyError, ValueError, EOFError, zlib.error, zipfile.BadZipFile) as e:
            raise ValueError(
                f"the judge at {path} is corrupt or unreadable ({type(e).__name__}: {e}); "
                f"retrain it with python -m eval.judge"
            ) from e
        version = meta.get("format", 1)
        if version != _FORMAT:
            what = "has no validity head" if version == 1 else "is an older architecture"
            raise ValueError(
                f"the judge at {path} {what} (format {version}, this code reads {_FORMAT}); "
                f"retrain it with python -m eval.judge"
            )
        params = traverse_util.unflatten_dict(flat, sep="/")
        return cls(params, meta["image_shape"], meta["width"])


# ---------------------------------------------------------------- training frames


def _solved_layout(rng, task_id, argument, random_xy):
    """Block (x, y) [8, 2] that solve task `task_id` (argument: the area for move_to_area)."""
    k_perm, k_jit, k_dir, k_dist, k_line = jax.random.split(rng, 5)
    jitter = jax.random.uniform(k_jit, (C.NUM_BLOCKS, 2), minval=-0.006, maxval=0.006)
    slots = E._area_slots(argument)[jax.random.permutation(k_perm, 12)[: C.NUM_BLOCKS]]
    area = slots + jitter
    line_y = jnp.asarray(E.LINE_SLOTS_Y)[jax.random.permutation(k_perm, C.NUM_BLOCKS)]
    line_x = T.LINE_X + jax.random.uniform(k_line, (C.NUM_BLOCKS,), minval=-0.045, maxval=0.045)
    line = jnp.stack([line_x, line_y], -1) + jitter * jnp.array([0.0, 1.0])
    anchors = random_xy[::2]  # [4, 2]: one block of each colour stays where it was drawn
    angle = jax.random.uniform(k_dir, (len(C.COLORS),), minval=-np.pi, maxval=np.pi)
    dist = jax.random.uniform(k_dist, (len(C.COLORS),), minval=0.062, maxval=0.095)
    partners = anchors + dist[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)
    lo = jnp.array([C.X_MIN, C.Y_MIN]) + C.BLOCK_RADIUS
    hi = jnp.array([C.X_MAX, C.Y_MAX]) - C.BLOCK_RADIUS
    group = jnp.stack([anchors, jnp.clip(partners, lo, hi)], 1).reshape(C.NUM_BLOCKS, 2)
    return jnp.stack([area, group, line])[task_id]


def _layout(rng):
    """A board to render: block poses [8, 3], pusher [2], and the task id and argument its solved
    blocks were drawn for."""
    k_layout, k_task, k_arg, k_solved, k_kind, k_share, k_mask = jax.random.split(rng, 7)
    poses, pusher = sample_layout(k_layout)
    task_id = jax.random.randint(k_task, (), 0, len(T.TASKS))
    argument = jnp.where(task_id == 0, jax.random.randint(k_arg, (), 0, len(T.AREAS)), 0)
    solved = _solved_layout(k_solved, task_id, argument, poses[:, :2])
    # A frame puts a share of its blocks where the solved layout has them: none (30% of frames),
    # all (30%), or a uniform share, so unsolved, solved and partly solved boards all appear.
    kind = jax.random.uniform(k_kind)
    share = jnp.where(kind < 0.3, 0.0, jnp.where(kind > 0.7, 1.0, jax.random.uniform(k_share)))
    keep = jax.random.uniform(k_mask, (C.NUM_BLOCKS,)) < share
    xy = jnp.where(keep[:, None], solved, poses[:, :2])
    poses = jnp.concatenate([xy, poses[:, 2:]], -1)
    return poses, pusher, task_id.astype(jnp.int32), argument.astype(jnp.int32)


def _one_frame(rng, image_shape, supersample):
    poses, pusher, task_id, argument = _layout(rng)
    image = render(
        poses, pusher, height=image_shape[0], width=image_shape[1], supersample=supersample
    )
    return image, poses, task_id, argument


@functools.partial(jax.jit, static_argnames=("num", "image_shape", "supersample"))
def sample_frames(rng, num: int, image_shape=(24, 40), supersample: int = 2):
    """Rendered frames with their truth: images uint8 [num, H, W, 3], poses [num, 8, 3], and the
    task id and argument each frame's solved blocks were drawn for (int32 [num] each)."""
    return jax.vmap(lambda k: _one_frame(k, image_shape, supersample))(jax.random.split(rng, num))


# Blocks moved this far (metres) leave the rendered view.
_OFF_BOARD = jnp.array([10.0, 10.0, 0.0], jnp.float32)


def board_renders(rng, image_shape, supersample, one_removed: float = 0.0):
    """One board rendered clean, with 1 to 7 of its blocks removed (uniformly many; exactly one
    with probability `one_removed`), and with none of them."""
    k_layout, k_count, k_perm, k_one = jax.random.split(rng, 4)
    poses, pusher, task_id, argument = _layout(k_layout)
    count = jax.random.randint(k_count, (), 1, C.NUM_BLOCKS)
    count = jnp.where(jax.random.uniform(k_one) < one_removed, 1, count)
    removed = jax.random.permutation(k_perm, C.NUM_BLOCKS) < count
    draw = lambda p: render(
        p, pusher, height=image_shape[0], width=image_shape[1], supersample=supersample
    )
    erased = jnp.where(removed[:, None], poses + _OFF_BOARD, poses)
    return draw(poses), draw(erased), draw(poses + _OFF_BOARD), poses, task_id, argument


def _blur(images, sigma, radius: int = 6):
    """Separable Gaussian blur of f32 [M, H, W, 3] with a per-frame sigma [M] in pixels."""
    _, h, w, _ = images.shape
    t = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    k = jnp.exp(-(t**2) / (2 * sigma[:, None] ** 2))
    k = k / k.sum(-1, keepdims=True)  # [M, 2r + 1]
    pad = jnp.pad(images, ((0, 0), (radius, radius), (radius, radius), (0, 0)), mode="edge")
    rows = sum(k[:, j, None, None, None] * pad[:, j : j + h] for j in range(2 * radius + 1))
    return sum(k[:, j, None, None, None] * rows[:, :, j : j + w] for j in range(2 * radius + 1))


def degrade(rng, clean, erased, blank, kinds):
    """Frames of the given kinds (int [M], indices into KINDS) from the clean renders of M boards,
    the same boards with some blocks removed, and the empty boards (all f32 [M, H, W, 3] in
    [0, 1]); returns f32 [M, H, W, 3] in [0, 1], quantised to 8 bits as a plan's frames are.

    "clean" frames get a light blur and light noise, as a good sample of a video model has; the
    degenerate kinds are described in the module docstring."""
    m = clean.shape[0]
    keys = iter(jax.random.split(rng, 16))
    u = lambda lo, hi, shape=(m,): jax.random.uniform(next(keys), shape, minval=lo, maxval=hi)
    at = lambda x: x[:, None, None, None]  # [M] -> [M, 1, 1, 1]
    noise = lambda: jax.random.normal(next(keys), clean.shape)
    flat = u(0.0, 1.0, (m, 1, 1, 3)) * jnp.ones_like(clean)
    light = clean + at(u(0.0, 1.0)) * (_blur(clean, u(0.3, 0.7)) - clean)
    light = light + at(u(0.0, 0.02)) * noise()
    blank_frame = jnp.where(at(u(0.0, 1.0) < 0.7), blank, flat)
    blurred = _blur(clean, u(1.5, 4.0))
    # The mean of n boards, n log-uniform in [3, 64] (at most M): a random n-subset per frame.
    n_lo, n_hi = min(3, m), min(64, m)
    n = jnp.clip(jnp.floor(jnp.exp(u(np.log(n_lo), np.log(n_hi + 1)))), n_lo, n_hi)
    rank = jnp.argsort(jnp.argsort(u(0.0, 1.0, (m, m)), -1), -1)
    weights = (rank < n[:, None]) / n[:, None]  # [M, M], rows sum to 1
    averaged = jnp.einsum("ij,jhwc->ihwc", weights, clean)
    alpha = at(u(0.3, 0.7))
    mixed = alpha * clean + (1 - alpha) * jnp.roll(clean, 1, axis=0)
    noisy = clean + at(u(0.15, 0.5)) * noise()
    erased_frame = clean + at(u(0.6, 1.0)) * (erased - clean)
    fade_to = jnp.where(at(u(0.0, 1.0) < 0.5), blank, flat)
    faded = fade_to + at(u(0.1, 0.6)) * (clean - fade_to)
    stack = jnp.stack(
        [light, blank_frame, blurred, averaged, mixed, noisy, erased_frame, faded]
    )  # [len(KINDS), M, H, W, 3], in KINDS order
    out = stack[kinds, jnp.arange(m)]
    return jnp.round(jnp.clip(out, 0.0, 1.0) * 255.0) / 255.0


@functools.partial(
    jax.jit, static_argnames=("num", "image_shape", "supersample", "clean_share", "train")
)
def _judge_frames(rng, kind, num, image_shape, supersample, clean_share, train):
    k_boards, k_kind, k_pick, k_degrade = jax.random.split(rng, 4)
    one_removed = _TRAIN_ONE_REMOVED if train else 0.0
    renders = jax.vmap(lambda k: board_renders(k, image_shape, supersample, one_removed))(
        jax.random.split(k_boards, num)
    )
    clean, erased, blank = (r.astype(jnp.float32) / 255.0 for r in renders[:3])
    weights = np.array([_TRAIN_KIND_WEIGHT.get(k, 1.0) if train else 1.0 for k in DEGENERATE])
    degenerate = 1 + jax.random.choice(k_pick, len(DEGENERATE), (num,), p=weights / weights.sum())
    drawn = jnp.where(jax.random.uniform(k_kind, (num,)) < clean_share, 0, degenerate)
    kinds = jnp.where(kind < 0, drawn, kind).astype(jnp.int32)
    images = degrade(k_degrade, clean, erased, blank, kinds)
    return images, renders[3], renders[4], renders[5], kinds


def sample_judge_frames(
    rng,
    num: int,
    image_shape=(24, 40),
    supersample: int = 2,
    kind: str | None = None,
    clean_share: float = 0.5,
    train: bool = False,
):
    """Frames for training and testing the judge: images f32 [num, H, W, 3] in [0, 1], poses
    [num, 8, 3], task id and argument (int32 [num]) of each frame's board, and its kind (int32
    [num], index into KINDS; 0 = clean, the only valid kind). kind=None draws clean frames with
    probability `clean_share` and the degenerate kinds evenly otherwise; a name gives only that
    kind. Jit-able in rng (one compilation serves every kind). `train` draws the training mix:
    erased boards more often, and half of them with one block removed (the hardest case: a
    single missing block); held-out validation uses the even mix."""
    if kind is not None and kind not in KINDS:
        raise ValueError(f"unknown frame kind {kind!r}; known: {', '.join(KINDS)}")
    index = -1 if kind is None else KINDS.index(kind)
    return _judge_frames(
        rng, jnp.int32(index), num, tuple(image_shape), supersample, float(clean_share), train
    )


def train_probe(
    rng,
    steps: int,
    batch: int = 64,
    image_shape=(24, 40),
    width: int = 32,
    lr: float = 1e-3,
    validity_weight: float = 0.1,
    progress: bool = False,
) -> StateProbe:
    """Trains the judge for `steps` Adam steps on fresh frames from `sample_judge_frames` (cosine-
    decayed learning rate): mean squared position error in board units on the clean frames plus
    `validity_weight` times the validity head's binary cross-entropy on all frames."""
    image_shape = tuple(image_shape)
    net = ProbeNet(width)
    k_init, k_data = jax.random.split(rng)
    h, w = image_shape
    params = net.init(k_init, jnp.zeros((1, h, w, 3)))["params"]
    tx = optax.adam(optax.cosine_decay_schedule(lr, max(steps, 1)))
    opt = tx.init(params)

    @jax.jit
    def update(params, opt, key):
        images, poses, _, _, kinds = sample_judge_frames(key, batch, image_shape, train=True)
        target = (poses[..., :2] - _CENTRE) / _HALF
        valid = (kinds == 0).astype(jnp.float32)

        def loss(p):
            pred, logits = net.apply({"params": p}, images)
            position = jnp.sum(valid * jnp.mean((pred - target) ** 2, axis=(1, 2)))
            position = position / jnp.maximum(valid.sum(), 1.0)
            validity = optax.sigmoid_binary_cross_entropy(logits, valid).mean()
            return position + validity_weight * validity

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, value

    for step in tqdm(range(steps), desc="judge", disable=not progress):
        params, opt, _ = update(params, opt, jax.random.fold_in(k_data, step))
    return StateProbe(params, image_shape, width)


def _passes(task_id, argument, xy, valid):
    """Per frame: valid and the task solved by the probed positions xy [M, 8, 2]."""
    poses = np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,), np.float32)], -1)
    return np.asarray(valid) & np.asarray(T.score(task_id, argument, poses)[1])


def validate(probe, rng, num: int = 1024) -> dict:
    """On `num` held-out rendered frames (clean, as the environment renders them): mean position
    error (metres, per block); the share of frames where the judge's success (valid and solved by
    probed poses) equals success by true poses, for the task each frame was drawn for; the same
    agreement for the positions alone, and reward agreement; the share of clean frames accepted
    as valid, rendered and lightly blurred/noised. For each degenerate kind, on `num` frames: the
    share accepted as valid (the false-positive rate) and the share that would pass a plan."""
    k_clean, k_kinds = jax.random.split(rng)
    images, poses, task_id, argument = jax.device_get(
        sample_frames(k_clean, num, probe.image_shape)
    )
    probed, valid = probe.read(images)  # [num, 8, 2], [num]
    error = np.linalg.norm(probed - poses[..., :2], axis=-1)
    true_r, true_s = (np.asarray(x) for x in T.score(task_id, argument, poses))
    probed_poses = np.concatenate([probed, poses[..., 2:]], -1)
    probe_r, probe_s = (np.asarray(x) for x in T.score(task_id, argument, probed_poses))
    metrics = {
        "frames": num,
        "position_error_m": float(error.mean()),
        "success_agreement": float(np.mean(true_s == (probe_s & valid))),
        "position_success_agreement": float(np.mean(true_s == probe_s)),
        "true_success_share": float(np.mean(true_s)),
        "reward_agreement": float(np.mean(np.abs(true_r - probe_r) < 1e-3)),
        "clean_accepted": float(np.mean(valid)),
    }
    per_kind = {}
    for i, kind in enumerate(KINDS):
        frames, _, t_id, arg, _ = jax.device_get(
            sample_judge_frames(jax.random.fold_in(k_kinds, i), num, probe.image_shape, kind=kind)
        )
        xy, ok = probe.read(frames)
        per_kind[kind] = {
            "accepted": float(np.mean(ok)),
            "passes": float(np.mean(_passes(t_id, arg, xy, ok))),
        }
    metrics["clean_augmented_accepted"] = per_kind.pop("clean")["accepted"]
    metrics["false_positive_rate"] = {k: v["accepted"] for k, v in per_kind.items()}
    metrics["degenerate_passes"] = {k: v["passes"] for k, v in per_kind.items()}
    return metrics


def judge_frames(probe, frames, task_id, argument) -> np.ndarray:
    """bool [M]: each frame (uint8 [M, h, w, 3]) is valid and satisfies the goal by the probed
    block positions; task_id and argument one or [M]."""
    xy, valid = probe.read(frames)
    return _passes(task_id, argument, xy, valid)


def judge_plan(probe, plan_video, task_id, argument):
    """True when a valid frame of a video plan satisfies the goal by the probed block positions.

    plan_video uint8 [T, h, w, 3] (-> bool) or [N, T, h, w, 3] (-> bool [N]); task_id a task name
    or index; argument the goal's argument (the area index for move_to_area), one or [N]."""
    video = np.asarray(plan_video)
    single = video.ndim == 4
    if single:
        video = video[None]
    if video.ndim != 5 or video.shape[-1] != 3:
        raise ValueError(f"plan_video must be [T, h, w, 3] or [N, T, h, w, 3], got {video.shape}")
    task_id = T.task_index(task_id) if isinstance(task_id, str) else int(task_id)
    if not 0 <= task_id < len(T.TASKS):
        raise ValueError(f"task id {task_id} out of range [0, {len(T.TASKS)})")
    n, t = video.shape[:2]
    argument = np.broadcast_to(np.asarray(argument, np.int32), (n,))
    ok = judge_frames(
        probe, video.reshape((n * t,) + video.shape[2:]), task_id, np.repeat(argument, t)
    )
    result = ok.reshape(n, t).any(axis=1)
    return bool(result[0]) if single else result


def train_and_report(
    out: str,
    steps: int,
    batch: int = 64,
    seed: int = 0,
    image_shape=(24, 40),
    validation_frames: int = 2048,
    progress: bool = True,
) -> tuple[StateProbe, dict]:
    """Trains the judge, validates it on held-out frames, saves it to `out` (.npz) and its report
    beside it (same stem, .json); returns both."""
    k_train, k_val = jax.random.split(jax.random.PRNGKey(seed))
    start = time.perf_counter()
    probe = train_probe(k_train, steps, batch, image_shape, progress=progress)
    train_s = time.perf_counter() - start
    metrics = validate(probe, k_val, validation_frames)
    probe.save(out)
    report = dict(
        metrics,
        valid_threshold=VALID_THRESHOLD,
        steps=steps,
        batch=batch,
        seed=seed,
        image_shape=list(image_shape),
        train_s=round(train_s, 1),
        hardware=hardware.describe(),
        judge=os.path.basename(out),
        command=f"python -m eval.judge --out {out} --steps {steps} --batch {batch} "
        f"--seed {seed} --image-shape {image_shape[0]}x{image_shape[1]}",
    )
    files.save_json(os.path.splitext(out)[0] + ".json", report, indent=2)
    return probe, report


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m eval.judge", description="Train, validate and save the plan judge."
    )
    parser.add_argument(
        "--out", default="workdirs/judge/judge.npz",
        help="report: same stem, .json (default %(default)s, not the shipped results/judge.npz)",
    )
    parser.add_argument("--steps", type=checks.positive_int, default=3000)
    parser.add_argument("--batch", type=checks.positive_int, default=64)
    parser.add_argument("--seed", type=checks.seed, default=0)
    parser.add_argument("--validation-frames", type=checks.positive_int, default=2048)
    parser.add_argument(
        "--image-shape", default="24x40", help="HxW of the bundle's frames (default 24x40)"
    )
    args = parser.parse_args(argv)
    try:
        shape = tuple(int(s) for s in args.image_shape.lower().split("x"))
    except ValueError:
        shape = ()
    if len(shape) != 2 or min(shape) < 1:
        raise ValueError(f"--image-shape must be HxW (e.g. 24x40), got {args.image_shape!r}")
    _, report = train_and_report(
        args.out, args.steps, args.batch, args.seed, shape, args.validation_frames
    )
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    errors.run_main(main, prog="python -m eval.judge")
