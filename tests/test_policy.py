import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs as experiments
from vlp_jax.models import policy
from vlp_jax.text import Tokenizer

TEXTS = ["push the red star left", "move the blue cube up", "group the blocks by color"]


def make_batch(config, rng, b=4):
    h, w = config.image_size
    batch = {
        "image": jnp.asarray(rng.random((b, h, w, 3)), jnp.float32),  # [B, H, W, 3]
        # Metres; the last row exceeds action_scale and is clipped in the loss target.
        "action": jnp.asarray([[0.05, -0.02], [-0.08, 0.03], [0.0, 0.06], [0.2, -0.04]]),
    }
    for key in policy.option(config, "state_keys"):  # the tabletop's effector position, setpoint
        batch[key] = jnp.asarray(rng.uniform(0.15, 0.6, (b, 2)), jnp.float32)  # [B, 2]
    if config.kind == "language":
        tok = Tokenizer.build(TEXTS)
        config.vocab_size = tok.vocab_size
        batch["text"] = jnp.asarray(tok.encode([TEXTS[i % 3] for i in range(b)], config.text_len))
    else:
        batch["goal_image"] = jnp.asarray(rng.random((b, h, w, 3)), jnp.float32)
    return batch


# The registry model of each policy kind.
MODEL = {"goal": "goal_policy", "inverse": "inverse", "language": "lang_policy"}


def test_configs():
    for kind in policy.KINDS:
        sizes = {}
        for name in ("tiny", "small", "paper"):
            c = experiments.network(name, MODEL[kind])
            assert c.kind == kind
            shapes = jax.eval_shape(lambda c=c: policy.init(c, jax.random.key(0)))
            sizes[name] = sum(np.prod(x.shape) for x in jax.tree.leaves(shapes))
        assert sizes["tiny"] < sizes["small"] < sizes["paper"]
        assert sizes["tiny"] < 1e6
    bad = experiments.network("tiny", "goal_policy")
    bad.kind = "value"
    with pytest.raises(ValueError, match="unknown policy kind 'value'"):
        policy.required_keys(bad)


@pytest.mark.parametrize(
    "kind",  # the language policy is the slowest of the three to compile and overfit
    [pytest.param(k, marks=pytest.mark.slow) if k == "language" else k for k in policy.KINDS],
)
def test_overfit_and_act(kind, adam_on_one_batch):
    config = experiments.network("tiny", MODEL[kind])
    batch = make_batch(config, np.random.default_rng(0))
    cond = batch["text" if kind == "language" else "goal_image"]
    params = policy.init(config, jax.random.key(0))
    params, first, m = adam_on_one_batch(
        lambda p, rng: policy.loss(p, config, batch, rng), params, 80
    )
    assert m["loss"] < 0.2 * first["loss"]

    state = policy.stack_state(config, batch)
    u = jax.jit(lambda p, x, c, s: policy.act(p, config, x, c, s))(
        params, batch["image"], cond, state
    )
    assert u.shape == (4, 2) and u.dtype == jnp.float32
    assert (jnp.abs(u) <= config.action_scale).all()  # tanh-bounded, in metres
    target = jnp.clip(batch["action"], -config.action_scale, config.action_scale)
    assert jnp.abs(u - target).max() < 0.03


def test_bad_inputs_raise():
    config = experiments.network("tiny", "goal_policy")
    batch = make_batch(config, np.random.default_rng(0))
    x, goal = batch["image"], batch["goal_image"]
    state = policy.stack_state(config, batch)
    key = jax.random.key(0)
    params = jax.eval_shape(lambda: policy.init(config, key))
    cases = [
        (lambda: policy.act(params, config, (x * 255).astype(jnp.uint8), goal, state), "uint8"),
        (lambda: policy.act(params, config, x, goal[:, :, :20], state), "goal_image"),
        (lambda: policy.act(params, config, x[0], goal, state), "shape"),
        (lambda: policy.act(params, config, x[:2], goal, state[:2]), "batch sizes"),
        (lambda: policy.act(params, config, x, goal), r"state: expected \[B, 4\]"),
        (lambda: policy.act(params, config, x, goal, state[:, :3]), r"state: expected \[B, 4\]"),
        (
            lambda: policy.stack_state(config, {"effector_translation": state[:, :2]}),
            "missing \\['effector_target'\\]",
        ),
        (
            lambda: policy.loss(params, config, {"image": x, "action": batch["action"]}, key),
            "lacks",
        ),
        (
            lambda: policy.loss(params, config, {**batch, "action": batch["action"][:, :1]}, key),
            "action",
        ),
    ]
    lang = experiments.network("tiny", "lang_policy")
    cases.append((lambda: policy.act(params, lang, x, goal, state), "int32"))
    relative = experiments.network("tiny", "goal_policy")
    relative.action_relative, relative.action_dim = True, 14
    cases.append((lambda: policy.init(relative, key), "action_relative needs a state"))
    for fn, message in cases:
        with pytest.raises(ValueError, match=message):
            fn()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["goal", "language"])
