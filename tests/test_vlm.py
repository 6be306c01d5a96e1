import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs as experiments
from vlp_jax import bundle
from vlp_jax.models import layers, video, vlm
from vlp_jax.text import BOS, EOS, PAD, Tokenizer

GOALS = ["group the blocks by color", "put the blocks in a line", "move blocks to the top left"]
ACTIONS = [
    "push the red star left",
    "move the blue cube up",
    "push the green moon to the yellow star",
    "slide the red cube down",
]


@pytest.fixture(scope="module")
def tok():
    return Tokenizer.build(GOALS + ACTIONS)


@pytest.fixture(scope="module")
def config(tok):
    c = experiments.network("tiny", "vlm")
    c.vocab_size = tok.vocab_size
    return c


@pytest.fixture(scope="module")
def batch(tok, config):
    rng = np.random.default_rng(0)
    b = 4
    h, w = config.image_size
    return {
        "image": jnp.asarray(rng.random((b, h, w, 3)), jnp.float32),  # [B, H, W, 3]
        "goal": jnp.asarray(tok.encode([GOALS[i % 3] for i in range(b)], config.goal_len)),
        "action_text": jnp.asarray(tok.encode(ACTIONS, config.action_len)),  # [B, La]
        "steps_to_go": jnp.asarray([5.0, 40.0, 80.0, 20.0]),
    }


@pytest.fixture(scope="module")
def params(config):
    return vlm.init(config, jax.random.key(0))


@pytest.fixture(scope="module")
def sampler(config):
    return jax.jit(
        lambda p, r, x, g, t: vlm.sample_actions(p, config, r, x, g, t, config.action_len)
    )


@pytest.fixture(scope="module")
def value_fn(config):
    return jax.jit(lambda p, x, g: vlm.predict_steps_to_go(p, config, x, g))


def test_configs():
    sizes = {}
    for name in ("tiny", "small", "paper"):
        c = experiments.network(name, "vlm")
        shapes = jax.eval_shape(lambda c=c: vlm.init(c, jax.random.key(0)))
        sizes[name] = sum(np.prod(x.shape) for x in jax.tree.leaves(shapes))
    assert sizes["tiny"] < 1e6 < sizes["small"] < sizes["paper"]


def test_text_encoder_masks_padding():
    enc = layers.TextEncoder(vocab_size=20, width=16, depth=2, heads=2, max_len=10)
    short = jnp.array([[BOS, 5, 6, EOS]], jnp.int32)
    padded = jnp.array([[BOS, 5, 6, EOS, PAD, PAD]], jnp.int32)
    p = jax.jit(enc.init)(jax.random.key(0), padded)
    apply = jax.jit(enc.apply)
    emb_short, _ = apply(p, short)
    emb_padded, mask = apply(p, padded)
    assert emb_padded.shape == (1, 6, 16)
    np.testing.assert_array_equal(mask, [[True, True, True, True, False, False]])
    # PAD keys are masked, so appending PAD leaves the real tokens' embeddings unchanged.
    np.testing.assert_allclose(emb_padded[:, :4], emb_short, atol=1e-5)
    with pytest.raises(ValueError, match="max_len"):
        apply(p, jnp.ones((1, 11), jnp.int32))


@pytest.mark.parametrize("size,stages,grid", [((24, 40), (8, 16), 60), ((48, 80), (8, 8, 16), 60)])
def test_image_encoder_shapes(size, stages, grid):
    enc = layers.ImageEncoder(width=16, stage_channels=stages)
    x = jnp.zeros((2, *size, 3), jnp.float32)
    tokens, pooled = jax.eval_shape(lambda: enc.apply(enc.init(jax.random.key(0), x), x))
    assert tokens.shape == (2, grid, 16) and pooled.shape == (2, 16)
    with pytest.raises(ValueError, match="float"):
        jax.eval_shape(enc.init, jax.random.key(0), jnp.zeros((2, *size, 3), jnp.uint8))


def test_loss_and_value_shapes(params, config, batch, value_fn):
    value, metrics = jax.jit(lambda p: vlm.loss(p, config, batch, jax.random.key(1), False))(params)
    assert value.shape == () and np.isfinite(value)
    assert {"text_loss", "value_loss", "value_mae_steps"} <= set(metrics)
    steps = value_fn(params, batch["image"], batch["goal"])
    assert steps.shape == (4,) and steps.dtype == jnp.float32


def test_sampler_layout_determinism_and_temperature(params, config, batch, sampler):
    x, g = batch["image"], batch["goal"]
    a = sampler(params, jax.random.key(1), x, g, 1.0)
    assert a.shape == (4, config.action_len) and a.dtype == jnp.int32
    a = np.asarray(a)
    assert (a[:, 0] == BOS).all()
    assert ((a == EOS).sum(axis=1) == 1).all()  # every row ends exactly once
    after = np.cumsum(a == EOS, axis=1) - (a == EOS) > 0
    words = a[:, 1:][~after[:, 1:] & (a[:, 1:] != EOS)]
    assert (a[after] == PAD).all() and (words > 3).all()  # no PAD/BOS/UNK inside a sentence
    np.testing.assert_array_equal(sampler(params, jax.random.key(1), x, g, 1.0), a)
    assert not np.array_equal(sampler(params, jax.random.key(2), x, g, 1.0), a)
    greedy = sampler(params, jax.random.key(1), x, g, 0.0)
    np.testing.assert_array_equal(sampler(params, jax.random.key(2), x, g, 0.0), greedy)


