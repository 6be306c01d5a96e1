"""variant_reader_long_cpu: the `cpu` goal policy whose heading-trained reader trains 2.5x longer
(issue 20).

    python -m train --model goal_policy --config configs/variant_reader_long_cpu.py \\
        --workdir workdirs/gp_long --data data/cpu

`reader_yaw` 0.01 beside the position loss as in variant_reader_yaw_cpu, 30000 reader steps
(the shipped reader's train and held-out errors are equal, 0.57 cm: it underfits), then the head
as shipped. Results: README, "Executors"; results/executor_cpu/variants/.
"""

from configs import variant_reader_yaw_cpu


def get_config():
    c = variant_reader_yaw_cpu.get_config()
    c.name = "variant_reader_long_cpu"
    c.models.goal_policy.model.reader_steps = 30000
    return c
