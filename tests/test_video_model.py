"""Video diffusion model: configs, sampler contract, overfitting a batch, SR stage, input checks,
clip metrics, multi-view (12-channel) clips."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import configs as experiments
from vlp_jax import metrics
from vlp_jax.models import layers, superres, video

N, L = 2, 6


def _unet_config():
    """The U-Net denoiser (the `paper` and `small` sizes' architecture) at the test size: `tiny`
    trains the shipped patch transformer, which `_small_dit_config` also covers here."""
    c = experiments.network("tiny", "video")
    c.arch, c.residual = "unet", False
    c.base_width, c.channel_mult, c.num_res_blocks, c.heads = 16, (1, 2), 1, 2
    return c


@pytest.fixture(scope="module")
def config():
    return _unet_config()


@pytest.fixture(scope="module")
def params(config):
    return video.init(config, jax.random.key(0))


@pytest.fixture(scope="module")
def param_shapes(config):
    """The params' shapes and dtypes, traced without compiling the initialisers."""
    return jax.eval_shape(lambda: video.init(config, jax.random.key(0)))


def _batch(config, batch=N):
    k1, k2 = jax.random.split(jax.random.key(2))
    h, w, c = config.height, config.width, layers.channels(config)
    return {
        "first_frame": jax.random.uniform(k1, (batch, h, w, c)),  # [B, H, W, C]
        "clip": jax.random.uniform(k2, (batch, config.frames, h, w, c)),  # [B, S, H, W, C]
        "text": jnp.array([[1, 5, 6, 7, 2, 0], [1, 8, 9, 2, 0, 0]][:batch], jnp.int32),  # [B, L]
    }


def test_configs_and_size(config, param_shapes):
    for name in experiments.names():
        assert experiments.network(name, "video").frames in (4, 8, 16)
        if "superres" in experiments.load(name):
            sr = experiments.network(name, "superres")
            assert (sr.height, sr.width) == (2 * sr.low_height, 2 * sr.low_width)
    assert experiments.network("paper", "video").frames == 16
    n_params = sum(x.size for x in jax.tree.leaves(param_shapes))
    assert 1e5 < n_params < 1e6
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(param_shapes))


@pytest.mark.slow
def test_sample_shapes_determinism_and_guidance(config, params, perturbed):
    p = perturbed(params)
    b = _batch(config)
    sample = jax.jit(
        lambda key, guidance: video.sample(p, config, key, b["first_frame"], b["text"], 2, guidance)
    )
    a = sample(jax.random.key(3), 3.0)
    assert a.shape == (N, config.frames, config.height, config.width, 3)
    assert a.dtype == jnp.float32
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    np.testing.assert_array_equal(a, sample(jax.random.key(3), 3.0))
    assert float(jnp.abs(a - sample(jax.random.key(4), 3.0)).mean()) > 1e-3
    assert float(jnp.abs(a - sample(jax.random.key(3), 1.5)).mean()) > 1e-4


@pytest.mark.slow
def test_adam_overfits_a_fixed_batch(config, params):
    batch = _batch(config)
    rng = jax.random.key(5)  # fixed t, noise and dropout: the objective is a function of params
    opt = optax.adam(3e-3)

    @jax.jit
    def step(p, opt_state):
        (value, _), grads = jax.value_and_grad(video.loss, has_aux=True)(p, config, batch, rng)
        updates, opt_state = opt.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, value

    p, opt_state = params, opt.init(params)
    losses = []
    for _ in range(25):
        p, opt_state, value = step(p, opt_state)
        losses.append(float(value))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.slow
def test_superres_shapes(config):
    sr_config = experiments.network("tiny", "superres")
    sr_params = superres.sr_init(sr_config, jax.random.key(6))
    k1, k2 = jax.random.split(jax.random.key(7))
    s, h, w = sr_config.frames, sr_config.low_height, sr_config.low_width
    low = jax.random.uniform(k1, (1, s, h, w, 3))  # [1, S, h, w, 3]
    high = jax.random.uniform(k2, (1, s, 2 * h, 2 * w, 3))  # [1, S, 2h, 2w, 3]
    text = jnp.array([[1, 5, 2]], jnp.int32)
    batch = {"low_clip": low, "clip": high, "text": text}
    value, aux = jax.jit(lambda k: superres.sr_loss(sr_params, sr_config, batch, k))(
        jax.random.key(8)
    )
    assert value.shape == () and np.isfinite(float(value)) and "v_mse" in aux
    out = jax.jit(lambda k: superres.sr_sample(sr_params, sr_config, k, low, text, 2, 1.0))(
        jax.random.key(9)
    )
    assert out.shape == (1, s, 2 * h, 2 * w, 3)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    with pytest.raises(ValueError, match="'superres' stage config"):
        superres.sr_init(config, jax.random.key(0))


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("stage", "decoder", "expected a 'video' stage config"),
        ("text_source", "caption", "'action' or 'goal'"),
        ("dtype", "float16", "'float32' or 'bfloat16'"),
        ("arch", "mlp", "'unet' or 'dit'"),
    ],
)
def test_init_rejects_a_config_the_networks_cannot_take(config, key, value, message):
    bad = config.copy_and_resolve_references()
    bad[key] = value
    with pytest.raises(ValueError, match=message):
        video.init(bad, jax.random.key(0))


