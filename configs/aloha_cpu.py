"""aloha_cpu: the bimanual kitchen (two ViperX-300-like arms stacking bowls, cups and utensils) at
the tabletop's `cpu` sizes, on a 2-core x86-64 CPU, no GPU.

    make data CONFIG=aloha_cpu     # expert episodes on MuJoCo's C engine, four views per step
    make train CONFIG=aloha_cpu    # every model, workdirs/aloha_cpu
    make eval-aloha                # the kitchen's execution table

Each dataset step is five 50 Hz control ticks (envs.aloha.episodes); a frame holds the four views
(top, front, left wrist, right wrist) concatenated on channels (12). The video model generates all
four; the VLM policy and value read the top and front views (the first 6 channels), as in the
paper; the policies regress the 14 joint targets (radians; grippers 0-1) from the 14 joint
positions. The planner discards clips whose value jumps by more than 15 steps, the paper's ALOHA
threshold. Networks and loops are configs/cpu.py's, with the kitchen's channels and action size,
and smaller batches and held-out sets for frames four times as large.
"""

from configs import common, cpu


def get_config():
    sizes = cpu.get_config().models
    # The kitchen's goals run to 18 words: 24 tokens leave room for BOS/EOS. The policies read
    # the 14 targets in force (the setpoint, as Language Table's effector target) and the 14
    # joint positions (ACT's observation), and regress each joint target as its offset from the
    # targets in force (so the head's zero keeps the setpoint: the env's idle action), up to
    # 0.4 rad (0.4 of the gripper's range) per dataset step: 99.9% of the expert's changes.
    policy = dict(channels=12, action_dim=14, action_scale=0.4, text_len=24,
                  state_keys=("joint_targets", "joints"), state_dim=28, action_relative=True,
                  # The goal frame's joints, read off its views; weighted so that the action's
                  # loss (offsets of a few hundredths of a radian) is not drowned by it.
                  aux_keys=("joints",), aux_weight=0.05)
    video_eval = dict(num_examples=256, batch_size=64, num_clips=32)
    held_out = dict(num_examples=512, batch_size=128)

    def entry(model, network, **loop):
        base = sizes[model].to_dict()
        return base | loop | dict(model=base["model"] | network)

    return common.experiment(
        name="aloha_cpu",
        hardware="a 2-core x86-64 CPU, no GPU",
        command="make data CONFIG=aloha_cpu && make train CONFIG=aloha_cpu",
        data=dict(
            domain="aloha",
            train_episodes=100,
            validation_episodes=8,
            batch_size=1,
            backend="cpu",
            max_steps=3000,  # 50 Hz control ticks (60 s)
            supersample=1,  # one ray per pixel: 5x the views/s of 2x2 (bench_aloha_cpu)
        ),
        frame_stride=3,  # a 4-frame clip spans 12 dataset steps = 60 ticks (1.2 s)
        log_every=50,
        models=dict(
            video=entry("video", dict(channels=12), batch_size=16,
                        eval=sizes.video.eval.to_dict() | video_eval),
            unipi=entry("unipi", dict(channels=12), batch_size=16,
                        eval=sizes.unipi.eval.to_dict() | video_eval),
            vlm=entry("vlm", dict(channels=6, goal_len=24), eval=held_out),
            # The steps the shipped bundle's policies trained for; the inverse model regresses
            # the mean action between frames (the tabletop's 5-action chunk is not tried here).
            # The goal policy keeps the keypoint network (the tabletop's reads blocks and a
            # pusher off a top-down board): the inverse model's loop and network, one action.
            goal_policy=entry("inverse", policy | dict(chunk=1), batch_size=32, eval=held_out,
                              num_steps=2000),
            inverse=entry("inverse", policy | dict(chunk=1), batch_size=32, eval=held_out,
                          num_steps=2000),
            lang_policy=entry("lang_policy", policy, batch_size=32, eval=held_out,
                              num_steps=1000),
            lang_policy_short=entry("lang_policy_short", policy, batch_size=32, eval=held_out,
                                    num_steps=1000),
        ),
        # The value clip in clips of progress: the paper's ALOHA 15 steps to go over this 12-step
        # clip (4 frames, stride 3) are 1.25 clips.
        plan=cpu.get_config().plan.to_dict() | dict(value_clip=1.25),
        # `make eval EVAL_CONFIG=aloha_cpu` (python -m eval.aloha): ten episodes per method with
        # a greedy search (one beam, H 1: A 2 x D 2 clips per replan) take about 25 min on the
        # 2-core CPU (5 min per five episodes of a VLP method); the execution setting's B 2, H 2
        # (16 clips per replan) is four times the clips. Flags given win.
        tables=dict(
            bundle="bundles/aloha_cpu",
            episodes=dict(execution=10),
            execution=dict(beams=1, horizon=1),
        ),
    )
