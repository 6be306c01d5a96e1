"""What a goal policy could do with perfect perception: the tabletop's state-oracle executor.

    python -m eval.state_oracle --data data/cpu --out results/executor_cpu/state_oracle.json

`oracle_plan` asks a goal policy to follow the expert's own frames from images. This asks how far
the same plan takes a policy that reads the truth: an MLP (3 x 512, GELU) trained on the dataset's
true states -- the 8 blocks' (x, y) and the pusher's position and setpoint now, the blocks and the
pusher in the goal frame h steps ahead, their difference and h / spacing -- to the expert's action,
then run exactly as `oracle_plan` runs (the expert rolled out from the world at every replan, its
state every `spacing` steps as the plan frames, `frames` of them, then replan), on the held-out
boards. It also prints the expert's own completion when the block positions it reads carry
Gaussian noise (`--noise`, metres per axis): how precisely a policy must see the blocks.

A read-then-act goal policy ("reader" arch) that matches this row has nothing left to learn but
perception. Prints a table; writes the JSON (command, seed, hardware) with --out.
"""

from __future__ import annotations

import argparse
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs.tabletop import constants as C
from eval import follow, waypoints
from eval.closed_loop import Chunk, LoopConfig
from vlp_jax import checks, data, errors, hardware

RESET_SEED = waypoints.RESET_SEED  # the evaluation's held-out boards
_CENTRE = np.asarray(C.BOARD_CENTER, np.float32)
_HALF = np.array([(C.X_MAX - C.X_MIN) / 2, (C.Y_MAX - C.Y_MIN) / 2], np.float32)


def features(blocks, pusher, setpoint, goal_blocks, goal_pusher, steps, spacing,
             next_goal=None) -> np.ndarray:
    """The MLP's input f32 [B, 57] from blocks [B, 8, 2], pusher / setpoint [B, 2], the goal
    frame's blocks and pusher and the steps left to it [B] (metres, board units inside); with
    `next_goal` (the next plan frame's blocks and pusher), f32 [B, 93]: also that frame and its
    difference from the goal frame."""
    unit = lambda xy: (np.asarray(xy, np.float32) - _CENTRE) / _HALF
    n = len(steps)
    now = np.concatenate([unit(blocks).reshape(n, -1), unit(pusher)], -1)
    goal = np.concatenate([unit(goal_blocks).reshape(n, -1), unit(goal_pusher)], -1)
    left = np.asarray(steps, np.float32)[:, None] / spacing
    parts = [now, unit(setpoint), goal, goal - now, left]
    if next_goal is not None:
        nxt = np.concatenate([unit(next_goal[0]).reshape(n, -1), unit(next_goal[1])], -1)
        parts += [nxt, nxt - goal]
    return np.concatenate(parts, -1).astype(np.float32)


class MLP(nn.Module):
    @nn.compact
    def __call__(self, x):
        for _ in range(3):
            x = nn.gelu(nn.Dense(512)(x))
        return nn.Dense(2)(x)


def train_mlp(ds: data.FlatDataset, steps: int, spacing: int, seed: int, batch: int = 512,
              next_frame: bool = False):
    """(params, apply) of the MLP, Adam with cosine decay, on goals 1..spacing steps ahead (and
    with `next_frame`, the frame `spacing` steps after the goal, clipped to the episode)."""
    blocks = ds.state["block_poses"][..., :2]
    pusher, setpoint = ds.state["effector_translation"], ds.state["effector_target"]
    rng = np.random.default_rng(seed)

    def sample(n):
        t = rng.integers(0, ds.num_steps, n)
        t = t[ds.episode_end[t] > t]
        h = 1 + rng.integers(0, np.minimum(ds.episode_end[t] - t, spacing))
        g = t + h
        nxt = None
        if next_frame:
            g2 = np.minimum(g + spacing, ds.episode_end[t])
            nxt = (blocks[g2], pusher[g2])
        x = features(blocks[t], pusher[t], setpoint[t], blocks[g], pusher[g], h, spacing, nxt)
        return x, ds.action[t] / C.ACTION_LIMIT

    model = MLP()
    params = model.init(jax.random.PRNGKey(seed), sample(8)[0])
    tx = optax.adam(optax.cosine_decay_schedule(1e-3, steps, 0.02))
    opt = tx.init(params)

    @jax.jit
    def update(p, o, x, y):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((model.apply(p, x) - y) ** 2))(p)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, loss

    for _ in range(steps):
        params, opt, _ = update(params, opt, *sample(batch))
    apply = jax.jit(model.apply)
    return params, lambda x: np.asarray(apply(params, x)) * C.ACTION_LIMIT


