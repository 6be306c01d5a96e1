"""aloha_cpu: the bimanual kitchen (two ViperX-300-like arms stacking bowls, cups and utensils) at
the size of the tabletop's `cpu` bundle, on a 2-core x86-64 CPU, no GPU.

    make data CONFIG=aloha_cpu     # expert episodes on MuJoCo's C engine, four views per step
    make train CONFIG=aloha_cpu    # every model, workdirs/aloha_cpu

Each dataset step is five 50 Hz control ticks (envs.aloha_generate); a frame holds the four views
(top, front, left wrist, right wrist) concatenated on channels (12). The video model generates all
four; the VLM policy and value read the top and front views (the first 6 channels), as in the
paper; the policies regress the 14 joint targets (radians; grippers 0-1). The planner discards
clips whose value jumps by more than 15 steps, the paper's ALOHA threshold.
"""

from configs import common


def get_config():
    video_net = dict(
        channels=12,
        arch="dit",
        residual=True,
        frames=4,
        height=24,
        width=40,
        dit=dict(width=192, depth=4, heads=4, patch=(4, 4), mlp_ratio=4),
        text=dict(width=64, depth=1, heads=2),
        dtype="float32",
        sample_steps=8,
        guidance=2.0,
    )
    video_eval = dict(num_examples=256, batch_size=64, num_clips=32, ddim_steps=8, guidance=2.0)
    # Joint targets span about +-pi: the tanh head's bound.
    policy_net = dict(channels=12, action_dim=14, action_scale=3.2, text_len=24,
                      width=64, heads=4, depth=2,
                      text_depth=1, stage_channels=(32, 64), blocks_per_stage=1)
    held_out = dict(num_examples=512, batch_size=128)
    low_level = dict(num_steps=1200, batch_size=32, lr=1e-3, warmup_steps=50, ema_decay=0.99,
                     ckpt_every=400, model=policy_net, eval=held_out)
    return common.experiment(
        name="aloha_cpu",
        hardware="a 2-core x86-64 CPU, no GPU",
        command="make data CONFIG=aloha_cpu && make train CONFIG=aloha_cpu",
        data=dict(domain="aloha", train_episodes=100, validation_episodes=8, batch_size=1,
                  backend="cpu", max_steps=3000,  # 50 Hz control ticks (60 s)
                  supersample=1),  # one ray per pixel: 5x the views/s of 2x2 (bench_aloha_cpu)
        frame_stride=3,  # a 4-frame clip spans 12 dataset steps = 60 ticks (1.2 s)
        log_every=50,
        models=dict(
            video=dict(num_steps=1600, batch_size=16, lr=5e-4, warmup_steps=100,
                       ema_decay=0.995, ckpt_every=250, model=video_net, eval=video_eval),
            unipi=dict(num_steps=500, batch_size=16, lr=5e-4, warmup_steps=50,
                       ema_decay=0.99, ckpt_every=250, model=video_net, eval=video_eval),
            vlm=dict(
                num_steps=1200, batch_size=64, lr=1e-3, warmup_steps=100, ema_decay=0.995,
                ckpt_every=250, eval=held_out,
                # goal_len: the kitchen's goals run to 18 words (BOS/EOS included: 20 tokens)
                model=dict(channels=6, goal_len=24, width=96, heads=4, text_depth=1, fusion_depth=2,
                           decoder_depth=1, stage_channels=(32, 64), blocks_per_stage=1),
            ),
            goal_policy=low_level,
            inverse=low_level,
            lang_policy=low_level | dict(num_steps=600),
            lang_policy_short=low_level | dict(num_steps=600),
        ),
        plan=dict(beams=2, text_branch=2, video_branch=2, horizon=4, ddim_steps=8, guidance=2.0,
                  value_clip=15.0),
    )
