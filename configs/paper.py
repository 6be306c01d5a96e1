"""paper: the paper's model sizes, clip length and search (Du et al. 2024, App. A), for large
hardware: 16-frame clips, 64 DDIM steps, guidance 5, super-resolved 24x40 -> 48x80.

    make data CONFIG=paper && make train CONFIG=paper    # several GPUs; not run by the project
    make eval CONFIG=paper EVAL_BUNDLE=...               # the paper's evaluation budget

Our setting differs from the paper's in model size (its VLM is PaLM-E 12B) and resolution (its
final stage is 192x320).
"""

from configs import common


def get_config():
    video_net = dict(
        frames=16,
        height=24,
        width=40,
        base_width=128,
        channel_mult=(1, 2, 4),
        num_res_blocks=3,
        heads=8,
        text=dict(width=256, depth=4, heads=8),
        dtype="bfloat16",
        sample_steps=64,  # the paper's DDIM steps
        guidance=5.0,  # and classifier-free guidance scale
    )
    video = dict(num_steps=200_000, batch_size=256, lr=1e-4, warmup_steps=5000, ema_decay=0.9999,
                 ckpt_every=5000, model=video_net,
                 eval=dict(num_examples=2048, batch_size=512, num_clips=32, ddim_steps=64,
                           guidance=5.0))
    loop = dict(num_steps=100_000, batch_size=1024, lr=1e-4, warmup_steps=2000, ema_decay=0.9999,
                ckpt_every=5000, eval=dict(num_examples=2048, batch_size=512))
    policy = loop | dict(model=dict(width=256, heads=8, depth=4, text_depth=4,
                                    stage_channels=(64, 128, 256), blocks_per_stage=3,
                                    dropout=0.1))
    return common.experiment(
        name="paper",
        hardware="several GPUs (not run by the project)",
        command="make data CONFIG=paper && make train CONFIG=paper",
        data=dict(train_episodes=10000, validation_episodes=500, batch_size=2048, backend="mjx"),
        frame_stride=4,
        log_every=500,
        models=dict(
            video=video,
            unipi=video,
            vlm=loop | dict(model=dict(width=512, heads=8, text_depth=4, fusion_depth=6,
                                       decoder_depth=6, stage_channels=(128, 256),
                                       blocks_per_stage=3, dropout=0.1)),
            goal_policy=policy,
            inverse=policy,
            lang_policy=policy,
            lang_policy_short=policy,
        ),
        # Algorithm 1 as the paper runs it: B2 A4 D4, H16, 64 DDIM steps, guidance 5, value clip
        # 50 steps to go over 16-frame clips at stride 4 (in clips of progress: 50 / 64).
        plan=dict(beams=2, text_branch=4, video_branch=4, horizon=16, ddim_steps=64, guidance=5.0,
                  value_clip=0.78125),
        # `make eval EVAL_CONFIG=paper`: the paper's planner settings unchanged, 50 episodes per
        # cell, Table 3's horizons 1, 2, 4, 16 (a GPU); every other field is python -m eval's
        # default, the paper's budget (eval.tabletop.PAPER_BUDGET).
        tables=dict(budget_name="paper", bundle="bundles/cpu"),
        # The 2x super-resolution stage, 24x40 -> 48x80 (the paper goes on to 192x320).
        superres=dict(frames=16, low_height=24, low_width=40, height=48, width=80, base_width=64,
                      channel_mult=(1, 2, 4, 4), num_res_blocks=2, heads=8,
                      text=dict(width=256, depth=4, heads=8), dtype="bfloat16", sample_steps=32,
                      guidance=1.0),
    )