def test_bad_inputs_raise(config, param_shapes):
    params = param_shapes  # every check runs before the params are read
    b = _batch(config)
    key = jax.random.key(0)
    uint8_frames = (b["first_frame"] * 255).astype(jnp.uint8)
    with pytest.raises(ValueError, match="uint8"):
        video.sample(params, config, key, uint8_frames, b["text"], 2, 1.0)
    with pytest.raises(ValueError, match="shape"):
        video.sample(params, config, key, b["clip"], b["text"], 2, 1.0)  # rank 5, not 4
    with pytest.raises(ValueError, match="batch sizes differ"):
        video.sample(params, config, key, b["first_frame"], b["text"][:1], 2, 1.0)
    with pytest.raises(ValueError, match="shape"):
        video.sample(params, config, key, b["first_frame"][:, :12], b["text"], 2, 1.0)
    with pytest.raises(ValueError, match=f"<= {config.text.max_len}"):
        long_text = jnp.ones((N, config.text.max_len + 1), jnp.int32)
        video.sample(params, config, key, b["first_frame"], long_text, 2, 1.0)
    with pytest.raises(ValueError, match="int32"):
        video.sample(params, config, key, b["first_frame"], b["text"].astype(jnp.float32), 2, 1.0)
    with pytest.raises(ValueError, match="shape"):
        video.loss(params, config, {**b, "clip": b["clip"][:, :2]}, key)  # too few frames
    with pytest.raises(ValueError, match="batch sizes differ"):
        video.loss(params, config, {**b, "clip": b["clip"][:1]}, key)
    with pytest.raises(ValueError, match=r"lacks \['text'\]"):
        video.loss(params, config, {"first_frame": b["first_frame"], "clip": b["clip"]}, key)
    with pytest.raises(ValueError, match="'video' stage config"):
        video.init(experiments.network("tiny", "superres"), key)


def test_metrics():
    a = jnp.full((2, 3, 16, 16, 3), 0.5)  # [N, S, H, W, 3]
    np.testing.assert_allclose(metrics.psnr(a, a + 0.1), 20.0, rtol=1e-4)
    assert metrics.psnr(a, a).shape == (2,)
    noisy = jnp.clip(a + 0.2 * jax.random.normal(jax.random.key(0), a.shape), 0, 1)
    s_same, s_noisy = metrics.ssim(a, a), metrics.ssim(a, noisy)
    assert s_same.shape == (2,)
    np.testing.assert_allclose(s_same, 1.0, atol=1e-5)
    assert bool(jnp.all(s_noisy < 0.9))
    with pytest.raises(ValueError, match="equal shapes"):
        metrics.psnr(a, a[:1])
    with pytest.raises(ValueError, match="float"):
        metrics.ssim(a.astype(jnp.uint8), a.astype(jnp.uint8))


def test_flops_per_sample(config):
    flops = video.flops_per_sample(config)
    # Lower bound: the first and last 3x3 convs alone, over every pixel of every frame.
    pixels = config.frames * config.height * config.width
    assert flops > 2 * pixels * 9 * (6 * config.base_width + config.base_width * 3)


def test_every_stage_and_architecture_traces_at_its_shapes(config):
    """Init, loss and sampler of the U-Net and patch-transformer base stages and of the
    super-resolution stage, evaluated abstractly (shapes only, nothing compiled); the slow tests
    run them."""
    key = jax.random.key(0)
    for c in (config, _small_dit_config()):
        b = _batch(c, batch=1)
        params = jax.eval_shape(lambda c=c: video.init(c, key))
        value, aux = jax.eval_shape(lambda p, c=c, b=b: video.loss(p, c, b, key), params)
        clips = jax.eval_shape(
            lambda p, c=c, b=b: video.sample(p, c, key, b["first_frame"], b["text"], 2, 2.0), params
        )
        assert value.shape == () and "v_mse" in aux and clips.shape == b["clip"].shape
    _trace_superres(experiments.network("tiny", "superres"), 3)


