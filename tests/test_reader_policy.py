"""The read-then-act policy ("reader" arch): its keypoint reader finds the scene's objects where
the camera draws them, its head acts from the readings, and the loop keeps a frozen reader as it
was while the head trains."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

import configs as experiments
from configs import common
from envs.tabletop import constants as C
from envs.tabletop.env import sample_layout
from envs.tabletop.render import pixel_centres, render
from train import loop
from vlp_jax.models import policy


def reader_config(kind="goal"):
    c = experiments.network("tiny", {"goal": "goal_policy", "inverse": "inverse"}[kind])
    c.arch, c.reader_extent = "reader", tuple(C.IMAGE_EXTENT)
    if kind == "goal":
        c.state_keys = ("effector_translation", "effector_target", "goal_steps")
        c.state_dim, c.goal_steps = 5, True
    return c


def rendered(rng, n):
    """n rendered boards uint8 [n, 24, 40, 3] and the truth the reader is trained on [n, 9, 2]
    (the 8 blocks, then the pusher)."""
    poses, pusher = jax.vmap(sample_layout)(jax.random.split(rng, n))
    images = render(poses, pusher, height=24, width=40, supersample=2)
    truth = np.concatenate([np.asarray(poses)[:, :, :2], np.asarray(pusher)[:, None]], axis=1)
    return np.asarray(images), truth.astype(np.float32)


def test_the_readers_pixel_grid_is_the_cameras():
    np.testing.assert_allclose(
        policy.reader_grid(24, 40, C.IMAGE_EXTENT), pixel_centres(24, 40, 1), atol=1e-6
    )
    with pytest.raises(ValueError, match="reader_extent must be"):
        policy.reader_grid(24, 40, (0.1, 0.2))


@pytest.mark.slow
def test_the_reader_learns_where_the_blocks_and_the_pusher_are(adam_on_one_batch):
    config = reader_config()
    reader = policy.Reader(9, 16, tuple(C.IMAGE_EXTENT))
    params = reader.init(jax.random.key(0), jnp.zeros((1, 24, 40, 3)))["params"]
    train_images, train_truth = rendered(jax.random.key(1), 256)
    test_images, test_truth = rendered(jax.random.key(2), 128)
    images, truth = jnp.asarray(train_images / 255.0, jnp.float32), jnp.asarray(train_truth)

    def loss(p, rng):
        i = jax.random.randint(rng, (32,), 0, 256)
        batch = {"image": images[i], "target": truth[i]}
        return policy.reader_loss(p, config, batch)

    params, first, last = adam_on_one_batch(loss, params, 400)
    pred = np.asarray(policy.read({"reader": params}, config, test_images / 255.0))
    error = np.linalg.norm(pred - test_truth, axis=-1)  # [128, 9] metres
    # The trivial reader: every object at its mean training position.
    baseline = np.linalg.norm(train_truth.mean(0) - test_truth, axis=-1)
    assert last["position_error_m"] < 0.5 * first["position_error_m"]
    assert error[:, :8].mean() < 0.35 * baseline[:, :8].mean(), (error.mean(0), baseline.mean(0))
    assert error[:, 8].mean() < 0.6 * baseline[:, 8].mean(), (error.mean(0), baseline.mean(0))


@pytest.mark.slow
def test_the_reader_learns_how_the_blocks_are_turned(adam_on_one_batch):
    config = reader_config()
    config.reader_yaw, config.reader_yaw_orders = 1.0, common.TABLETOP_READER_YAW_ORDERS
    poses, pusher = jax.vmap(sample_layout)(jax.random.split(jax.random.key(5), 256))
    images = jnp.asarray(render(poses, pusher, height=24, width=40, supersample=2) / 255.0,
                         jnp.float32)
    states = {"block_poses": np.asarray(poses), "effector_translation": np.asarray(pusher)}
    heading, mask = policy.reader_headings(config, states)
    # A cube's target turns four times as fast as its yaw, a moon's as fast; the pusher has none.
    yaw = np.asarray(poses)[:, :, 2]
    np.testing.assert_allclose(heading[:, 1], np.stack([np.cos(yaw[:, 1]), np.sin(yaw[:, 1])], -1),
                               atol=1e-5)
    np.testing.assert_allclose(heading[:, 0, 0], np.cos(4 * yaw[:, 0]), atol=1e-5)
    np.testing.assert_array_equal(mask, [1] * 8 + [0])
    truth = jnp.asarray(policy.reader_targets(config, states))
    heading_j = jnp.asarray(heading)
    reader = policy.reader_module(config)
    params = reader.init(jax.random.key(0), jnp.zeros((1, 24, 40, 3)))["params"]
    assert "heading_kernel" in params

    def loss(p, rng):
        i = jax.random.randint(rng, (32,), 0, 256)
        return policy.reader_loss(p, config, {
            "image": images[i], "target": truth[i], "heading": heading_j[i],
            "heading_mask": jnp.broadcast_to(mask, (32, 9))})

    params, first, _ = adam_on_one_batch(loss, params, 600)
    # It starts predicting no heading at all, which scores 0.5; it reads some off the pixels
    # (measured on all 256 boards, not on the last step's 32, whose draw is noisy).
    assert first["heading_mse"] == pytest.approx(0.5, abs=1e-3)
    _, last = policy.reader_loss(params, config, {
        "image": images, "target": truth, "heading": heading_j,
        "heading_mask": jnp.broadcast_to(mask, (256, 9))})
    assert last["heading_mse"] < 0.6 * first["heading_mse"], (first, last)  # 0.25 at 600 steps
    bad = reader_config()
    bad.reader_yaw, bad.reader_yaw_orders = 0.1, (1, 4)
    with pytest.raises(ValueError, match="one int >= 0 per point"):
        policy.init(bad, jax.random.key(0))
    bad.reader_yaw = -1.0
    with pytest.raises(ValueError, match="reader_yaw must be a finite number >= 0"):
        policy.init(bad, jax.random.key(0))


@pytest.mark.slow
def test_the_head_acts_from_readings_as_act_does_from_images(adam_on_one_batch):
    config = reader_config()
    rng = np.random.default_rng(0)
    images, _ = rendered(jax.random.key(3), 4)
    goals, _ = rendered(jax.random.key(4), 4)
    image, goal = jnp.asarray(images / 255.0, jnp.float32), jnp.asarray(goals / 255.0, jnp.float32)
    params = policy.init(config, jax.random.key(0))
    points = jnp.stack([policy.read(params, config, image), policy.read(params, config, goal)], 1)
    state = {"effector_translation": rng.uniform(0.2, 0.5, (4, 2)).astype(np.float32),
             "effector_target": rng.uniform(0.2, 0.5, (4, 2)).astype(np.float32),
             "goal_steps": np.array([5, 4, 2, 1], np.float32)}
    batch = {"points": points, "action": jnp.asarray([[0.03, -0.02], [-0.04, 0.01],
                                                      [0.0, 0.03], [0.02, 0.02]]), **state}
    params, first, last = adam_on_one_batch(
        lambda p, r: policy.head_loss(p, config, batch, r), params, 150
    )
    assert last["loss"] < 0.05 * first["loss"]
    u = policy.act(params, config, image, goal, policy.stack_state(config, state))
    assert u.shape == (4, 2)
    np.testing.assert_allclose(u, batch["action"], atol=0.01)
    # The steps left to the goal frame are an input: other steps, another action.
    later = dict(state, goal_steps=np.array([1, 1, 5, 5], np.float32))
    assert not np.allclose(u, policy.act(params, config, image, goal,
                                         policy.stack_state(config, later)))


def test_bad_reader_settings_are_refused_in_one_line():
    images = jnp.zeros((1, 24, 40, 3))
    bad = reader_config()
    bad.state_keys = ("goal_steps", "effector_translation", "effector_target")
    with pytest.raises(ValueError, match="'goal_steps' as the last of state_keys"):
        policy.init(bad, jax.random.key(0))
    bad = reader_config()
    bad.reader_extent = (0.3, 0.3, 0.1, -0.1)
    with pytest.raises(ValueError, match="two distinct values per axis"):
        policy.init(bad, jax.random.key(0))
    bad = reader_config("inverse")
    bad.goal_steps, bad.state_keys, bad.state_dim = True, ("goal_steps",), 1
    with pytest.raises(ValueError, match="goal_steps is for the goal kind"):
        policy.act(None, bad, images, images, jnp.zeros((1, 1)))
    config = reader_config()
    config.reader_targets = ("block_poses",)
    with pytest.raises(ValueError, match="hold 8 objects but the reader has reader_points=9"):
        policy.reader_targets(config, {"block_poses": np.zeros((2, 8, 3))})


def test_a_frozen_subtree_keeps_its_values_while_the_rest_trains():
    cfg = ml_collections.ConfigDict(dict(lr=1e-2, warmup_steps=0, num_steps=10, grad_clip=1.0,
                                         weight_decay=0.1, frozen=("reader",)))
    tx, _ = loop.make_optimizer(cfg)
    params = {"reader": {"w": jnp.ones(3)}, "head": {"w": jnp.ones(3)}}
    state = tx.init(params)
    grads = {"reader": {"w": jnp.ones(3)}, "head": {"w": jnp.ones(3)}}
    for _ in range(3):
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
    np.testing.assert_array_equal(params["reader"]["w"], jnp.ones(3))  # no step, no decay
    assert (params["head"]["w"] < 1.0).all()
    cfg.frozen = ("nothing",)
    tx, _ = loop.make_optimizer(cfg)
    with pytest.raises(ValueError, match=r"config.frozen names \['nothing'\]"):
        tx.init(params)


def value_reader_config():
    """The kitchen's read-then-act goal policy at the tiny sizes: a value reader of the joints."""
    c = experiments.network("aloha_tiny", "goal_policy")
    for key in ("aux_keys", "aux_weight", "aux_mean", "aux_std"):
        if key in c:
            del c[key]
    c.arch, c.reader_values, c.reader_points, c.reader_width = "reader", ("joints",), 4, 8
    c.reader_mean, c.reader_std = (0.0,) * 4, (1.0,) * 4
    c.state_keys, c.state_dim = ("joint_targets", "joints", "goal_steps"), 29
    c.goal_steps, c.goal_steps_scale = True, 3
    return c


