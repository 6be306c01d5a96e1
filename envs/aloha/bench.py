"""Throughput of the bimanual scene's routes, side by side: physics steps/s and rendered frames/s.

    MUJOCO_GL=egl python -m envs.aloha.bench          # CPU: C engine, mjx.ray renderer, MuJoCo GL
    MUJOCO_GL=egl python -m envs.aloha.bench --mjx --batches 1,256 --out results/bench_aloha.json

Rows (all measured in this one run, after compilation / warm-up):
* `C engine Nt`     — `envs.aloha.env.CEngine` (mujoco.rollout over N threads), physics only; one
                      world step is one 50 Hz control step (N_SUBSTEPS physics steps);
* `MJX step`        — jitted, vmapped `AlohaEnv.step` (physics, four views, score), with --mjx
                      (its compile takes minutes on a CPU);
* `ray HxW ssS`     — `envs.aloha.render.render` (mjx.ray, S x S rays per pixel), jitted, vmapped;
* `GL HxW`          — MuJoCo's OpenGL renderer (`GLRenderer`), one world at a time; MUJOCO_GL
                      must be set before the process imports mujoco (headless: egl).
Render rows count frames: one frame is one view; an observation is four.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from envs.aloha import constants as C
from envs.aloha import env as A
from envs.aloha.render import GLRenderer, RayRenderer
from envs.tabletop.bench import bench_parser, device_name, seconds_per_call
from vlp_jax import errors
from vlp_jax.files import save_json


def _qpos(n):
    poses = jax.vmap(A.sample_layout)(jax.random.split(jax.random.key(1), n))
    return np.asarray(jax.vmap(lambda p: A.qpos_from(C.HOME_ACTION, p))(poses))


def bench_c_engine(n, steps, threads):
    engine = A.CEngine(num_threads=threads)
    qpos = _qpos(n)
    qvel = np.zeros((n, engine.model.nv), np.float32)
    ctrl = np.repeat(A.ctrl_from_action(C.HOME_ACTION)[None], n, axis=0)

    def run():
        q, v = qpos, qvel
        for _ in range(steps):
            q, v = engine.step(q, v, ctrl)

    return n * steps / seconds_per_call(run, 2)


def bench_mjx(n, steps):
    env = A.AlohaEnv()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), n))
    action = jnp.tile(jnp.asarray(C.HOME_ACTION), (n, 1))

    @jax.jit
    def run(state):
        def body(s, _):
            return jax.vmap(env.step)(s, action), None

        return jax.lax.scan(body, state, None, length=steps)[0]

    return n * steps / seconds_per_call(lambda: jax.block_until_ready(run(state)), 2)


def bench_ray(n, shape, supersample):
    renderer = RayRenderer(*shape, supersample=supersample)
    qpos = jnp.asarray(_qpos(n))
    seconds = seconds_per_call(lambda: jax.block_until_ready(renderer(qpos)), 3)
    return n * len(C.CAMERAS) / seconds


def gl_implementation() -> str:
    """The OpenGL renderer behind MuJoCo's context (e.g. Mesa's llvmpipe, a CPU rasteriser)."""
    from OpenGL import GL

    renderer = GLRenderer(1, 1)
    name = GL.glGetString(GL.GL_RENDERER).decode()
    renderer.close()
    return name


def bench_gl(n, shape):
    renderer = GLRenderer(*shape)
    qpos = _qpos(n)

    def run():
        for q in qpos:
            renderer(q)

    seconds = seconds_per_call(run, 2)
    renderer.close()
    return n * len(C.CAMERAS) / seconds


def main(argv=None):
    parser = bench_parser(__doc__, "1,16")
    parser.add_argument("--mjx", action="store_true", help="add MJX rows (slow to compile on CPU)")
    args = parser.parse_args(argv)
    device = device_name()
    print(f"device: {device}")
    print(f"{'row':18s} {'batch':>6s} {'per second':>12s}")
    rows = []

    def record(name, batch, per_s, unit):
        """Prints a row as soon as it is measured and rewrites --out, so a cut run keeps it."""
        rows.append({"row": name, "batch": batch, "per_s": per_s, "unit": unit})
        print(f"{name:18s} {batch:6d} {per_s:12.1f}  {unit}/s", flush=True)
        if args.out:
            info = {"device": device, "gl": gl, "command": "python -m envs.aloha.bench"}
            save_json(args.out, {**info, "args": vars(args), "rows": rows}, indent=2)

    try:
        gl = gl_implementation()
    except Exception as e:  # no OpenGL context on this machine
        gl = f"unavailable ({type(e).__name__}: {e})"
    print(f"MuJoCo GL: {gl}")
    h, w = C.IMAGE_SHAPE
    for n in args.batches:
        for threads in sorted({1, os.cpu_count() or 1}):
            record(f"C engine {threads}t", n, bench_c_engine(n, args.steps, threads), "world steps")
        if args.mjx:
            record("MJX step", n, bench_mjx(n, args.steps), "world steps")
        for ss in (1, 2):
            record(f"ray {h}x{w} ss{ss}", n, bench_ray(n, (h, w), ss), "frames")
        if not gl.startswith("unavailable"):
            record(f"GL {h}x{w}", n, bench_gl(n, (h, w)), "frames")


if __name__ == "__main__":
    errors.run_main(main)