def _small_dit_config():
    c = experiments.network("cpu", "video")
    c.dit.width, c.dit.depth, c.dit.heads = 24, 1, 2
    c.text.width, c.text.vocab_size = 16, 16
    return c


@pytest.mark.slow
def test_patch_transformer_residual_model_learns_and_samples():
    """The `cpu` architecture: patchify is invertible, the untrained network predicts v = 0, a few
    Adam steps lower its loss, and samples have the clip shape, in [0, 1]."""
    from vlp_jax.models import dit

    x = jax.random.normal(jax.random.key(0), (2, 3, 24, 40, 5))
    np.testing.assert_array_equal(dit.unpatchify(dit.patchify(x, 4, 4), 3, 24, 40, 4, 4), x)
    config = _small_dit_config()
    assert config.arch == "dit" and config.residual
    params = video.init(config, jax.random.key(0))
    batch = _batch(config)
    # Residual clips: the clip is its first frame plus the diffused difference.
    first = batch["first_frame"]
    x0 = video._to_model_space(config, batch["clip"], first)
    np.testing.assert_allclose(video._from_model_space(config, x0, first), batch["clip"], atol=1e-6)
    loss_fn = jax.jit(lambda p, k: video.loss(p, config, batch, k)[0])
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    @jax.jit
    def step(p, o, k):
        value, grads = jax.value_and_grad(loss_fn)(p, k)
        updates, o = tx.update(grads, o, p)
        return optax.apply_updates(p, updates), o, value

    keys = [jax.random.key(i) for i in range(4)]
    before = np.mean([float(loss_fn(params, k)) for k in keys])
    for i in range(30):
        params, opt, _ = step(params, opt, jax.random.key(100 + i))
    after = np.mean([float(loss_fn(params, k)) for k in keys])
    assert after < before
    clips = video.sample(params, config, jax.random.key(1), first, batch["text"], 2, 2.0)
    assert clips.shape == batch["clip"].shape
    assert float(clips.min()) >= 0.0 and float(clips.max()) <= 1.0


def _param_shapes(config):
    params = jax.eval_shape(lambda: video.init(config, jax.random.key(0)))
    leaves = jax.tree_util.tree_leaves_with_path(params)
    return {jax.tree_util.keystr(path): x.shape for path, x in leaves}


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["unet", "dit"])
def test_four_views_are_generated_at_once_as_twelve_channels(arch):
    """A 4-view scene (channels = 12): loss, sampler and FLOPs of both denoisers on 12-channel
    clips, traced abstractly; only the layers that read or write pixels change shape, by the
    factor of 4 (input: noisy clip + first frame, 2C = 24; output: C = 12)."""
    make = {"unet": _unet_config, "dit": _small_dit_config}[arch]
    rgb, views = make(), make()
    views.channels = 12
    assert layers.channels(rgb) == 3 and layers.channels(views) == 12
    key = jax.random.key(0)
    b = _batch(views, batch=1)
    assert b["clip"].shape[-1] == 12
    params = jax.eval_shape(lambda: video.init(views, key))
    value, aux = jax.eval_shape(lambda p: video.loss(p, views, b, key), params)
    clips = jax.eval_shape(
        lambda p: video.sample(p, views, key, b["first_frame"], b["text"], 2, 2.0), params
    )
    assert value.shape == () and "v_mse" in aux and clips.shape == b["clip"].shape
    three, twelve = _param_shapes(rgb), _param_shapes(views)
    assert three.keys() == twelve.keys()
    changed = {k for k in three if three[k] != twelve[k]}
    assert len(changed) == 3  # the input layer's kernel, the output layer's kernel and bias
    for k in changed:
        assert np.prod(twelve[k]) == 4 * np.prod(three[k]), k
    with pytest.raises(ValueError, match=r"shape \[B, 24, 40, 12\]"):
        video.sample(params, views, key, b["first_frame"][..., :3], b["text"], 2, 2.0)
    with pytest.raises(ValueError, match=r"shape \[B, 4, 24, 40, 12\]"):
        video.loss(params, views, {**b, "clip": b["clip"][..., :6]}, key)
    flops = video.flops_per_sample(views)
    assert flops > video.flops_per_sample(rgb)
    if arch == "unet":  # the first and last 3x3 convs alone, over every pixel of every frame
        pixels = views.frames * views.height * views.width
        assert flops > 2 * pixels * 9 * (24 * views.base_width + views.base_width * 12)


