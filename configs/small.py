"""small: every model at minutes per model on one H100 or H200 (MJX data generation, bfloat16).

    make data CONFIG=small && make train CONFIG=small     # or `make gpu-small` on a bare machine
    python -m train --config small --model video --workdir workdirs/small

The GPU runbook (scripts/gpu_runbook.sh) runs it; each workdir's train_summary.json records the
timings and the card.
"""

from configs import common


def get_config():
    video_net = dict(
        frames=8,
        height=24,
        width=40,
        base_width=64,
        channel_mult=(1, 2, 3),
        num_res_blocks=2,
        heads=4,
        text=dict(width=128, depth=2, heads=4),
        dtype="bfloat16",
        sample_steps=32,
        guidance=3.0,
    )
    video_eval = dict(num_examples=512, batch_size=256, num_clips=16, ddim_steps=32, guidance=3.0)
    held_out = dict(num_examples=512, batch_size=256)
    loop = dict(num_steps=3000, batch_size=256, lr=3e-4, warmup_steps=300, ema_decay=0.999,
                ckpt_every=1000, eval=held_out)
    policy = loop | dict(model=dict(width=128, heads=4, depth=2, text_depth=2,
                                    stage_channels=(32, 64, 128), blocks_per_stage=2))
    return common.experiment(
        name="small",
        hardware="one NVIDIA H100 or H200",
        command="make data CONFIG=small && make train CONFIG=small",
        data=dict(train_episodes=2000, validation_episodes=100, batch_size=1024, backend="mjx"),
        frame_stride=4,  # an 8-frame clip spans 32 control steps (3.2 s at 10 Hz)
        log_every=100,
        models=dict(
            video=loop | dict(batch_size=64, model=video_net, eval=video_eval),
            unipi=loop | dict(num_steps=2000, batch_size=64, warmup_steps=200, model=video_net,
                              eval=video_eval),
            vlm=loop | dict(model=dict(width=128, heads=4, text_depth=2, fusion_depth=2,
                                       decoder_depth=2, stage_channels=(64, 128),
                                       blocks_per_stage=2, dropout=0.1)),
            goal_policy=policy,
            inverse=policy,
            lang_policy=policy,
            lang_policy_short=policy,
        ),
        plan=dict(beams=2, text_branch=4, video_branch=4, horizon=4, ddim_steps=32, guidance=3.0),
        superres=dict(frames=8, low_height=24, low_width=40, height=48, width=80, base_width=32,
                      channel_mult=(1, 2, 3, 4), num_res_blocks=1, heads=4,
                      text=dict(width=128, depth=2, heads=4), dtype="bfloat16", sample_steps=16,
                      guidance=1.0),
    )
