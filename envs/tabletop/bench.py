"""Environment throughput: world steps/s and rendered frames/s per batch size, side by side.

    python -m envs.tabletop.bench                       # CPU: C engine, MJX, renderer, mjx.ray
    python -m envs.tabletop.bench --batches 1,256,4096 --steps 20 --out results/bench_env_gpu.json

Rows (all measured in this one run, after compilation):
* `mujoco loop`  — plain single-world MuJoCo (`mj_step` in a Python loop), the reference;
* `C engine`     — `envs.tabletop.env.CEngine` (mujoco.rollout over threads), physics only;
* `MJX step`     — jitted, vmapped `TabletopEnv.step` (physics + renderer + score);
* `render`       — the analytic JAX renderer alone (frames/s);
* `mjx.ray`      — one ray per pixel against the model's geoms (what a library route costs).
A world step is one 10 Hz control step (5 physics substeps). Ratios are against `mujoco loop`.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.tabletop import constants as C
from envs.tabletop.env import CEngine, TabletopEnv, mj_model, sample_layout
from envs.tabletop.render import pixel_centres, render
from vlp_jax import checks, errors
from vlp_jax.files import save_json


def seconds_per_call(fn, repeats):
    """Mean wall seconds of `fn()` over `repeats` calls, after one uncounted call."""
    fn()  # compile / warm up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def bench_mujoco_loop(steps):
    m = mj_model()
    d = mujoco.MjData(m)
    poses, pusher = (np.asarray(x) for x in sample_layout(jax.random.PRNGKey(0)))
    d.qpos[:] = np.concatenate([pusher, poses.reshape(-1)])

    def run():
        for _ in range(steps):
            d.ctrl[:] = d.qpos[:2] + 0.02
            for _ in range(C.N_SUBSTEPS):
                mujoco.mj_step(m, d)

    return steps / seconds_per_call(run, 2)


def _layouts(n):
    poses, pusher = jax.vmap(sample_layout)(jax.random.split(jax.random.PRNGKey(1), n))
    return poses, pusher


def bench_c_engine(n, steps):
    engine = CEngine()
    poses, pusher = (np.asarray(x) for x in _layouts(n))
    qpos = np.concatenate([pusher, poses.reshape(n, -1)], axis=1)
    qvel = np.zeros_like(qpos)

    def run():
        q, v = qpos, qvel
        for _ in range(steps):
            q, v = engine.step(q, v, q[:, :2] + 0.02)

    return n * steps / seconds_per_call(run, 2)


def bench_mjx(n, steps):
    env = TabletopEnv("group_by_color")
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))

    @jax.jit
    def run(state):
        def body(s, _):
            return jax.vmap(env.step)(s, jnp.full((n, 2), 0.02)), None

        return jax.lax.scan(body, state, None, length=steps)[0]

    return n * steps / seconds_per_call(lambda: jax.block_until_ready(run(state)), 2)


def bench_render(n, shape):
    poses, pusher = _layouts(n)
    fn = lambda: jax.block_until_ready(render(poses, pusher, height=shape[0], width=shape[1]))
    return n / seconds_per_call(fn, 3)


def bench_ray(n, shape):
    """One vertical ray per pixel centre against every geom, via mjx.ray (vmapped)."""
    from mujoco import mjx

    m = mj_model()
    sys = mjx.put_model(m)
    poses, pusher = _layouts(n)
    pts = pixel_centres(shape[0], shape[1], 1).reshape(-1, 2)
    origins = jnp.concatenate([jnp.asarray(pts), jnp.full((pts.shape[0], 1), 0.5)], axis=1)
    down = jnp.array([0.0, 0.0, -1.0])

    @jax.jit
    def run(poses, pusher):
        def one(p, e):
            d = mjx.make_data(sys).replace(qpos=jnp.concatenate([e, p.reshape(-1)]))
            d = mjx.kinematics(sys, d)
            dist, geom = jax.vmap(lambda o: mjx.ray(sys, d, o, down))(origins)
            return geom

        return jax.vmap(one)(poses, pusher)

    return n / seconds_per_call(lambda: jax.block_until_ready(run(poses, pusher)), 2)


def bench_parser(doc: str, batches: str) -> argparse.ArgumentParser:
    """The flags every physics/render benchmark takes: --batches (comma-separated world counts,
    default `batches`), --steps (control steps per timed call) and --out (a JSON of the rows)."""
    parser = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--batches", type=lambda text: [checks.positive_int(b) for b in text.split(",")],
        default=batches,
    )
    parser.add_argument(
        "--steps", type=checks.positive_int, default=10, help="control steps per timed call"
    )
    parser.add_argument("--out", default=None)
    return parser


def device_name() -> str:
    """The device the rows were measured on, with the host's core count (C-engine rows scale
    with it)."""
    device = jax.devices()[0]
    return f"{device.platform}:{getattr(device, 'device_kind', '')} ({os.cpu_count()} cpus)"


def main(argv=None):
    parser = bench_parser(__doc__, "1,16,64,256")
    parser.add_argument(
        "--no-mjx", action="store_true", help="skip MJX rows (slow to compile on CPU)"
    )
    args = parser.parse_args(argv)
    device = device_name()
    print(f"device: {device}")
    print(f"{'row':16s} {'batch':>6s} {'per second':>12s} {'vs mujoco loop':>15s}")
    rows = []
    base = bench_mujoco_loop(50)

    def record(name, batch, per_s):
        """Prints a row as soon as it is measured and rewrites --out, so a cut run keeps it."""
        unit = "frames" if name.startswith(("render", "mjx.ray")) else "world steps"
        ratio = per_s / base if unit == "world steps" else float("nan")
        rows.append(
            {
                "row": name,
                "batch": batch,
                "per_s": per_s,
                "unit": unit,
                "ratio_vs_mujoco_loop": ratio,
            }
        )
        print(f"{name:16s} {batch:6d} {per_s:12.0f} {ratio:15.2f}  {unit}/s", flush=True)
        if args.out:
            save_json(args.out, {"device": device, "rows": rows}, indent=2)

    record("mujoco loop", 1, base)
    for n in args.batches:
        record("C engine", n, bench_c_engine(n, args.steps))
        if not args.no_mjx:
            record("MJX step", n, bench_mjx(n, args.steps))
        for shape in ((24, 40), (48, 80)):
            record(f"render {shape[0]}x{shape[1]}", n, bench_render(n, shape))
        record("mjx.ray 24x40", n, bench_ray(n, (24, 40)))


if __name__ == "__main__":
    errors.run_main(main)