def dots(rng, n):
    """n four-view frames uint8 [n, 24, 40, 12], a dot in the first and the third view, and the
    values they encode [n, 4]: each dot's row and column in [-1, 1]."""
    pos = rng.integers(0, (24, 40), size=(n, 2, 2))  # [n, dot, (row, col)]
    images = np.zeros((n, 24, 40, 12), np.uint8)
    for k, view in enumerate((0, 2)):
        images[np.arange(n), pos[:, k, 0], pos[:, k, 1], 3 * view:3 * view + 3] = 255
    values = (pos / np.array([23, 39]) * 2 - 1).reshape(n, 4).astype(np.float32)
    return images, values


@pytest.mark.slow
def test_a_value_reader_reads_numbers_off_where_things_are_in_each_view(adam_on_one_batch):
    """`reader_values` (the kitchen: its joints): a ValueReader learns values that are where a
    dot lies in one view or another, well past the training mean's error; the policy built on it
    reads both frames and its head's zero holds the targets in force."""
    config = value_reader_config()
    rng = np.random.default_rng(0)
    train_images, train_values = dots(rng, 256)
    test_images, test_values = dots(rng, 128)
    reader = policy.reader_module(config)
    assert isinstance(reader, policy.ValueReader)
    params = reader.init(jax.random.key(0), jnp.zeros((1, 24, 40, 12)))["params"]
    images = jnp.asarray(train_images / 255.0, jnp.float32)
    targets = jnp.asarray(train_values)

    def loss(p, rng):
        i = jax.random.randint(rng, (32,), 0, 256)
        return policy.reader_loss(p, config, {"image": images[i], "target": targets[i]})

    params, first, last = adam_on_one_batch(loss, params, 300)
    pred = np.asarray(policy.read({"reader": params}, config, test_images / 255.0))
    error = np.abs(pred - test_values).mean()
    baseline = np.abs(train_values.mean(0) - test_values).mean()
    assert last["value_mae"] < 0.5 * first["value_mae"]
    assert error < 0.3 * baseline, (error, baseline)
    # The policy: init, act from both frames and the state; the head's zero holds the targets.
    full = policy.init(config, jax.random.key(1))
    state = {"joint_targets": np.full((2, 14), 0.1, np.float32),
             "joints": np.full((2, 14), 0.12, np.float32), "goal_steps": np.full(2, 3.0)}
    s = policy.stack_state(config, state)
    x = jnp.asarray(test_images[:2] / 255.0, jnp.float32)
    u = policy.act(full, config, x, x[::-1], s)
    assert u.shape == (2, 14) and (jnp.abs(u - 0.1) <= config.action_scale + 1e-6).all()
    np.testing.assert_allclose(policy.act(_zero_last_dense(full), config, x, x[::-1], s), 0.1,
                               atol=1e-6)
    bad = value_reader_config()
    bad.reader_std = (1.0, 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="reader_mean and reader_std of one length, std > 0"):
        policy.init(bad, jax.random.key(0))


