"""cpu: the shipped bundle (`bundles/cpu`), every model trained on a 2-core x86-64 CPU, no GPU.

    make data CONFIG=cpu     # 1000 + 64 expert episodes on MuJoCo's C engine
    make train CONFIG=cpu    # every model, workdirs/cpu (wall times: results/train_cpu.json)
    make bundle CONFIG=cpu   # bundles/cpu (EMA params, bfloat16)
    make eval                # the tables at the `tables` budget below

The video model is a patch transformer on residual clips (the U-Net is slower per quality on a
CPU); float32, since bfloat16 is not faster through XLA on a CPU.
"""

from configs import common


def get_config():
    video_net = dict(
        arch="dit",
        residual=True,
        frames=4,  # S: frames after the first, `frame_stride` control steps apart
        height=24,
        width=40,
        dit=dict(width=192, depth=4, heads=4, patch=(4, 4), mlp_ratio=4),
        text=dict(width=64, depth=1, heads=2),
        dtype="float32",
        sample_steps=8,  # DDIM steps
        guidance=2.0,  # classifier-free guidance scale
    )
    video_eval = dict(num_examples=1024, batch_size=256, num_clips=64, ddim_steps=8, guidance=2.0)
    policy_net = dict(
        width=64, heads=4, depth=2, text_depth=1, stage_channels=(32, 64), blocks_per_stage=1
    )
    held_out = dict(num_examples=1024, batch_size=256)
    # The goal policy reads, then acts (vlp_jax.models.policy, "reader"): a keypoint reader of
    # the 8 blocks and the pusher and their headings (30000 steps on the dataset's frames: 0.27 cm
    # held-out, the 8000-step reader 0.57), then an MLP on its
    # readings of the observation and the goal frame, the effector and the steps left to the
    # goal frame (the MLP's steps cost milliseconds, so it takes many).
    reader_net = policy_net | dict(
        arch="reader", width=128, reader_extent=common.TABLETOP_IMAGE_EXTENT,
        state_keys=("effector_translation", "effector_target", "goal_steps"), state_dim=5,
        goal_steps=True, goal_steps_scale=5, reader_steps=30000, reader_batch=64,
        reader_yaw=0.01, reader_yaw_orders=common.TABLETOP_READER_YAW_ORDERS,
    )
    # The goal policy and inverse dynamics: their convs find the pusher late, so they train longer.
    low_level = dict(num_steps=1200, batch_size=64, lr=1e-3, warmup_steps=50, ema_decay=0.99,
                     ckpt_every=400, model=policy_net, eval=held_out)
    # The language policies: at 600 steps they beat the mean action by only 14% / 17% (issue 20
    # asks 20%); they read the instruction's block and place off the text, so they train longer.
    language = dict(num_steps=1800, batch_size=64, lr=1e-3, warmup_steps=50, ema_decay=0.99,
                    ckpt_every=300, model=policy_net, eval=held_out)
    # The planner's search at this size, written once: the demo's and `python -m plan`'s (with H 4)
    # and every table's (each table sets its own horizon). Its value clip is the bundle's (export
    # records the paper's 0.78125 clips: 15.6 steps to go of a 20-step clip).
    search = dict(beams=2, text_branch=2, video_branch=2, ddim_steps=8, guidance=2.0)
    return common.experiment(
        name="cpu",
        hardware="a 2-core x86-64 CPU, no GPU",
        command="make data CONFIG=cpu && make train CONFIG=cpu && make bundle CONFIG=cpu",
        data=dict(train_episodes=1000, validation_episodes=64, batch_size=256, backend="cpu"),
        frame_stride=5,  # a 4-frame clip spans 20 control steps (2 s at 10 Hz)
        log_every=50,
        models=dict(
            video=dict(num_steps=1600, batch_size=24, lr=5e-4, warmup_steps=100,
                       ema_decay=0.995, ckpt_every=250, model=video_net, eval=video_eval),
            # UniPi: the same network on the long-horizon goal, trained shorter.
            unipi=dict(num_steps=500, batch_size=24, lr=5e-4, warmup_steps=50,
                       ema_decay=0.99, ckpt_every=250, model=video_net, eval=video_eval),
            vlm=dict(
                num_steps=1200, batch_size=64, lr=1e-3, warmup_steps=100, ema_decay=0.995,
                ckpt_every=250, eval=held_out,
                model=dict(width=96, heads=4, text_depth=1, fusion_depth=2, decoder_depth=1,
                           stage_channels=(32, 64), blocks_per_stage=1),
            ),
            goal_policy=low_level | dict(num_steps=20000, batch_size=512, ckpt_every=2000,
                                         warmup_steps=200, model=reader_net),
            # The inverse model regresses the 5 actions between two plan frames (an action
            # chunk) and the loop executes them in order: on the expert's own frames it completes
            # 40 / 50 / 35% of held-out boards where their mean, repeated, completed none.
            inverse=low_level | dict(model=policy_net | dict(chunk=5)),
            lang_policy=language,
            lang_policy_short=language,
        ),
        plan=search | dict(horizon=4),
        # `make eval`: the budget that fits 2 CPU cores in about 2 hours (sized from `make
        # eval-cost`, results/replan_cost.json); every table names it.
        tables=dict(
            bundle="bundles/cpu",  # what `make eval` evaluates unless EVAL_BUNDLE says otherwise
            budget_name="cpu",
            num_envs=1,  # one board at a time plans faster per board here than ten
            search=search,
            video_plans=dict(horizon=4),
            execution=dict(max_steps=200),
            episodes=dict(execution=10, extraction=10, video_accuracy=50, budget=10, horizon=10),
            horizons=(1, 2, 4),  # H 16 costs four times H 4 per plan
            sweep_measures=("video",),  # the sweeps' execution rows are left out at this budget
        ),
    )
