"""Gaussian diffusion as pure math, apart from any network.

Continuous time t in [0, 1]: t = 0 is (almost) clean data, t = 1 is (almost) pure noise. The
forward process is variance preserving, x_t = alpha_t x_0 + sigma_t eps with
alpha_t^2 = sigmoid(logsnr(t)) and sigma_t^2 = sigmoid(-logsnr(t)). Networks predict
v = alpha_t eps - sigma_t x_0 (Salimans & Ho, 2022), which stays well scaled at both ends.

`ddim_sample` is the sampler the planner jits through: a `lax.scan` over (t, t_next) pairs with
a static step count, classifier-free guidance done as one batched denoiser call.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp

LOGSNR_MIN = -20.0
LOGSNR_MAX = 20.0

DenoiseFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def logsnr_cosine(t, logsnr_min: float = LOGSNR_MIN, logsnr_max: float = LOGSNR_MAX):
    """Cosine schedule in log-SNR form, clipped to [logsnr_min, logsnr_max].

    logsnr(t) = -2 log tan(a t + b), with a, b chosen so that logsnr(0) = logsnr_max and
    logsnr(1) = logsnr_min; strictly decreasing in t. Without the clip the cosine schedule
    reaches +-inf at the ends.
    """
    if not logsnr_min < logsnr_max:
        raise ValueError(f"need logsnr_min < logsnr_max, got {logsnr_min} and {logsnr_max}")
    t = jnp.asarray(t, jnp.float32)
    b = jnp.arctan(jnp.exp(-0.5 * logsnr_max))
    a = jnp.arctan(jnp.exp(-0.5 * logsnr_min)) - b
    # The explicit clip removes float32 round-off of tan near pi / 2 at t = 1.
    return jnp.clip(-2.0 * jnp.log(jnp.tan(a * t + b)), logsnr_min, logsnr_max)


def alpha_sigma(logsnr):
    """(alpha, sigma) of a variance-preserving process at the given log-SNR."""
    return jnp.sqrt(jax.nn.sigmoid(logsnr)), jnp.sqrt(jax.nn.sigmoid(-logsnr))


def _bcast(coef, x):
    """Reshape per-example coefficients [B] to broadcast against x [B, ...]."""
    coef = jnp.asarray(coef, jnp.float32)
    return coef.reshape(coef.shape + (1,) * (x.ndim - coef.ndim))


def q_sample(x0, t, noise, logsnr_min: float = LOGSNR_MIN, logsnr_max: float = LOGSNR_MAX):
    """Forward process: x_t = alpha_t x0 + sigma_t noise. x0, noise [B, ...]; t [B] in [0, 1]."""
    alpha, sigma = alpha_sigma(logsnr_cosine(t, logsnr_min, logsnr_max))
    return _bcast(alpha, x0) * x0 + _bcast(sigma, x0) * noise


def v_from_x0_eps(x0, eps, logsnr):
    """v = alpha eps - sigma x0."""
    alpha, sigma = alpha_sigma(logsnr)
    return _bcast(alpha, x0) * eps - _bcast(sigma, x0) * x0


def x0_from_v(x_t, v, logsnr):
    """x0 = alpha x_t - sigma v."""
    alpha, sigma = alpha_sigma(logsnr)
    return _bcast(alpha, x_t) * x_t - _bcast(sigma, x_t) * v


def eps_from_v(x_t, v, logsnr):
    """eps = sigma x_t + alpha v."""
    alpha, sigma = alpha_sigma(logsnr)
    return _bcast(sigma, x_t) * x_t + _bcast(alpha, x_t) * v


def v_from_eps(x_t, eps, logsnr):
    """v from an eps prediction: v = (eps - sigma x_t) / alpha."""
    alpha, sigma = alpha_sigma(logsnr)
    return (eps - _bcast(sigma, x_t) * x_t) / _bcast(alpha, x_t)


def v_loss_weight(logsnr, min_snr_gamma: float | None = None):
    """Per-example weight of the v-MSE.

    None gives 1 (plain v loss). A number gives min-SNR-gamma weighting (Hang et al., 2023): the
    x0-MSE weighted by min(snr, gamma), which in v terms is min(snr, gamma) / (snr + 1), since
    |x0 - x0_hat|^2 = |v - v_hat|^2 / (snr + 1).
    """
    if min_snr_gamma is None:
        return jnp.ones_like(logsnr)
    if min_snr_gamma <= 0:
        raise ValueError(f"min_snr_gamma must be positive or None, got {min_snr_gamma}")
    snr = jnp.exp(logsnr)
    return jnp.minimum(snr, min_snr_gamma) / (snr + 1.0)


def v_loss(
    v_pred,
    x0,
    noise,
    t,
    min_snr_gamma: float | None = None,
    logsnr_min: float = LOGSNR_MIN,
    logsnr_max: float = LOGSNR_MAX,
    weight=None,
):
    """Training loss: (weighted) mean squared error of the v prediction.

    v_pred, x0, noise [B, ...]; t [B]; `weight` (broadcastable to x0, or None) weighs each
    element's squared error in the loss. Returns (scalar loss, per-example unweighted v-MSE [B]).
    """
    logsnr = logsnr_cosine(t, logsnr_min, logsnr_max)
    v_target = v_from_x0_eps(x0, noise, logsnr)
    axes = tuple(range(1, x0.ndim))
    sq = jnp.square(v_pred.astype(jnp.float32) - v_target)
    mse = jnp.mean(sq, axis=axes)  # [B]
    fit = mse if weight is None else jnp.mean(sq * weight, axis=axes)
    return jnp.mean(v_loss_weight(logsnr, min_snr_gamma) * fit), mse


def guided_v(denoise_fn: DenoiseFn, x_t, t, guidance):
    """Classifier-free-guided v, with the conditional and unconditional passes in ONE call.

    x_t [B, ...], t [B]. With guidance != 1 the denoiser sees a batch of 2B rows: rows [0, B)
    are conditioned (cond_mask True), rows [B, 2B) are the same samples unconditioned, so a
    denoiser that closes over per-sample conditioning of batch B tiles it twice. A Python
    guidance of exactly 1.0 skips the unconditional half (static check).
    """
    batch = x_t.shape[0]
    if isinstance(guidance, int | float) and guidance == 1.0:
        return denoise_fn(x_t, t, jnp.ones((batch,), bool))
    cond_mask = jnp.concatenate([jnp.ones((batch,), bool), jnp.zeros((batch,), bool)])  # [2B]
    v = denoise_fn(jnp.concatenate([x_t, x_t]), jnp.concatenate([t, t]), cond_mask)
    v_cond, v_uncond = v[:batch], v[batch:]
    return v_uncond + guidance * (v_cond - v_uncond)


def ddim_sample(
    denoise_fn: DenoiseFn,
    x_T,
    rng,
    num_steps: int,
    guidance: float,
    eta: float = 0.0,
    clip_x0: float | None = 1.0,
    logsnr_min: float = LOGSNR_MIN,
    logsnr_max: float = LOGSNR_MAX,
):
    """DDIM (eta = 0: deterministic given x_T; eta = 1: DDPM-like ancestral noise).

    denoise_fn(x_t [B', ...], t [B'], cond_mask [B'] bool) -> v [B', ...], see `guided_v` for
    how B' relates to B. x_T [B, ...] is the starting noise at t = 1; rng seeds the per-step
    noise when eta > 0 (the result is a deterministic function of (x_T, rng)). num_steps is
    static. Each step clips the x0 prediction to [-clip_x0, clip_x0] (None: no clip). Returns
    the final x0 prediction [B, ...] float32.
    """
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive Python int, got {num_steps!r}")
    if eta < 0:
        raise ValueError(f"eta must be >= 0, got {eta}")
    batch = x_T.shape[0]
    times = jnp.linspace(1.0, 0.0, num_steps + 1)  # [num_steps + 1], from noise to data
    step_keys = jax.random.split(rng, num_steps)

    def step(carry, inputs):
        x_t, _ = carry
        t, t_next, key = inputs
        logsnr_t = logsnr_cosine(t, logsnr_min, logsnr_max)
        logsnr_s = logsnr_cosine(t_next, logsnr_min, logsnr_max)
        v = guided_v(denoise_fn, x_t, jnp.full((batch,), t), guidance).astype(jnp.float32)
        x0 = x0_from_v(x_t, v, logsnr_t)
        if clip_x0 is not None:
            x0 = jnp.clip(x0, -clip_x0, clip_x0)
        # Re-derive eps from the (clipped) x0 so that x_t = alpha x0 + sigma eps still holds.
        alpha_t, sigma_t = alpha_sigma(logsnr_t)
        alpha_s, sigma_s = alpha_sigma(logsnr_s)
        eps = (x_t - alpha_t * x0) / sigma_t
        # DDPM posterior std between t and s, scaled by eta (Song et al., 2021, eq. 16).
        c = eta * jnp.sqrt(
            jnp.clip((sigma_s / sigma_t) ** 2 * (1.0 - (alpha_t / alpha_s) ** 2), 0.0, None)
        )
        x_s = alpha_s * x0 + jnp.sqrt(jnp.clip(sigma_s**2 - c**2, 0.0, None)) * eps
        if eta > 0:
            x_s = x_s + c * jax.random.normal(key, x_t.shape, jnp.float32)
        return (x_s, x0), None

    x_T = x_T.astype(jnp.float32)
    # The carry holds the latest x0 prediction, so memory does not grow with num_steps.
    (_, x0), _ = jax.lax.scan(step, (x_T, x_T), (times[:-1], times[1:], step_keys))
    return x0
