"""The planner: Algorithm 1 (`plan.search`), its plain reference, settings and figures.

Public entry: `from plan import plan`, i.e. `plan.search.plan(bundle, images, goals, config, rng)
-> Plan`. Imported on first use, so that importing a light part (`plan.config`) does not load the
jitted program and the models behind it.
"""


def __getattr__(name):
    if name == "plan":
        from plan.search import plan

        return plan
    raise AttributeError(f"module 'plan' has no attribute {name!r}")
