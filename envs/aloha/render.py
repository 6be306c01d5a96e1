"""Rendering of the bimanual scene's four views (top, front, left wrist, right wrist).

`render` is the renderer for data, training and evaluation: a pinhole ray caster over the scene's
visible geoms (`mjx.ray`, one ray per sub-pixel), a pure JAX function of qpos, so it runs inside
jit and vmap, batched, on CPU and GPU alike, for both physics routes (the C engine hands it qpos).
Each hit is shaded by its geom's colour and a two-sided Lambert term from the geom's analytic
normal (plane, sphere, capsule, ellipsoid, box: every type the scene draws); a miss is the
background colour. Each pixel averages `supersample`^2 rays. Camera poses and field of view come
from the MJCF's cameras, so a camera moves with the gripper it rides on.

`GLRenderer` draws the same cameras with MuJoCo's OpenGL renderer (`mujoco.Renderer`), on the host,
one world at a time: a reference and a throughput comparison (`python -m envs.aloha.bench`), not
a route for data. Headless it needs MUJOCO_GL=egl (Mesa's software EGL works on the 2-core CPU
machine; OSMesa is not installed there).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.aloha import constants as C
from envs.aloha.scene import VISIBLE_GROUPS, mj_model

LIGHT_DIR = np.array([0.0, 0.3, -1.0]) / np.linalg.norm([0.0, 0.3, -1.0])  # as the MJCF's light
AMBIENT, DIFFUSE = 0.45, 0.55


def camera_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Unit ray directions [height, width, 3] in a MuJoCo camera's frame (x right, y up, looking
    along -z) through each pixel centre; fovy is the vertical field of view."""
    half = np.tan(np.deg2rad(fovy_deg) / 2)
    v = (1 - (np.arange(height) + 0.5) * 2 / height) * half
    u = ((np.arange(width) + 0.5) * 2 / width - 1) * half * width / height
    uu, vv = np.meshgrid(u, v)
    dirs = np.stack([uu, vv, -np.ones_like(uu)], axis=-1)
    return (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).astype(np.float32)


def _camera_ids(m: mujoco.MjModel) -> list[int]:
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name) for name in C.CAMERAS]


def _local_normal(geom_type, size, p):
    """Outward normal in a geom's frame at the local point p on its surface."""
    sphere = p
    capsule = p - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(p[2], -size[1], size[1])
    ellipsoid = p / jnp.maximum(size, 1e-6) ** 2
    k = jnp.argmax(jnp.abs(p) / jnp.maximum(size, 1e-6))
    box = jax.nn.one_hot(k, 3) * jnp.sign(p[k])
    plane = jnp.array([0.0, 0.0, 1.0])
    g = mujoco.mjtGeom
    n = jnp.select(
        [
            geom_type == g.mjGEOM_SPHERE,
            geom_type == g.mjGEOM_CAPSULE,
            geom_type == g.mjGEOM_ELLIPSOID,
            geom_type == g.mjGEOM_BOX,
        ],
        [sphere, capsule, ellipsoid, box],
        plane,
    )
    return n / (jnp.linalg.norm(n) + 1e-9)


def render(sys: mjx.Model, qpos: jax.Array, height: int, width: int, supersample: int = 2):
    """qpos [..., nq] -> uint8 images [..., 4, height, width, 3] of C.CAMERAS.

    `sys` must be a constant of the calling trace (closed over, not a jit argument): `mjx.ray`
    selects geoms by type with numpy."""
    batch = qpos.shape[:-1]
    fn = functools.partial(_render_one, sys, height=height, width=width, supersample=supersample)
    flat = jax.vmap(fn)(qpos.reshape((-1, qpos.shape[-1])))
    return flat.reshape(batch + flat.shape[1:])


def _render_one(sys, qpos, *, height, width, supersample):
    m = mj_model()
    cams = _camera_ids(m)
    h, w = height * supersample, width * supersample
    local = np.stack([camera_rays(h, w, m.cam_fovy[c]) for c in cams])  # [4, h, w, 3]
    d = mjx.make_data(sys).replace(qpos=qpos)
    d = mjx.camlight(sys, mjx.kinematics(sys, d))
    cam_pos = d.cam_xpos[np.array(cams)]  # [4, 3]
    cam_mat = d.cam_xmat[np.array(cams)]  # [4, 3, 3]
    dirs = jnp.einsum("cij,chwj->chwi", cam_mat, jnp.asarray(local)).reshape(-1, 3)
    origins = jnp.repeat(cam_pos, h * w, axis=0)
    dist, geom = jax.vmap(lambda o, v: mjx.ray(sys, d, o, v, geomgroup=VISIBLE_GROUPS))(
        origins, dirs
    )
    hit = geom >= 0
    g = jnp.maximum(geom, 0)
    point = origins + dirs * jnp.maximum(dist, 0.0)[:, None]
    rot = d.geom_xmat[g]  # [R, 3, 3]
    p_local = jnp.einsum("rji,rj->ri", rot, point - d.geom_xpos[g])
    n_local = jax.vmap(_local_normal)(
        jnp.asarray(m.geom_type)[g], jnp.asarray(m.geom_size, jnp.float32)[g], p_local
    )
    normal = jnp.einsum("rij,rj->ri", rot, n_local)
    shade = AMBIENT + DIFFUSE * jnp.abs(normal @ jnp.asarray(-LIGHT_DIR, jnp.float32))
    rgb = jnp.asarray(m.geom_rgba[:, :3] * 255.0, jnp.float32)[g] * shade[:, None]
    rgb = jnp.where(hit[:, None], rgb, jnp.asarray(C.BACKGROUND_RGB, jnp.float32))
    s = supersample
    img = rgb.reshape(len(cams), height, s, width, s, 3).mean(axis=(2, 4))
    return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)


def project(model: mujoco.MjModel, qpos, camera: str, points, height: int, width: int):
    """World points [..., 3] -> (row, col) [..., 2] as floats in `camera`'s image at qpos (numpy),
    for overlays and tests; points behind the camera give NaN."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    local = (np.asarray(points, float) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    depth = -local[..., 2]
    half = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(depth > 0, local[..., 0] / depth, np.nan) / (half * width / height)
        v = np.where(depth > 0, local[..., 1] / depth, np.nan) / half
    return np.stack([(1 - v) * height / 2, (u + 1) * width / 2], axis=-1)


class RayRenderer:
    """`render` jitted over qpos for a fixed size: `RayRenderer()(qpos [..., nq])`."""

    def __init__(
        self, height: int = C.IMAGE_SHAPE[0], width: int = C.IMAGE_SHAPE[1], supersample: int = 2
    ):
        self.sys = mjx.put_model(mj_model())
        self._fn = jax.jit(
            lambda q: render(self.sys, q, height=height, width=width, supersample=supersample)
        )

    def __call__(self, qpos) -> jax.Array:
        return self._fn(jnp.asarray(qpos, jnp.float32))


class GLRenderer:
    """MuJoCo's OpenGL renderer over the same four cameras, host-side, one world per call."""

    def __init__(self, height: int = C.IMAGE_SHAPE[0], width: int = C.IMAGE_SHAPE[1]):
        self.model = mj_model()
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.cameras = _camera_ids(self.model)

    def __call__(self, qpos: np.ndarray) -> np.ndarray:
        """qpos [nq] -> uint8 [4, H, W, 3]."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        views = []
        for cam in self.cameras:
            self.renderer.update_scene(self.data, camera=cam)
            views.append(self.renderer.render())
        return np.stack(views)

    def close(self) -> None:
        self.renderer.close()
