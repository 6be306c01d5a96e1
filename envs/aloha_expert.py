"""Scripted grasping for the bimanual scene (numpy, on MuJoCo's C engine): inverse kinematics of one
6-DoF arm and gripper frames for top-down and wall grasps.

`solve_ik` is damped least squares on the tool-centre-point site's Jacobian (`mj_jacSite`): each
iteration moves the arm's six joints by J^T (J J^T + lambda^2 I)^-1 e toward the target position
and orientation, and clips them to the joint ranges. It works on its own MjData, so a simulation
in progress is untouched.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import aloha_constants as C


def arm_joint_ids(model: mujoco.MjModel, arm: str) -> np.ndarray:
    return np.array(
        [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}/{j}") for j in C.ARM_JOINTS]
    )


def tcp_site(model: mujoco.MjModel, arm: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}/tcp")


def gripper_rotation(approach, closing) -> np.ndarray:
    """Rotation [3, 3] of the gripper frame (columns: approach x, closing y, z = x cross y), with
    `closing` made orthogonal to `approach`."""
    x = np.asarray(approach, float)
    x = x / np.linalg.norm(x)
    y = np.asarray(closing, float)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def top_down(closing) -> np.ndarray:
    """Gripper pointing straight down, fingers closing along the horizontal `closing`."""
    return gripper_rotation((0.0, 0.0, -1.0), closing)


def _rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that turns `current` toward `target`, small-angle form."""
    return 0.5 * sum(np.cross(current[:, i], target[:, i]) for i in range(3))


def solve_ik(
    model: mujoco.MjModel,
    arm: str,
    pos,
    rot,
    q_init=None,
    iters: int = 200,
    damping: float = 0.02,
    rot_weight: float = 0.3,
    tol: float = 1e-4,
    data: mujoco.MjData | None = None,
) -> tuple[np.ndarray, float, float]:
    """Joint angles [6] of `arm` that put its tool centre point at `pos` [3] with gripper frame
    `rot` [3, 3]. Returns (q, position error in m, rotation error in rad)."""
    data = mujoco.MjData(model) if data is None else data
    joints = arm_joint_ids(model, arm)
    qadr, dadr = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
    lo, hi = model.jnt_range[joints].T
    site = tcp_site(model, arm)
    q = np.array(C.HOME_ARM if q_init is None else q_init, float)
    pos, rot = np.asarray(pos, float), np.asarray(rot, float)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(iters):
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        cur = data.site_xmat[site].reshape(3, 3)
        e = np.concatenate([pos - data.site_xpos[site], rot_weight * _rotation_error(cur, rot)])
        if np.linalg.norm(e) < tol:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.concatenate([jacp[:, dadr], rot_weight * jacr[:, dadr]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), e)
        q = np.clip(q + dq, lo, hi)
    data.qpos[qadr] = q
    mujoco.mj_kinematics(model, data)
    cur = data.site_xmat[site].reshape(3, 3)
    pos_err = float(np.linalg.norm(pos - data.site_xpos[site]))
    rot_err = float(np.linalg.norm(_rotation_error(cur, rot)))
    return q.astype(np.float32), pos_err, rot_err


def solve_grasp_ik(model: mujoco.MjModel, arm: str, pos, rot, q_init=None, **kwargs):
    """`solve_ik` for a grasp: the two-finger gripper is the same turned half a turn about its
    approach axis, so both frames are tried. Returns (q, position error, rotation error, the frame
    reached more closely); later waypoints of the same grasp must keep that frame."""
    best = None
    for r in (np.asarray(rot, float), np.asarray(rot, float) @ np.diag([1.0, -1.0, -1.0])):
        q, pos_err, rot_err = solve_ik(model, arm, pos, r, q_init=q_init, **kwargs)
        if best is None or pos_err + 0.05 * rot_err < best[1] + 0.05 * best[2]:
            best = (q, pos_err, rot_err, r)
    return best
