"""variant_video_moving_cpu: the `cpu` video model whose loss weighs the pixels that move
(issue 23's moving-pixel ablation).

    python -m train --model video --config configs/variant_video_moving_cpu.py \\
        --workdir workdirs/video_moving --data data/cpu
    VIDEO_VARIANTS="moving9:--config configs/variant_video_moving_cpu.py" \\
        bash scripts/gpu_runbook.sh video_ablate          # on the card, beside the others

`moving_weight` 9 (vlp_jax.models.video): a pixel that differs from the first frame weighs 10 in
the loss, the rest 1. The pusher and the pushed block are about 2% of a clip's pixels, so the
plain loss is mostly spent on the board staying put; guidance 1, the best sampler of the CPU
ablations. Everything else as `cpu`.
"""

from configs import cpu


def get_config():
    c = cpu.get_config()
    c.name = "variant_video_moving_cpu"
    m = c.models.video.model
    m.moving_weight = 9.0
    m.guidance = 1.0
    return c
