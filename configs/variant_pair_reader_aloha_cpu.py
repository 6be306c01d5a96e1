"""variant_pair_reader_aloha_cpu: the kitchen's read-then-act goal policy whose reader reads the
pair (issue 20).

    python -m train --model goal_policy --config configs/variant_pair_reader_aloha_cpu.py \\
        --workdir workdirs/aloha_gp_pair --data data/aloha_cpu

configs/variant_reader_aloha_cpu.py with `reader_pair`: the reader sees the observation and the
goal frame together (each view's two frames and their difference) and reads how far each joint
moves from the one to the other. Read frame by frame, the joints come out 0.21 rad off (the
training mean: 0.41), while three plan steps move an arm joint by 0.07 rad on average.
"""

from configs import variant_reader_aloha_cpu


def get_config():
    c = variant_reader_aloha_cpu.get_config()
    c.name = "variant_pair_reader_aloha_cpu"
    c.models.goal_policy.model.reader_pair = True
    return c
