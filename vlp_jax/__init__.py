"""vlp-jax: Video Language Planning in JAX.

Public API (imported lazily so that `import vlp_jax` stays cheap):
  vlp_jax.load(workdir) -> Bundle   every trained model the planner needs
  vlp_jax.plan(bundle, images, goals, config, rng) -> Plan
"""

__version__ = "0.1.0"


def __getattr__(name):
    if name == "load":
        from vlp_jax.bundle import load

        return load
    if name == "plan":
        from plan.search import plan

        return plan
    raise AttributeError(f"module 'vlp_jax' has no attribute {name!r}")