@pytest.mark.slow
def test_overfit_tiny_batch(params, config, batch, sampler, value_fn, adam_on_one_batch):
    p, first, m = adam_on_one_batch(lambda p, rng: vlm.loss(p, config, batch, rng), params, 50)
    assert m["text_loss"] < 0.25 * first["text_loss"]
    assert m["value_loss"] < 0.25 * first["value_loss"]
    greedy = sampler(p, jax.random.key(0), batch["image"], batch["goal"], 0.0)
    assert vlm.token_accuracy(greedy, batch["action_text"]) > 0.9
    steps = value_fn(p, batch["image"], batch["goal"])
    assert vlm.value_mae(steps, batch["steps_to_go"]) < 10.0


def test_metrics():
    labels = np.array([[BOS, 5, 6, EOS, PAD], [BOS, 7, EOS, PAD, PAD]])
    same_but_junk = np.array([[BOS, 5, 6, EOS, 9, 9], [BOS, 7, EOS, PAD, 4, 4]])
    assert vlm.exact_match(same_but_junk, labels) == 1.0
    one_wrong = np.array([[BOS, 5, 8, EOS], [BOS, 7, EOS, PAD]])
    assert vlm.exact_match(one_wrong, labels) == 0.5
    assert np.isclose(vlm.token_accuracy(one_wrong, labels), 4 / 5)
    assert vlm.value_mae(jnp.array([1.0, 5.0]), jnp.array([2.0, 2.0])) == 2.0
    with pytest.raises(ValueError):
        vlm.exact_match(labels[:1], labels)


def test_bad_inputs_raise(params, config, batch):
    x, g = batch["image"], batch["goal"]
    key = jax.random.key(0)
    cases = [
        (lambda: vlm.predict_steps_to_go(params, config, (x * 255).astype(jnp.uint8), g), "uint8"),
        (lambda: vlm.predict_steps_to_go(params, config, x[0], g), "shape"),
        (lambda: vlm.predict_steps_to_go(params, config, x[:, :12], g), "shape"),
        (lambda: vlm.predict_steps_to_go(params, config, x, g.astype(jnp.float32)), "int32"),
        (lambda: vlm.predict_steps_to_go(params, config, x[:2], g), "batch sizes"),
        (lambda: vlm.predict_steps_to_go(params, config, x, jnp.ones((4, 40), jnp.int32)), "<="),
        (lambda: vlm.sample_actions(params, config, key, x, g, 0.0, 99), "max_len"),
        (lambda: vlm.loss(params, config, {"image": x, "goal": g}, key), "lacks"),
    ]
    for fn, message in cases:
        with pytest.raises(ValueError, match=message):
            fn()


def test_flops_per_sample(config):
    assert vlm.flops_per_sample(config, "value", batch_size=2) > 1e5
    with pytest.raises(ValueError, match="mode"):
        vlm.flops_per_sample(config, "decode")


@pytest.mark.slow
def test_the_bundle_hands_the_vlm_the_views_it_reads(tok):
    """A 4-view frame has 12 channels (top, front, left wrist, right wrist); the VLM reads the
    first 6, the top and front views: the bundle's policy and value are the VLM's on those
    channels, whatever the wrist views hold."""
    key = jax.random.key(0)
    config = experiments.network("tiny", "vlm")
    config.vocab_size, config.channels = tok.vocab_size, 6
    video_config = experiments.network("tiny", "video")
    video_config.text.vocab_size, video_config.channels = tok.vocab_size, 12
    params = vlm.init(config, key)
    video_params = jax.eval_shape(lambda: video.init(video_config, key))  # shapes only
    b = bundle.from_models(params, config, video_params, video_config, tok)
    assert b.channels == 12 and b.image_shape == (24, 40)
    vlm_params = {"vlm": b.params["vlm"]}  # all that propose_fn and value_fn read
    rng = np.random.default_rng(0)
    frames = jnp.asarray(rng.random((3, 24, 40, 12)), jnp.float32)  # [M, H, W, 12]
    other_wrists = frames.at[..., 6:].set(jnp.asarray(rng.random((3, 24, 40, 6)), jnp.float32))
    goal = jnp.asarray(tok.encode(GOALS, config.goal_len))
    value_fn = jax.jit(b.value_fn)
    value = value_fn(vlm_params, frames, goal)
    steps = jax.jit(lambda p, x, g: vlm.predict_steps_to_go(p, config, x, g))
    np.testing.assert_allclose(value, -steps(params, frames[..., :6], goal), rtol=1e-6)
    np.testing.assert_array_equal(value_fn(vlm_params, other_wrists, goal), value)
    propose = jax.jit(b.propose_fn, static_argnums=4)
    actions = propose(vlm_params, jax.random.key(1), frames, goal, 1.0)
    assert actions.shape == (3, config.action_len)
    direct = vlm.sample_actions(
        params, config, jax.random.key(1), frames[..., :6], goal, 1.0, config.action_len
    )
    np.testing.assert_array_equal(actions, direct)
    np.testing.assert_array_equal(
        propose(vlm_params, jax.random.key(1), other_wrists, goal, 1.0), actions
    )
    with pytest.raises(ValueError, match=r"images: expected shape \[B, 24, 40, 6\]"):
        vlm.predict_steps_to_go(params, config, frames[..., :3], goal)
    video_config.channels = 3
    with pytest.raises(ValueError, match="the VLM reads 6 channels"):
        bundle.from_models(params, config, video_params, video_config, tok)
