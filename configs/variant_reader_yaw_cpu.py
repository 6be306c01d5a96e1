"""variant_reader_yaw_cpu: the `cpu` goal policy whose reader also learns each block's heading
(issue 20).

    python -m train --model goal_policy --config configs/variant_reader_yaw_cpu.py \\
        --workdir workdirs/gp_yaw --data data/cpu

`reader_yaw` 0.01 beside the position loss, 12000 reader steps (34 min on the 2-core CPU,
shared), then the head as shipped. Results: README, "Executors"; results/executor_cpu/variants/.
"""

from configs import common, cpu


def get_config():
    c = cpu.get_config()
    c.name = "variant_reader_yaw_cpu"
    m = c.models.goal_policy.model
    m.reader_steps = 12000
    m.reader_yaw, m.reader_yaw_orders = 0.01, common.TABLETOP_READER_YAW_ORDERS
    return c
