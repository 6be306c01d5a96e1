"""Test-session set-up: CPU only, 2 fake devices for sharding tests, cheap LLVM passes, a
persistent compile cache shared with the subprocesses; the Adam loop the overfit tests share and
the nudge that wakes fresh video params."""

import os

# Must be set before jax initialises its backends.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    flags += " --xla_force_host_platform_device_count=2"
# The suite compiles far more than it runs: LLVM's expensive passes cost compile time that tiny
# programs never earn back (test_video_model.py + test_reader_policy.py: 169 s against 185 s).
if "xla_llvm_disable_expensive_passes" not in flags:
    flags += " --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = flags.strip()
os.environ.setdefault("MUJOCO_GL", "disable")

import jax  # noqa: E402
import optax  # noqa: E402
import pytest  # noqa: E402

# One persistent compile cache for the session and every process it starts (the command-line
# tests run `python -m ...` in subprocesses, which read the environment): a program compiled once
# (a model's init, a train step, the planner) is read back in every later process instead of
# compiled again, which takes a CLI test's start-up from about a minute to seconds on 2 cores.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(__file__)), ".cache", "jax")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture(scope="session")
def adam_on_one_batch():
    """`fit(loss, params, steps)` runs `steps` jitted Adam steps (lr 3e-3) on
    `loss(params, rng) -> (scalar, metrics)`, step i with rng `jax.random.key(i)`, and returns
    (params after the last step, metrics of the first step, metrics of the last step); a step's
    metrics are those of the params it starts from."""
    opt = optax.adam(3e-3)

    def fit(loss, params, steps: int):
        @jax.jit
        def update(p, state, rng):
            (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(p, rng)
            updates, state = opt.update(grads, state, p)
            return optax.apply_updates(p, updates), state, metrics

        state = opt.init(params)
        first = None
        for i in range(steps):
            params, state, metrics = update(params, state, jax.random.key(i))
            first = metrics if first is None else first
        return params, first, metrics

    return fit


@pytest.fixture(scope="session")
def perturbed():
    """`nudge(params, scale=0.05)`: params with every leaf nudged (seed 1). Fresh video params have
    zero-initialised output layers, so the network would predict v = 0 whatever its inputs."""

    def nudge(params, scale=0.05):
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.key(1), len(leaves))
        return tree.unflatten(
            [x + scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
        )

    return nudge
