"""variant_reader_aloha_cpu: the kitchen's goal policy reads, then acts (issue 20).

    python -m train --model goal_policy --config configs/variant_reader_aloha_cpu.py \\
        --workdir workdirs/aloha_gp_reader --data data/aloha_cpu

The shipped kitchen goal policy (a keypoint network over the observation, the goal frame and
their difference) reads the goal frame's joints to 0.23 rad (the training mean: 0.41) and,
following the expert's own frames, drives the arms into poses the plan never shows. Here a value
reader (`vlp_jax.models.policy.ValueReader`: per view, full-resolution convs and a spatial
softmax, then an MLP) learns to read the 14 joint positions off the four views, on every
dataset frame; then an MLP head reads its readings of the observation and the goal frame, their
difference, the joint targets in force and the joints (ACT's proprioception) and the steps
left to the goal frame, and regresses the new targets as their offset from those in force.

Measured (data/aloha_cpu: 100 + 8 expert episodes, seed 0, the 2-core CPU): the reader (4000
steps at batch 64, 9.6 min) reads the joints 0.21 rad off on held-out frames (0.15 on training
frames; the training mean 0.41); the head (20000 steps at batch 512, 19 min) predicts the
expert's new targets to 0.0068 rad held-out, where holding the targets in force errs by 0.0214
and the mean action by 0.0217 (68% better). Following the expert's own frames (`python -m
eval.aloha --workdir workdirs/aloha_gp_reader --methods oracle_plan --episodes 10`) the arms now
reach toward the objects the plan reaches for, but grasp none: 0 placements in 10 episodes.
"""

from configs import aloha_cpu


def get_config():
    c = aloha_cpu.get_config()
    c.name = "variant_reader_aloha_cpu"
    gp = c.models.goal_policy
    model = gp.model.to_dict()
    for key in ("aux_keys", "aux_weight"):
        model.pop(key, None)
    model |= dict(
        kind="goal", arch="reader", width=128,
        reader_values=("joints",), reader_points=8, reader_width=16,
        reader_steps=4000, reader_batch=64,
        state_keys=("joint_targets", "joints", "goal_steps"), state_dim=29,
        goal_steps=True, goal_steps_scale=3,
    )
    gp.model = model
    gp.num_steps, gp.batch_size, gp.ckpt_every, gp.warmup_steps = 20000, 512, 2000, 200
    return c
