"""Test-session set-up: CPU only, 8 fake devices for sharding tests, a persistent compile cache."""

import os

# Must be set before jax initialises its backends.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("MUJOCO_GL", "disable")

import jax  # noqa: E402

_CACHE = os.path.join(os.path.dirname(os.path.dirname(__file__)), ".cache", "jax")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
