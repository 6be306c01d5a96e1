"""variant_reader_long_cpu: the `cpu` goal policy whose heading-trained reader trains 2.5x longer
(issue 20).

    python -m train --model goal_policy --config configs/variant_reader_long_cpu.py \\
        --workdir workdirs/gp_long --data data/cpu

`reader_yaw` 0.01 beside the position loss as in variant_reader_yaw_cpu, 30000 reader steps
(the shipped reader's train and held-out errors are equal, 0.57 cm: it underfits), then the head
as shipped. Results: README, "Executors"; results/executor_cpu/variants/.
"""

from configs import common, cpu


def get_config():
    c = cpu.get_config()
    c.name = "variant_reader_long_cpu"
    m = c.models.goal_policy.model
    m.reader_steps = 30000
    m.reader_yaw, m.reader_yaw_orders = 0.01, common.TABLETOP_READER_YAW_ORDERS
    return c