def _zero_last_dense(params):
    last = max((k for k in params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    return {**params, last: jax.tree.map(jnp.zeros_like, params[last])}


@pytest.mark.slow
def test_a_pair_reader_reads_how_far_things_move_between_the_frames(adam_on_one_batch):
    """`reader_pair`: the reader sees the observation and the goal frame together and reads the
    change of the values between them (a dot moved by up to 10 pixels in two views), well past
    predicting no change; the policy built on it reads the pair once and its head's zero holds
    the targets."""
    config = value_reader_config()
    config.reader_pair = True
    rng = np.random.default_rng(0)

    def blobs(pos):  # 3x3 dots: the reader's first conv halves the resolution
        images = np.zeros((len(pos), 24, 40, 12), np.uint8)
        for k, view in enumerate((0, 2)):
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    r, c = np.clip(pos[:, k, 0] + dr, 0, 23), np.clip(pos[:, k, 1] + dc, 0, 39)
                    images[np.arange(len(pos)), r, c, 3 * view:3 * view + 3] = 255
        return images

    def pairs(n):
        pos = rng.integers(0, (24, 40), size=(n, 2, 2))  # [n, dot, (row, col)]
        moved = np.clip(pos + rng.integers(-10, 11, size=(n, 2, 2)), 0, [23, 39])
        change = ((moved - pos) / np.array([23, 39]) * 2).reshape(n, 4).astype(np.float32)
        return np.concatenate([blobs(pos), blobs(moved)], -1), change

    train_images, train_change = pairs(256)
    test_images, test_change = pairs(128)
    config.reader_std = tuple(float(v) for v in train_change.std(0))
    reader = policy.reader_module(config)
    assert reader.pair
    params = reader.init(jax.random.key(0), jnp.zeros((1, 24, 40, 24)))["params"]
    images, targets = jnp.asarray(train_images / 255.0, jnp.float32), jnp.asarray(train_change)

    def loss(p, rng):
        i = jax.random.randint(rng, (32,), 0, 256)
        return policy.reader_loss(p, config, {"image": images[i], "target": targets[i]})

    params, first, last = adam_on_one_batch(loss, params, 300)
    pred = np.asarray(reader.apply({"params": params}, test_images / 255.0)) * np.asarray(
        config.reader_std)
    error, no_change = np.abs(pred - test_change).mean(), np.abs(test_change).mean()
    assert error < 0.6 * no_change, (error, no_change)
    full = policy.init(config, jax.random.key(1))
    x = jnp.asarray(test_images[:2, ..., :12] / 255.0, jnp.float32)
    g = jnp.asarray(test_images[:2, ..., 12:] / 255.0, jnp.float32)
    state = {"joint_targets": np.full((2, 14), 0.1, np.float32),
             "joints": np.full((2, 14), 0.12, np.float32), "goal_steps": np.full(2, 3.0)}
    s = policy.stack_state(config, state)
    assert policy.act(full, config, x, g, s).shape == (2, 14)
    np.testing.assert_allclose(policy.act(_zero_last_dense(full), config, x, g, s), 0.1, atol=1e-6)
    language = value_reader_config()
    language.kind, language.reader_pair = "language", True
    with pytest.raises(ValueError, match="reader_pair reads an observation and a goal frame"):
        policy.check_reader(language)
