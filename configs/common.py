"""What every experiment shares, and `experiment(...)`, which an experiment file calls.

An experiment file names what differs between sizes (data volume, network sizes, loop lengths);
the values here are the rest. Each model's config comes out as
`LOOP | the file's loop keys | {"model": family defaults | the file's network, "eval": ..., ...}`,
and `train.configs.get_config(model, name)` adds its dataset section from the registry (which text
conditions it).
"""

from __future__ import annotations

import copy

import ml_collections

from envs.tabletop import constants as _tabletop
from vlp_jax import registry

# The tabletop camera's image extent (x top, x bottom, y left, y right; metres): the pixel grid
# of a "reader" policy's keypoints.
TABLETOP_IMAGE_EXTENT = tuple(float(v) for v in _tabletop.IMAGE_EXTENT)
# The rotational symmetry of each of a tabletop reader's points (the 8 blocks, then the pusher):
# a cube looks the same every quarter turn, a moon only after a whole one, the pusher has no
# heading. The reader's heading target is (cos n*yaw, sin n*yaw).
TABLETOP_READER_YAW_ORDERS = tuple(4 if s == "cube" else 1 for _, s in _tabletop.BLOCKS) + (0,)

# Loop keys of `train.loop` every model shares.
LOOP = dict(weight_decay=1e-4, grad_clip=1.0, keep_checkpoints=2, seed=0)

# Network defaults per family (`vlp_jax.models.<family>`); an experiment sets the sizes.
NETWORK = {
    "video": dict(
        stage="video",  # the base stage: first frame + text -> clip
        text=dict(vocab_size=512, max_len=48),  # vocab_size: the trainer sets the tokenizer's
        cond_drop=0.1,  # probability of the null text in training (classifier-free guidance)
        min_snr_gamma=5.0,  # None: plain v-MSE
        logsnr_min=-20.0,
        logsnr_max=20.0,
        norm_groups=8,
        cross_attention=True,
        arch="unet",  # "unet" (vlp_jax.models.unet) or "dit" (vlp_jax.models.dit)
        # True: diffuse the clip's difference from the first frame, so an untrained model and a
        # few-step sampler keep the static board exact.
        residual=False,
    ),
    "vlm": dict(
        vocab_size=128,  # the trainer sets the tokenizer's
        image_size=(24, 40),
        goal_len=16,  # long-horizon goal tokens, BOS/EOS included
        action_len=12,  # short-horizon instruction tokens, BOS/EOS included
        mlp_ratio=4,
        dropout=0.0,
        value_scale=100.0,  # steps-to-go are regressed as steps / value_scale
        value_loss_weight=1.0,
    ),
    "policy": dict(
        image_size=(24, 40),
        action_dim=2,
        action_scale=0.1,  # metres per unit of normalised action; also the per-axis bound
        mlp_ratio=4,
        dropout=0.0,
        vocab_size=128,  # language policies: the trainer sets the tokenizer's
        text_len=16,
        # Full-resolution convs with coordinate channels and a spatial softmax, plus the
        # effector's position and setpoint on the tabletop (Language Table's observation); see
        # vlp_jax.models.policy. A scene with other proprioception sets its own.
        arch="keypoints",
        keypoints=32,
        state_keys=("effector_translation", "effector_target"),
        state_dim=4,
        action_relative=False,
        # No auxiliary head on the tabletop (aux_keys absent): reading the pusher's and blocks'
        # state off the keypoints beside the action (aux_keys=("effector_translation",
        # "block_poses"), aux_weight=1.0, 3000 steps) left the goal policy's held-out action
        # error at 1.07 cm against 0.985 cm without (README, "Executors"). The kitchen's
        # policies use one (configs/aloha_cpu.py).
    ),
}

# The tabletop dataset's fixed settings (`python -m envs.generate`).
DATA = dict(
    domain="tabletop",  # the scene: "tabletop" (envs.tabletop.env) or "aloha" (envs.aloha.env)
    max_steps=600,  # expert step budget per episode (60 s at 10 Hz)
    image_shape=(24, 40),
    supersample=2,  # rendered at 2x and box-filtered
    seed=0,
    task="",  # "": all three long-horizon tasks, uniformly; or one of envs.tabletop.tasks.TASKS
)


def _merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def experiment(
    name: str,
    hardware: str,
    command: str,
    data: dict,
    frame_stride: int,
    log_every: int,
    models: dict,
    plan: dict | None = None,
    tables: dict | None = None,
    superres: dict | None = None,
) -> ml_collections.ConfigDict:
    """The experiment's ConfigDict; `models` holds one entry per registry model, each with its
    loop keys, `model` (the network sizes) and `eval`. Missing `eval_every` is `num_steps`
    (held-out metrics once, after the last step). `superres` is the network of the video model's
    2x super-resolution stage (`vlp_jax.models.superres`), where the experiment has one."""
    missing = sorted(set(registry.MODEL_NAMES) - set(models))
    unknown = sorted(set(models) - set(registry.MODEL_NAMES))
    if missing or unknown:
        raise ValueError(f"config {name!r}: models missing {missing}, unknown {unknown}")
    built = {}
    for model, entry in models.items():
        spec = registry.get(model)
        network = _merge(NETWORK[spec.family], entry["model"]) | {"name": name}
        if spec.family == "policy":
            network["kind"] = spec.kind
        if spec.family == "video":
            # The video model names its text by its role: VLP's text actions, or UniPi's goal.
            network["text_source"] = "action" if spec.text == "instruction" else "goal"
        loop = _merge(LOOP, {k: v for k, v in entry.items() if k != "model"})
        loop.setdefault("eval_every", loop["num_steps"])
        built[model] = loop | {"log_every": log_every, "model": network}
    c = dict(
        name=name,
        hardware=hardware,
        command=command,
        data=_merge(DATA, data) | {"name": name},
        frame_stride=frame_stride,
        models=built,
    )
    if plan is not None:
        c["plan"] = plan
    if tables is not None:
        c["tables"] = tables
    if superres is not None:
        c["superres"] = _merge(NETWORK["video"], superres) | dict(
            name=name, stage="superres", text_source="action"
        )
    return ml_collections.ConfigDict(c)
