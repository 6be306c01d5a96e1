"""video_curve_cpu: the `cpu` video model trained long, for its learning curve (issue 23).

    python -m train --model video --config configs/video_curve_cpu.py \\
        --workdir workdirs/video_curve_cpu --data data/cpu          # background; resumable
    python -m eval.video_curve --workdir workdirs/video_curve_cpu --out results/video_curve_cpu

The shipped `cpu` network, batch and learning rate, for 4000 steps (96k clips, 2.5x the shipped
run) with a checkpoint every 250 steps, all kept: `eval.video_curve` reads each one with the
shipped judge. On a 2-core CPU it runs at about 1.5 s a step alone, 2.5-3 s beside other work
(2-3 hours: one working session, since a session's machine keeps no workdir).
"""

from configs import cpu


def get_config():
    c = cpu.get_config()
    c.name = "video_curve_cpu"  # its data: the `cpu` dataset, named by --data data/cpu
    v = c.models.video
    v.num_steps = 4000
    v.ckpt_every = 250
    v.keep_checkpoints = 1000
    v.eval.num_clips = 16  # the loop's own evaluation, kept short: the curve measures 256
    return c