def follow_rows(act, ds: data.FlatDataset, spacing: int, seed: int, pairs: int = 2048,
                next_frame: bool = False) -> dict:
    """`eval.follow`'s gain and direction agreement of the MLP on held-out expert pairs 1,
    `spacing` and 2 * `spacing` steps apart (true states in, the expert's action at t out)."""
    blocks = ds.state["block_poses"][..., :2]
    pusher, setpoint = ds.state["effector_translation"], ds.state["effector_target"]
    rows = {}
    for h in (1, spacing, 2 * spacing):
        t = data.sample_inverse(ds, np.random.default_rng((seed, h)), pairs, h)["index"]
        g2 = np.minimum(t + h + spacing, ds.episode_end[t])
        x = features(blocks[t], pusher[t], setpoint[t], blocks[t + h], pusher[t + h],
                     np.full(len(t), h), spacing, (blocks[g2], pusher[g2]) if next_frame else None)
        rows[f"state-oracle MLP, goal {h} steps ahead"] = follow.compare(act(x), ds.action[t])
    return rows


def oracle_replanner(act, frames: int, spacing: int, blocks_noise: float = 0.0,
                     goal_pusher_noise: float = 0.0, seed: int = 0, read=None,
                     next_frame: bool = False):
    """The state-oracle's Replanner: the expert's rollout from the world as it is, its state
    every `spacing` steps as the plan, the MLP toward each for `spacing` steps. With noise (m
    per axis), the MLP reads the blocks (now and in the goal frame) and the goal frame's pusher
    as a reader would, with fresh Gaussian errors at every step (the pusher now and its setpoint
    stay exact: the policy reads them from proprioception). With `read` (images uint8
    [N, H, W, 3] -> positions [N, 9, 2]: the 8 blocks, then the pusher; a goal policy's reader)
    it reads the blocks now, and the goal frame's blocks and pusher, off the rendered frames
    instead: the reader's own errors, systematic ones included, in place of noise. With
    `next_frame` the MLP also sees the plan frame after its goal (the expert is rolled out one
    frame further, as a plan of more than `frames` frames gives it)."""
    noise_rng = np.random.default_rng(seed)

    def noisy(xy, std):
        xy = np.asarray(xy, np.float32)
        return xy + std * noise_rng.standard_normal(xy.shape).astype(np.float32) if std else xy

    def replan(env, obs, rng) -> Chunk:
        seed = int(jax.random.randint(rng, (), 0, 2**31 - 1))
        saved, expert, goals = env._state, env.expert(jax.random.PRNGKey(seed)), []
        try:
            for t in range((frames + next_frame) * spacing):
                env._state = env._step(env._state, jnp.asarray(expert.act(env._state.obs)))
                if (t + 1) % spacing == 0:
                    o = env._state.obs
                    if read is None:
                        goals.append((np.asarray(o["block_poses"])[..., :2],
                                      np.asarray(o["effector_translation"])))
                    else:
                        points = read(np.asarray(o["image"]))
                        goals.append((points[:, :C.NUM_BLOCKS], points[:, C.NUM_BLOCKS]))
        finally:
            env._state = saved

        def step(i, o):
            blocks, pusher = goals[i // spacing]
            left = np.full(env.num_envs, spacing - i % spacing)
            now = (np.asarray(o["block_poses"])[..., :2] if read is None
                   else read(np.asarray(o["image"]))[:, :C.NUM_BLOCKS])
            nxt = None
            if next_frame:
                nb, npush = goals[i // spacing + 1]
                nxt = (noisy(nb, blocks_noise), noisy(npush, goal_pusher_noise))
            return act(features(noisy(now, blocks_noise),
                                o["effector_translation"], o["effector_target"],
                                noisy(blocks, blocks_noise), noisy(pusher, goal_pusher_noise),
                                left, spacing, nxt))

        return Chunk(frames * spacing, step)

    return replan


def noisy_expert(noise: float, chunk: int, seed: int):
    """The expert reading block positions with Gaussian noise of `noise` m per axis, each step."""
    rng = np.random.default_rng(seed)

    def replan(env, obs, key) -> Chunk:
        expert = env.expert(key)

        def step(i, o):
            poses = np.array(o["block_poses"])
            poses[..., :2] += noise * rng.standard_normal(poses[..., :2].shape)
            return expert.act({**o, "block_poses": poses.astype(np.float32)})

        return Chunk(chunk, step)

    return replan


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.state_oracle",
                                description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="tabletop dataset (its train split)")
    p.add_argument("--steps", type=int, default=20000, help="MLP training steps (batch 512)")
    p.add_argument("--episodes", type=int, default=20, help="held-out boards per task")
    p.add_argument("--frames", type=int, default=4, help="plan frames executed per replan")
    p.add_argument("--spacing", type=int, default=5, help="control steps per plan frame")
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--noise", type=float, nargs="*", default=[0.005, 0.01],
                   help="noise std (m per axis) of the noisy-expert rows")
    p.add_argument("--reading-noise", type=float, nargs=2, action="append", default=[],
                   metavar=("BLOCKS", "GOAL_PUSHER"),
                   help="an extra state-oracle row whose MLP reads the blocks and the goal "
                        "frame's pusher with this noise (m per axis); repeatable")
    p.add_argument("--reader", metavar="WORKDIR",
                   help="an extra state-oracle row whose MLP reads the blocks and the goal "
                        "frame's pusher through the reader of WORKDIR's goal policy")
    p.add_argument("--next-frame", action="store_true",
                   help="the MLP also sees the plan frame after its goal frame")
    p.add_argument("--seed", type=checks.seed, default=0)
    p.add_argument("--out", help="JSON to write (default: print only)")
    args = p.parse_args(argv)
    for name in ("steps", "episodes", "frames", "spacing", "max_steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(not 0 <= s < 0.1 for s in args.noise):
        raise ValueError(f"--noise values must be in [0, 0.1) m, got {args.noise}")
    if any(not 0 <= s < 0.1 for pair in args.reading_noise for s in pair):
        raise ValueError(f"--reading-noise values must be in [0, 0.1) m, got {args.reading_noise}")
    start = time.time()
    ds = data.load_flat(args.data, data.TRAIN_SPLIT, progress=False)
    if "block_poses" not in ds.state:
        raise ValueError(f"{args.data} is not a tabletop dataset (no block_poses)")
    nf = args.next_frame
    _, act = train_mlp(ds, args.steps, args.spacing, args.seed, next_frame=nf)
    train_s = time.time() - start
    val = data.load_flat(args.data, data.EVAL_SPLIT, progress=False)
    following = follow_rows(act, val, args.spacing, args.seed, next_frame=nf)
    print(follow.table(following))
    loop = LoopConfig(max_steps=args.max_steps, frames_per_plan=args.frames,
                      calls_per_frame=args.spacing)
    name = "state oracle (MLP on true states" + (", next frame too)" if nf else ")")
    rows = {name: oracle_replanner(act, args.frames, args.spacing, next_frame=nf)}
    rows |= {
        f"state oracle reading the blocks with {100 * b:g} cm and the goal's pusher with "
        f"{100 * g:g} cm noise": oracle_replanner(act, args.frames, args.spacing, b, g, args.seed,
                                                  next_frame=nf)
        for b, g in args.reading_noise
    }
    if args.reader:
        from eval.models import load_models
        from train.policy import read_frames

        part = load_models(args.reader).goal_policy
        if part is None or part.config.get("arch") != "reader":
            raise ValueError(f"{args.reader} holds no read-then-act goal policy")
        read = lambda images: read_frames(part.config, part.params["reader"], images)  # noqa
        rows[f"state oracle reading through the reader of {args.reader}"] = oracle_replanner(
            act, args.frames, args.spacing, seed=args.seed, read=read, next_frame=nf)
    rows |= {f"expert, blocks read with {100 * s:g} cm noise": noisy_expert(
        s, args.frames * args.spacing, args.seed) for s in args.noise}
    out = {"rows": {}, "_meta": {
        "command": "python -m eval.state_oracle " + " ".join(sys.argv[1:] if argv is None
                                                              else argv),
        "reset_seed": RESET_SEED, "seed": args.seed, "mlp_steps": args.steps,
        "mlp_train_s": round(train_s, 1), "max_steps": args.max_steps, "next_frame": nf,
        "hardware": hardware.describe(),
    }, "follow": following}
    return waypoints.run_rows(rows, args.episodes, loop, args.seed, out, args.out)

if __name__ == "__main__":
    errors.run_main(main)
