"""tiny: the test suite's size, on any CPU. Trains nothing useful; it runs every real entry point in
seconds per model.

    make data CONFIG=tiny && make train CONFIG=tiny
    python -m train --config tiny --model video --workdir workdirs/tiny --config.num_steps=5
"""

from configs import common


def get_config():
    video_net = dict(
        arch="dit",  # the shipped bundles' patch transformer (configs/cpu.py), a sixth as wide
        residual=True,
        frames=4,
        height=24,
        width=40,
        dit=dict(width=32, depth=1, heads=2, patch=(4, 4), mlp_ratio=2),
        text=dict(width=32, depth=1, heads=2),
        dtype="float32",
        sample_steps=16,
        guidance=2.0,
    )
    held_out = dict(num_examples=8, batch_size=8)
    video = dict(num_steps=20, batch_size=8, lr=1e-3, warmup_steps=2, ema_decay=0.5, ckpt_every=20,
                 model=video_net, eval=held_out | dict(num_clips=8, ddim_steps=2, guidance=2.0))
    policy = dict(num_steps=20, batch_size=8, lr=1e-3, warmup_steps=2, ema_decay=0.5, ckpt_every=20,
                  eval=held_out, model=dict(width=32, heads=2, depth=1, text_depth=1,
                                            stage_channels=(16, 32), blocks_per_stage=1))
    vlm_net = dict(width=32, heads=2, text_depth=1, fusion_depth=1, decoder_depth=1,
                   stage_channels=(16, 32), blocks_per_stage=1)
    return common.experiment(
        name="tiny",
        hardware="any CPU (the tests run it on 2 cores)",
        command="make data CONFIG=tiny && make train CONFIG=tiny",
        data=dict(train_episodes=24, validation_episodes=8, batch_size=32, backend="cpu"),
        frame_stride=4,
        log_every=5,
        models=dict(
            video=video,
            unipi=video,
            vlm=policy | dict(model=vlm_net),
            goal_policy=policy,
            inverse=policy,
            lang_policy=policy,
            lang_policy_short=policy,
        ),
        plan=dict(beams=2, text_branch=2, video_branch=2, horizon=2, ddim_steps=2, guidance=2.0),
        superres=dict(frames=4, low_height=24, low_width=40, height=48, width=80, base_width=16,
                      channel_mult=(1, 2), num_res_blocks=1, heads=2,
                      text=dict(width=32, depth=1, heads=2), dtype="float32", sample_steps=8,
                      guidance=1.0),
    )
