"""Diffusion math: schedule, conversions, loss and the DDIM sampler with guidance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vlp_jax import diffusion


def test_schedule_endpoints_and_monotone():
    t = jnp.linspace(0.0, 1.0, 101)
    logsnr = diffusion.logsnr_cosine(t)
    np.testing.assert_allclose(logsnr[0], diffusion.LOGSNR_MAX, atol=1e-3)
    np.testing.assert_allclose(logsnr[-1], diffusion.LOGSNR_MIN, atol=1e-3)
    assert bool(jnp.all(jnp.diff(logsnr) < 0))
    alpha, sigma = diffusion.alpha_sigma(logsnr)
    np.testing.assert_allclose(alpha**2 + sigma**2, 1.0, atol=1e-6)
    # Cosine schedule: logsnr(0.5) = 0 when the clip range is symmetric.
    np.testing.assert_allclose(diffusion.logsnr_cosine(0.5), 0.0, atol=1e-4)


def test_schedule_rejects_bad_range():
    with pytest.raises(ValueError, match="logsnr_min < logsnr_max"):
        diffusion.logsnr_cosine(0.5, logsnr_min=5.0, logsnr_max=-5.0)


def test_conversions_invert_each_other():
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    x0 = jax.random.normal(k1, (6, 3, 4, 2))  # [B, ...]
    eps = jax.random.normal(k2, (6, 3, 4, 2))
    t = jax.random.uniform(k3, (6,), minval=0.02, maxval=0.98)
    logsnr = diffusion.logsnr_cosine(t)
    x_t = diffusion.q_sample(x0, t, eps)
    v = diffusion.v_from_x0_eps(x0, eps, logsnr)
    np.testing.assert_allclose(diffusion.x0_from_v(x_t, v, logsnr), x0, atol=1e-4)
    np.testing.assert_allclose(diffusion.eps_from_v(x_t, v, logsnr), eps, atol=1e-4)
    np.testing.assert_allclose(diffusion.v_from_eps(x_t, eps, logsnr), v, atol=1e-4)


def test_loss_zero_for_exact_v_and_min_snr_weight():
    k1, k2 = jax.random.split(jax.random.key(1))
    x0 = jax.random.normal(k1, (4, 5))
    eps = jax.random.normal(k2, (4, 5))
    t = jnp.array([0.1, 0.4, 0.6, 0.9])
    v = diffusion.v_from_x0_eps(x0, eps, diffusion.logsnr_cosine(t))
    loss, mse = diffusion.v_loss(v, x0, eps, t, min_snr_gamma=5.0)
    assert float(loss) < 1e-10 and mse.shape == (4,)
    loss_off, _ = diffusion.v_loss(jnp.zeros_like(v), x0, eps, t)
    assert float(loss_off) > 0.1

    logsnr = jnp.array([-4.0, 0.0, 4.0])
    snr = np.exp(np.asarray(logsnr))
    np.testing.assert_allclose(
        diffusion.v_loss_weight(logsnr, 5.0), np.minimum(snr, 5.0) / (snr + 1), rtol=1e-5
    )
    np.testing.assert_allclose(diffusion.v_loss_weight(logsnr), 1.0)
    with pytest.raises(ValueError, match="min_snr_gamma"):
        diffusion.v_loss_weight(logsnr, 0.0)


def _exact_denoiser(const_cond, const_uncond, calls=None):
    """The exact v of data that is a constant (one for conditioned rows, one for unconditioned)."""

    def denoise_fn(x_t, t, cond_mask):
        if calls is not None:
            calls.append(x_t.shape[0])
        c = jnp.where(cond_mask, const_cond, const_uncond)[:, None, None]  # [B', 1, 1]
        alpha, sigma = diffusion.alpha_sigma(diffusion.logsnr_cosine(t))
        alpha, sigma = alpha[:, None, None], sigma[:, None, None]
        eps = (x_t - alpha * c) / sigma
        return alpha * eps - sigma * c

    return denoise_fn


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_recovers_constant_data(eta):
    x_T = jax.random.normal(jax.random.key(2), (3, 4, 5))
    out = diffusion.ddim_sample(_exact_denoiser(0.3, 0.3), x_T, jax.random.key(3), 8, 1.0, eta)
    np.testing.assert_allclose(out, 0.3, atol=1e-4)


def test_ddim_guidance_is_one_batched_call_and_extrapolates():
    # v is affine in the data constant, so guidance w gives exactly the constant u + w (c - u).
    x_T = jax.random.normal(jax.random.key(4), (2, 3, 3))
    calls = []
    out = diffusion.ddim_sample(
        _exact_denoiser(0.2, -0.1, calls), x_T, jax.random.key(5), 6, 3.0, clip_x0=None
    )
    np.testing.assert_allclose(out, -0.1 + 3.0 * (0.2 + 0.1), atol=1e-4)
    assert calls == [4]  # traced once by the scan, with cond and uncond rows in one batch

    calls.clear()
    out = diffusion.ddim_sample(_exact_denoiser(0.2, -0.1, calls), x_T, jax.random.key(5), 6, 1.0)
    np.testing.assert_allclose(out, 0.2, atol=1e-4)
    assert calls == [2]  # guidance 1.0 skips the unconditional pass


def test_ddim_deterministic_for_key_and_keys_differ_with_eta():
    x_T = jax.random.normal(jax.random.key(6), (2, 8))
    fn = lambda x, t, m: 0.5 * x  # noqa: E731  (an inexact denoiser, so noise matters)
    sample = jax.jit(lambda key: diffusion.ddim_sample(fn, x_T, key, 5, 1.0, eta=1.0))
    a, b, c = sample(jax.random.key(7)), sample(jax.random.key(7)), sample(jax.random.key(8))
    np.testing.assert_array_equal(a, b)
    assert float(jnp.max(jnp.abs(a - c))) > 1e-3


def test_ddim_rejects_bad_steps():
    with pytest.raises(ValueError, match="num_steps"):
        diffusion.ddim_sample(lambda x, t, m: x, jnp.zeros((1, 2)), jax.random.key(0), 0, 1.0)
