"""variant_head_relative_cpu: the `cpu` goal policy's head also reading every reading relative
to the effector (issue 20).

    mkdir -p workdirs/head_rel/goal_policy
    cp -r <the shipped run's workdir>/goal_policy/reader workdirs/head_rel/goal_policy/
    python -m train --model goal_policy --config configs/variant_head_relative_cpu.py \\
        --workdir workdirs/head_rel --data data/cpu

The reader's run is reused (`train.policy.HEAD_ONLY` keys do not retrain it); only the head
trains (20000 steps, 11 min on the 2-core CPU, shared). The other head variant tried, goals
1-5 steps ahead only, is the plain `cpu` config with `--config.data.max_horizon=5` on a copied
reader the same way. Results: README, "Executors"; results/executor_cpu/variants/.
"""

from configs import cpu


def get_config():
    c = cpu.get_config()
    c.name = "variant_head_relative_cpu"
    c.models.goal_policy.model.reader_relative = True
    return c
