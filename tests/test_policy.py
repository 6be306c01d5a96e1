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

    u = jax.jit(lambda p, x, c: policy.act(p, config, x, c))(params, batch["image"], cond)
    assert u.shape == (4, 2) and u.dtype == jnp.float32
    assert (jnp.abs(u) <= config.action_scale).all()  # tanh-bounded, in metres
    target = jnp.clip(batch["action"], -config.action_scale, config.action_scale)
    assert jnp.abs(u - target).max() < 0.03


def test_bad_inputs_raise():
    config = experiments.network("tiny", "goal_policy")
    batch = make_batch(config, np.random.default_rng(0))
    x, goal = batch["image"], batch["goal_image"]
    key = jax.random.key(0)
    params = jax.eval_shape(lambda: policy.init(config, key))
    cases = [
        (lambda: policy.act(params, config, (x * 255).astype(jnp.uint8), goal), "uint8"),
        (lambda: policy.act(params, config, x, goal[:, :, :20]), "goal_image"),
        (lambda: policy.act(params, config, x[0], goal), "shape"),
        (lambda: policy.act(params, config, x[:2], goal), "batch sizes"),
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
    cases.append((lambda: policy.act(params, lang, x, goal), "int32"))
    for fn, message in cases:
        with pytest.raises(ValueError, match=message):
            fn()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["goal", "language"])
def test_a_four_view_bimanual_policy(kind):
    """The bimanual scene: 12-channel observations and goal images (4 views), 14-dim actions."""
    config = experiments.network("tiny", MODEL[kind])
    config.channels, config.action_dim = 12, 14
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
    params = policy.init(config, jax.random.key(0))
    value, metrics = jax.jit(lambda p: policy.loss(p, config, batch, jax.random.key(1)))(params)
    assert value.shape == () and np.isfinite(value) and np.isfinite(metrics["action_mae_m"])
    u = jax.jit(lambda p, x, c: policy.act(p, config, x, c))(params, x, cond)
    assert u.shape == (2, 14) and (jnp.abs(u) <= config.action_scale).all()
    with pytest.raises(ValueError, match=r"image: expected shape \[B, 24, 40, 12\]"):
        policy.act(params, config, x[..., :3], cond)
