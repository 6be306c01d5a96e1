"""The one renderer used for data, training and evaluation: analytic, pure JAX, batched.

The camera looks straight down on the board (orthographic). Image rows run along x (the top row is
the far edge, x = 0.60 + margin), image columns along y (the left column is +y). Pixels are not
square — the board is 0.45 m deep and 0.61 m wide and the base image is 24 x 40 — which is the
foreshortening a camera tilted toward the board would give.

Each pixel is the average of `supersample`^2 sub-pixel samples; a sample takes the pusher's
colour if it lies under the pusher, else the colour of the block whose footprint contains it
(cube: a square; moon: a disc minus an offset disc, oriented by the block's yaw), else the
board's. Everything is elementwise float32 math on the poses, so the image is a pure function of
(block poses, pusher position) and the same under jit, vmap, on CPU and on GPU (up to float
rounding at shape boundaries).

Why not a library renderer: MuJoCo's OpenGL renderer does not batch inside jit; the MJWarp batch
renderer is GPU-only (needs warp). `mjx.ray` batches, and is faster per frame on the CPU here
(one ray per pixel; `make bench` times both), but it casts against the collision geoms, which are
spheres (planar circle collision is what keeps MJX fast and robust), so it could not draw the cube
and moon shapes, nor antialias.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import constants as C

MARGIN = C.IMAGE_MARGIN  # metres of border drawn around the board (the pusher's reach)
CUBE_HALF_SIDE = 0.024
MOON_RADIUS = 0.03
MOON_BITE_OFFSET = 0.017  # centre offset of the disc removed from the moon, along its yaw
MOON_BITE_RADIUS = 0.022
PUSHER_DRAW_RADIUS = 0.016


def pixel_centres(height: int, width: int, supersample: int) -> np.ndarray:
    """World (x, y) of every sub-pixel sample: [height*ss, width*ss, 2] float32."""
    x_hi, x_lo = C.X_MAX + MARGIN, C.X_MIN - MARGIN
    y_hi, y_lo = C.Y_MAX + MARGIN, C.Y_MIN - MARGIN
    rows, cols = height * supersample, width * supersample
    x = x_hi - (np.arange(rows) + 0.5) * (x_hi - x_lo) / rows
    y = y_hi - (np.arange(cols) + 0.5) * (y_hi - y_lo) / cols
    return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1).astype(np.float32)


def world_to_pixel(xy, height: int, width: int) -> np.ndarray:
    """(x, y) in metres -> (row, col) as floats, for overlays."""
    xy = np.asarray(xy, np.float32)
    x_hi, x_lo = C.X_MAX + MARGIN, C.X_MIN - MARGIN
    y_hi, y_lo = C.Y_MAX + MARGIN, C.Y_MIN - MARGIN
    row = (x_hi - xy[..., 0]) / (x_hi - x_lo) * height
    col = (y_hi - xy[..., 1]) / (y_hi - y_lo) * width
    return np.stack([row, col], axis=-1)


def _block_inside(pts: jax.Array, pose: jax.Array, shape: int) -> jax.Array:
    """Boolean mask of samples inside one block's footprint. pts [P, 2], pose [3]."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = pts - pose[:2]
    local = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)  # [P, 2]
    cube = jnp.max(jnp.abs(local), axis=-1) <= CUBE_HALF_SIDE
    disc = jnp.sum(local**2, axis=-1) <= MOON_RADIUS**2
    bite = (
        jnp.sum((local - jnp.array([MOON_BITE_OFFSET, 0.0])) ** 2, axis=-1) <= MOON_BITE_RADIUS**2
    )
    moon = disc & ~bite
    return jnp.where(shape == 0, cube, moon)


@functools.partial(jax.jit, static_argnames=("height", "width", "supersample"))
def render(
    block_poses: jax.Array,
    pusher_xy: jax.Array,
    height: int = 24,
    width: int = 40,
    supersample: int = 2,
) -> jax.Array:
    """block_poses [..., 8, 3] (x, y, yaw), pusher_xy [..., 2] -> uint8 [..., height, width, 3]."""
    batch = block_poses.shape[:-2]
    if block_poses.shape[-2:] != (C.NUM_BLOCKS, 3) or pusher_xy.shape[-1:] != (2,):
        raise ValueError(
            f"render expects block_poses [..., {C.NUM_BLOCKS}, 3] and pusher_xy [..., 2], got "
            f"{block_poses.shape} and {pusher_xy.shape}"
        )
    fn = functools.partial(_render_one, height=height, width=width, supersample=supersample)
    flat = jax.vmap(fn)(
        block_poses.reshape((-1, C.NUM_BLOCKS, 3)).astype(jnp.float32),
        pusher_xy.reshape((-1, 2)).astype(jnp.float32),
    )
    return flat.reshape(batch + (height, width, 3))


def _render_one(block_poses, pusher_xy, *, height, width, supersample):
    centres = pixel_centres(height, width, supersample)
    pts = jnp.asarray(centres.reshape(-1, 2))  # [P, 2]
    on_board = (
        (pts[:, 0] >= C.X_MIN)
        & (pts[:, 0] <= C.X_MAX)
        & (pts[:, 1] >= C.Y_MIN)
        & (pts[:, 1] <= C.Y_MAX)
    )
    colour = jnp.where(
        on_board[:, None], jnp.array(C.BOARD_RGB, jnp.float32), jnp.array(C.BORDER_RGB, jnp.float32)
    )
    inside = jax.vmap(_block_inside, in_axes=(None, 0, 0))(
        pts, block_poses, jnp.asarray(C.BLOCK_SHAPE_INDEX)
    )  # [8, P]
    # Index of the drawn block per sample (0 = none); later blocks win where footprints overlap.
    drawn = jnp.max(inside * jnp.arange(1, C.NUM_BLOCKS + 1)[:, None], axis=0)  # [P]
    block_rgb = jnp.asarray([C.RGB[c] for c, _ in C.BLOCKS], jnp.float32)  # [8, 3]
    colour = jnp.where((drawn > 0)[:, None], block_rgb[jnp.maximum(drawn - 1, 0)], colour)
    pusher = jnp.sum((pts - pusher_xy) ** 2, axis=-1) <= PUSHER_DRAW_RADIUS**2
    colour = jnp.where(pusher[:, None], jnp.array(C.PUSHER_RGB, jnp.float32), colour)
    img = colour.reshape(height, supersample, width, supersample, 3).mean(axis=(1, 3))
    return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)