def test_a_four_view_bimanual_policy(kind):
    """The bimanual scene: 12-channel observations and goal images (4 views), 14-dim actions."""
    config = experiments.network("aloha_tiny", MODEL[kind])
    assert (config.channels, config.action_dim, config.state_dim) == (12, 14, 28)
    assert config.action_relative
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.random((2, 24, 40, 12)), jnp.float32)  # [B, H, W, 12]
    if kind == "language":
        tok = Tokenizer.build(TEXTS)
        config.vocab_size = tok.vocab_size
        cond = jnp.asarray(tok.encode(TEXTS[:2], config.text_len))  # [B, L]
        batch = {"image": x, "text": cond}
    else:
        cond = jnp.asarray(rng.random((2, 24, 40, 12)), jnp.float32)  # [B, H, W, 12]
        batch = {"image": x, "goal_image": cond}
    batch["action"] = jnp.asarray(rng.uniform(-0.2, 0.2, (2, 14)), jnp.float32)  # [B, 14]
    batch["joints"] = jnp.asarray(rng.uniform(-1.0, 1.0, (2, 14)), jnp.float32)  # [B, 14]
    batch["joint_targets"] = batch["joints"] + 0.01  # the targets in force, [B, 14]
    params = policy.init(config, jax.random.key(0))
    value, metrics = jax.jit(lambda p: policy.loss(p, config, batch, jax.random.key(1)))(params)
    assert value.shape == () and np.isfinite(value) and np.isfinite(metrics["action_mae_m"])
    state = policy.stack_state(config, batch)  # [B, 28]: targets in force, then joints
    u = jax.jit(lambda p, x, c, s: policy.act(p, config, x, c, s))(params, x, cond, state)
    # Joint targets are offsets from the targets in force, at most action_scale away.
    held = batch["joint_targets"]
    assert u.shape == (2, 14) and (jnp.abs(u - held) <= config.action_scale + 1e-6).all()
    # The head's zero keeps the targets in force (the arm's setpoint).
    zero = _zero_head(params)
    np.testing.assert_allclose(policy.act(zero, config, x, cond, state), held, atol=1e-6)
    with pytest.raises(ValueError, match=r"image: expected shape \[B, 24, 40, 12\]"):
        policy.act(params, config, x[..., :3], cond, state)