def _trace_superres(sr, channels: int) -> None:
    """The super-resolution stage's loss and sampler trace at C-channel clips (shapes only)."""
    key = jax.random.key(0)
    low = jnp.zeros((1, sr.frames, sr.low_height, sr.low_width, channels))  # [1, S, h, w, C]
    high = jnp.zeros((1, sr.frames, sr.height, sr.width, channels))  # [1, S, 2h, 2w, C]
    text = jnp.array([[1, 5, 2]], jnp.int32)
    params = jax.eval_shape(lambda: superres.sr_init(sr, key))
    batch = {"low_clip": low, "clip": high, "text": text}
    value, _ = jax.eval_shape(lambda p: superres.sr_loss(p, sr, batch, key), params)
    out = jax.eval_shape(lambda p: superres.sr_sample(p, sr, key, low, text, 2, 1.0), params)
    assert value.shape == () and out.shape == high.shape


def test_superres_of_twelve_channel_clips_traces():
    sr = experiments.network("tiny", "superres")
    sr.channels = 12
    _trace_superres(sr, 12)


@pytest.mark.parametrize("bad", [0, 4, 3.0, True])
def test_channels_must_be_whole_views(bad):
    config = experiments.network("tiny", "video")
    config.channels = bad
    with pytest.raises(ValueError, match="channels must be 3 per view"):
        layers.channels(config)


@pytest.mark.slow
def test_the_moving_pixel_weight_weighs_only_pixels_that_change():
    """`moving_weight`: 0 (or a clip where nothing moves) is the plain loss; a clip where a
    patch moves weighs that patch's errors 1 + w, so the loss grows."""
    config = _small_dit_config()
    params = video.init(config, jax.random.key(0))
    first = jax.random.uniform(jax.random.key(1), (2, 24, 40, 3))
    still = jnp.broadcast_to(first[:, None], (2, config.frames, 24, 40, 3))
    moved = still.at[:, :, 4:8, 4:8].set(1.0 - still[:, :, 4:8, 4:8])
    text = jnp.zeros((2, config.text.max_len), jnp.int32)
    rng = jax.random.key(2)
    value = lambda c, clip: float(video.loss(  # noqa: E731
        params, c, {"first_frame": first, "clip": clip, "text": text}, rng, train=False)[0])
    plain_still, plain_moved = value(config, still), value(config, moved)
    config.moving_weight = 9.0
    assert value(config, still) == pytest.approx(plain_still, rel=1e-6)
    assert value(config, moved) > 1.02 * plain_moved
    config.moving_weight = -1.0
    with pytest.raises(ValueError, match="moving_weight must be >= 0"):
        value(config, moved)


def test_residuals_below_the_threshold_leave_the_first_frame_exactly():
    """`residual_threshold`: a sampled pixel whose residual is small on every channel of its view
    is the first frame's, bit for bit; a large one passes unchanged; each view decides alone."""
    config = _small_dit_config()
    first = jax.random.uniform(jax.random.key(0), (2, 24, 40, 3))
    x0 = jnp.zeros((2, 3, 24, 40, 3)).at[:, :, :4].set(0.1).at[:, :, 10:12].set(-0.9)
    plain = video._from_model_space(config, x0, first)
    config.residual_threshold = 0.5
    cut = video._from_model_space(config, x0, first)
    kept = jnp.broadcast_to(first[:, None, :4], (2, 3, 4, 40, 3))
    np.testing.assert_array_equal(cut[:, :, :4], kept)
    np.testing.assert_array_equal(cut[:, :, 10:12], plain[:, :, 10:12])
    assert not np.allclose(plain[:, :, :4], cut[:, :, :4])
    twelve = jnp.concatenate([x0, jnp.zeros_like(x0) + 0.9, x0, x0], -1)  # four views
    config.channels = 12
    firsts = jnp.tile(first, (1, 1, 1, 4))
    out = video._from_model_space(config, twelve, firsts)
    np.testing.assert_array_equal(out[:, :, :4, :, :3], cut[:, :, :4])  # view 1 cut alone
    assert not np.allclose(out[:, :, :4, :, 3:6], firsts[:, None, :4, :, 3:6])
