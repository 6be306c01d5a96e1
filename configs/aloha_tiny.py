"""aloha_tiny: the bimanual kitchen at the test suite's size, on any CPU: a handful of expert
episodes and networks that train in seconds; it trains nothing useful.

    make data CONFIG=aloha_tiny && make train CONFIG=aloha_tiny
"""

from configs import common, tiny


def get_config():
    sizes = tiny.get_config().models
    # The kitchen's goals run to 18 words: 24 tokens leave room for BOS/EOS.
    four_views, two_views = dict(channels=12), dict(channels=6, goal_len=24)
    # The policies read the 14 targets in force (the setpoint) and the 14 joint positions, and
    # regress each joint target as its offset from the targets in force (configs/aloha_cpu.py).
    policy = dict(channels=12, action_dim=14, action_scale=0.4, text_len=24,
                  state_keys=("joint_targets", "joints"), state_dim=28, action_relative=True,
                  # The goal frame's joints, read off its views; weighted so that the action's
                  # loss (offsets of a few hundredths of a radian) is not drowned by it.
                  aux_keys=("joints",), aux_weight=0.05)

    def entry(model, network):
        return sizes[model].to_dict() | dict(model=sizes[model].model.to_dict() | network)

    return common.experiment(
        name="aloha_tiny",
        hardware="any CPU (the tests run it on 2 cores)",
        command="make data CONFIG=aloha_tiny && make train CONFIG=aloha_tiny",
        data=dict(domain="aloha", train_episodes=2, validation_episodes=1, batch_size=1,
                  backend="cpu", max_steps=3000, supersample=1),
        frame_stride=3,
        log_every=5,
        models=dict(
            video=entry("video", four_views),
            unipi=entry("unipi", four_views),
            vlm=entry("vlm", two_views),
            goal_policy=entry("goal_policy", policy),
            inverse=entry("inverse", policy),
            lang_policy=entry("lang_policy", policy),
            lang_policy_short=entry("lang_policy_short", policy),
        ),
        # value_clip in clips of progress: aloha_cpu's 1.25 (15 steps of a 12-step clip).
        plan=dict(beams=2, text_branch=2, video_branch=2, horizon=2, ddim_steps=2, guidance=2.0,
                  value_clip=1.25),
    )
