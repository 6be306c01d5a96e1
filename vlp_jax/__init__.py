"""vlp-jax: Video Language Planning in JAX.

Public API (imported lazily so that `import vlp_jax` stays cheap):
  vlp_jax.load(workdir) -> Bundle   every trained model the planner needs
  from plan import plan             plan(bundle, images, goals, config, rng) -> Plan

The planner lives in the `plan` package, above this library: vlp_jax imports nothing from plan,
train or eval, so `vlp_jax.plan` is an error that names the import to use.
"""

__version__ = "0.1.0"


def __getattr__(name):
    if name == "load":
        from vlp_jax.bundle import load

        return load
    if name == "plan":
        raise AttributeError("vlp_jax.plan moved to the plan package: use `from plan import plan`")
    raise AttributeError(f"module 'vlp_jax' has no attribute {name!r}")