def _zero_head(params):
    """params with the last Dense layer (the action head) zeroed."""
    last = max((k for k in params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    return {**params, last: jax.tree.map(jnp.zeros_like, params[last])}


@pytest.mark.slow
def test_keypoint_policy_reads_where_things_are(adam_on_one_batch):
    """A dot in the observation and another in the goal image, anywhere on the 24 x 40 frame: the
    action is the normalised offset between them (as far as 30 px). The keypoint network fits it
    on one batch; the first network (conv_pool: 7x7 receptive field, global average pool) cannot
    see offsets past a few pixels, and fits it far worse in the same steps."""
    rng = np.random.default_rng(0)
    b, h, w = 32, 24, 40
    pos = rng.integers(0, (h, w), size=(2, b, 2))  # [obs/goal, B, (row, col)]
    images = np.zeros((2, b, h, w, 3), np.float32)
    for k in range(2):
        images[k, np.arange(b), pos[k, :, 0], pos[k, :, 1]] = 1.0
    offset = (pos[1] - pos[0]) / np.array([h, w], np.float32)  # [B, 2], within (-1, 1)
    losses = {}
    for arch in ("keypoints", "conv_pool"):
        config = experiments.network("tiny", "goal_policy")
        config.arch, config.state_keys, config.state_dim = arch, (), 0
        config.action_scale = 1.0
        batch = {"image": jnp.asarray(images[0]), "goal_image": jnp.asarray(images[1]),
                 "action": jnp.asarray(offset)}
        params = policy.init(config, jax.random.key(0))
        _, first, m = adam_on_one_batch(
            lambda p, r, c=config, b=batch: policy.loss(p, c, b, r), params, 150
        )
        losses[arch] = (float(first["loss"]), float(m["loss"]))
    assert losses["keypoints"][1] < 0.1 * losses["keypoints"][0], losses
    assert losses["keypoints"][1] < 0.25 * losses["conv_pool"][1], losses


@pytest.mark.slow
def test_auxiliary_head_learns_where_things_are_and_leaves_act_alone(adam_on_one_batch):
    """With aux_keys and the trainer's aux_mean / aux_std, a second head regresses the state of
    the observation and the goal frame (standardised) beside the action; act is unchanged in
    signature and output shape, a wrong-width target is refused, and without aux_mean the network
    has no such head."""
    config = experiments.network("tiny", "goal_policy")
    assert not policy.option(config, "aux_keys")  # the tabletop ships without (configs/common.py)
    assert policy.aux_dim(config) == 0
    config.aux_keys = ("effector_translation", "block_poses")  # the ablation's setting
    plain = policy.init(config, jax.random.key(0))
    assert not any(k.startswith("aux_") for k in plain)  # not measured yet: no head
    rng = np.random.default_rng(0)
    batch = make_batch(config, rng)
    widths = {"effector_translation": 2, "block_poses": 24}
    states = {f: {k: rng.normal(size=(4, w)).astype(np.float32) for k, w in widths.items()}
              for f in policy.aux_frames(config)}
    target = policy.aux_targets(config, states)  # [4, 2 * 26]
    assert target.shape == (4, 52)
    config.aux_mean = [float(v) for v in target.mean(0)]
    config.aux_std = [float(v) + 1e-3 for v in target.std(0)]
    batch["aux_target"] = jnp.asarray(target)
    params = policy.init(config, jax.random.key(0))
    assert {"aux_hidden", "aux_out"} <= set(params)
    params, first, m = adam_on_one_batch(
        lambda p, r: policy.loss(p, config, batch, r), params, 80
    )
    assert m["aux_mse"] < 0.2 * first["aux_mse"], (first, m)
    assert float(m["loss"]) == pytest.approx(float(m["action_mse"] + m["aux_mse"]), rel=1e-5)
    u = policy.act(params, config, batch["image"], batch["goal_image"],
                   policy.stack_state(config, batch))
    assert u.shape == (4, 2)
    with pytest.raises(ValueError, match="aux_target: expected"):
        policy.loss(params, config, {**batch, "aux_target": batch["aux_target"][:, :3]},
                    jax.random.key(0))


@pytest.mark.slow
def test_an_action_chunk_overfits_in_order_and_act_keeps_its_first_action(adam_on_one_batch):
    """chunk = k: the head predicts k actions [B, k, A] in order (ACT's action chunk); act still
    returns one action per example (the chunk's first), act_chunk all k; a one-action target, a
    chunk on the conv_pool network and a chunk below 1 are refused."""
    config = experiments.network("tiny", "inverse")
    config.chunk = 3
    rng = np.random.default_rng(0)
    batch = make_batch(config, rng)
    steps = jnp.asarray([1.0, -0.5, 0.25])[None, :, None]  # the k actions differ in sign and size
    batch["action"] = jnp.clip(batch["action"][:, None, :] * steps, -0.09, 0.09)  # [4, 3, 2]
    assert policy.action_shape(config) == (3, 2)
    params = policy.init(config, jax.random.key(0))
    params, first, m = adam_on_one_batch(
        lambda p, r: policy.loss(p, config, batch, r), params, 80
    )
    assert m["loss"] < 0.1 * first["loss"], (first, m)
    state = policy.stack_state(config, batch)
    chunk = policy.act_chunk(params, config, batch["image"], batch["goal_image"], state)
    assert chunk.shape == (4, 3, 2)
    np.testing.assert_allclose(chunk, batch["action"], atol=0.02)  # each action in its place
    one = policy.act(params, config, batch["image"], batch["goal_image"], state)
    np.testing.assert_allclose(one, chunk[:, 0], rtol=1e-6)
    with pytest.raises(ValueError, match=r"action: expected \[B, 3, 2\]"):
        policy.loss(params, config, {**batch, "action": batch["action"][:, 0]}, jax.random.key(0))
    old = experiments.network("tiny", "inverse")
    old.arch, old.chunk = "conv_pool", 3
    with pytest.raises(ValueError, match="chunk > 1 needs arch='keypoints'"):
        policy.init(old, jax.random.key(0))
    config.chunk = 0
    with pytest.raises(ValueError, match="chunk must be an int >= 1"):
        policy.init(config, jax.random.key(0))
