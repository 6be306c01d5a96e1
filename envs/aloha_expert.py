"""Scripted expert for the bimanual scene (numpy, on MuJoCo's C engine): inverse kinematics of one
6-DoF arm, grasps from ground-truth poses, a pick-and-place sub-step with its language label
("put the green cup in the red bowl"), the task's plan of sub-steps, and whole episodes.

`solve_ik` is damped least squares on the tool-centre-point site's Jacobian (`mj_jacSite`): each
iteration moves the arm's six joints by J^T (J J^T + lambda^2 I)^-1 e toward the target position
and orientation, and clips them to the joint ranges. It works on its own MjData, so a simulation
in progress is untouched.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from envs import aloha_constants as C
from envs import aloha_tasks as T
from envs.aloha_scene import wall_plates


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
    approach axis, so both frames are tried, each from `q_init` and from the home posture.
    Returns (q, position error, rotation error, frame) of the solution reached most closely,
    nearer joint travel from `q_init` breaking ties; later waypoints of the same grasp must keep
    that frame."""
    start = np.asarray(C.HOME_ARM if q_init is None else q_init, float)
    best, best_cost = None, np.inf
    for r in (np.asarray(rot, float), np.asarray(rot, float) @ np.diag([1.0, -1.0, -1.0])):
        for q0 in (start, C.HOME_ARM):
            q, pos_err, rot_err = solve_ik(model, arm, pos, r, q_init=q0, **kwargs)
            cost = pos_err + 0.05 * rot_err + 1e-3 * np.abs(q - start).sum()
            if cost < best_cost:
                best, best_cost = (q, pos_err, rot_err, r), cost
    return best


def solve_ik_restarts(model: mujoco.MjModel, arm: str, pos, rot, q_init, **kwargs):
    """`solve_ik` from `q_init` and from the home posture (damped least squares stalls on a joint
    limit); the closer solution, nearer joint travel breaking ties."""
    best, best_cost = None, np.inf
    for q0 in (np.asarray(q_init, float), C.HOME_ARM):
        q, pos_err, rot_err = solve_ik(model, arm, pos, rot, q_init=q0, **kwargs)
        cost = pos_err + 0.05 * rot_err + 1e-3 * np.abs(q - q_init).sum()
        if cost < best_cost:
            best, best_cost = (q, pos_err, rot_err), cost
    return best


# ---------------------------------------------------------------- grasps from poses


def quat_to_mat(quat) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, float))
    return m.reshape(3, 3)


def mat_to_quat(mat) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, float).reshape(-1))
    return q


def _toward_arm(arm: str, point) -> np.ndarray:
    """Unit horizontal direction from `point` toward the arm's base."""
    d = np.asarray(C.ARM_BASE_POS[arm][:2]) - np.asarray(point)[:2]
    return np.append(d / np.linalg.norm(d), 0.0)


def grasp_pose(obj: int, pose, arm: str, closing=None) -> tuple[np.ndarray, np.ndarray]:
    """(tool centre point [3], gripper frame [3, 3]) that grasps object `obj` at pose [7].

    Bowl: the wall plate facing the arm, pinched three quarters of the way up, the gripper along
    the plate's slant. Cup: from above, the fingers either side of the whole cup, closing on the
    pair of wall plates facing most nearly along `closing` (default: across the arm's line of
    reach). Utensil: from above, the handle's middle, closing across the handle."""
    pos, rot = np.asarray(pose[:3], float), quat_to_mat(pose[3:])
    if obj in C.BOWLS:
        toward = _toward_arm(arm, pos)
        plates = wall_plates(C.BOWL)
        centre, prot, half = max(plates, key=lambda p: (rot @ p[1][:, 0]) @ toward)
        normal, slant = rot @ prot[:, 0], rot @ prot[:, 2]
        point = rot @ (centre + prot[:, 2] * half[2] * 0.5) + pos
        return point, gripper_rotation(-slant, normal)
    if obj in C.CUPS:
        if closing is None:
            closing = np.cross([0.0, 0.0, 1.0], _toward_arm(arm, pos))
        normals = [rot @ p[1][:, 0] for p in wall_plates(C.CUP)]
        best = max(normals, key=lambda n: abs(n @ closing))
        return pos + [0.0, 0.0, C.CUP["height"] - 0.015], top_down(best)
    axis = rot[:, 0]
    return pos.copy(), top_down(np.cross([0.0, 0.0, 1.0], axis))


# ---------------------------------------------------------------- pick and place

APPROACH = 0.08  # pre-grasp distance back along the approach axis
LIFT = 0.15  # carrying height of the tool centre point above the grasp / the placing point
DROP = 0.012  # release height of a placed object above where it would rest
CUP_SLOT = 0.033  # cups sit this far either side of the top bowl's centre, along its y axis


@dataclasses.dataclass(frozen=True)
class SubStep:
    """One short-horizon instruction: put object `obj` into object `target` with `arm`.
    `slot` picks the side of the bowl for a cup (-1 or +1)."""

    obj: int
    target: int
    arm: str
    slot: int = 1

    @property
    def text(self) -> str:
        return T.instruction_text(self.obj, self.target)


def _turn(a, b) -> np.ndarray:
    """The smallest rotation [3, 3] taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-9:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])  # (a is never -b along x here)
    k = axis / sin
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * kx + (1 - cos) * kx @ kx


def place_pose(step: SubStep, obj_rot, target_pose) -> tuple[np.ndarray, np.ndarray]:
    """Where the carried object's body frame should be released: (position [3], rotation [3, 3]).
    A container keeps the rotation it is carried in (upright); a utensil goes in head down, its
    head's centre DROP above the cup's floor."""
    pos, rot = np.asarray(target_pose[:3], float), quat_to_mat(target_pose[3:])
    obj_rot = np.asarray(obj_rot, float)
    if step.obj in C.BOWLS:
        return pos + [0.0, 0.0, C.BOWL["base_thickness"] + DROP], obj_rot
    if step.obj in C.CUPS:
        side = rot @ np.array([0.0, step.slot * CUP_SLOT, 0.0])
        return pos + side + [0.0, 0.0, C.BOWL["base_thickness"] + DROP], obj_rot
    down = _turn(obj_rot[:, 0], np.array([0.0, 0.0, -1.0])) @ obj_rot
    head = C.HEAD_X[C.OBJECTS[step.obj]]
    floor = C.CUP["base_thickness"] + C.SPOON_HEAD_RADIUS + DROP
    return pos + [0.0, 0.0, floor + head], down


class PickPlace:
    """A pick-and-place sub-step as joint-space waypoints toward IK solutions, 50 Hz actions.

        pp = PickPlace(model, step, qpos, action)   # action: the targets in force now [14]
        while not pp.done:
            action = pp.act(qpos)                    # then step the world and read qpos

    Phases: open above the grasp, descend, close, lift; then, from the object's pose in the hand
    measured after the lift, carry it above its place, lower, open, rise and return home."""

    PHASE_STEPS = {
        "pre": 40,
        "down": 30,
        "close": 25,
        "lift": 40,
        "over": 60,
        "lower": 40,
        "open": 20,
        "rise": 30,
        "home": 40,
    }

    def __init__(self, model: mujoco.MjModel, step: SubStep, qpos, action):
        from envs import aloha as A

        self._A = A
        self.model, self.step = model, step
        self.k = C.ARMS.index(step.arm) * 7
        self.action = np.asarray(action, np.float32).copy()
        poses = A.object_poses(np.asarray(qpos))
        # A cup closes across the line of the bowl's two cup slots, so that neither finger enters
        # the other slot.
        closing = quat_to_mat(poses[step.target, 3:])[:, 0] if step.obj in C.CUPS else None
        tcp, rot = grasp_pose(step.obj, poses[step.obj], step.arm, closing)
        q0 = self.action[self.k : self.k + 6]
        q_pre, _, _, self.rot = solve_grasp_ik(model, step.arm, tcp - rot[:, 0] * APPROACH, rot, q0)
        self.q_grasp, self.grasp_err, _ = solve_ik(model, step.arm, tcp, self.rot, q_pre)
        q_lift, *_ = solve_ik(model, step.arm, tcp + [0, 0, LIFT], self.rot, self.q_grasp)
        self.plan = [
            ("pre", q_pre, 1.0),
            ("down", self.q_grasp, 1.0),
            ("close", self.q_grasp, 0.0),
            ("lift", q_lift, 0.0),
        ]
        self.phase, self.t, self.start = 0, 0, self.action.copy()
        self.done = False

    def _carry_plan(self, qpos) -> None:
        """Waypoints of the carry, from the grasp as it is after the lift."""
        A = self._A
        data = mujoco.MjData(self.model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, data)
        site = tcp_site(self.model, self.step.arm)
        tcp_pos, tcp_rot = data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3)
        poses = A.object_poses(np.asarray(qpos))
        obj_pos, obj_rot = poses[self.step.obj, :3], quat_to_mat(poses[self.step.obj, 3:])
        offset = tcp_rot.T @ (obj_pos - tcp_pos)  # the object's origin in the gripper frame
        in_object = obj_rot.T @ tcp_rot  # the gripper frame in the object's
        goal, goal_rot = place_pose(self.step, obj_rot, poses[self.step.target])
        tcp_rot = goal_rot @ in_object
        tcp_goal = goal - tcp_rot @ offset
        q_now = self.action[self.k : self.k + 6]
        arm = self.step.arm
        solve = functools.partial(solve_ik_restarts, self.model, arm)
        q_over, *_ = solve(tcp_goal + [0, 0, LIFT], tcp_rot, q_now)
        q_place, self.place_err, _ = solve(tcp_goal, tcp_rot, q_over)
        q_rise, *_ = solve(tcp_goal + [0, 0, 0.1], tcp_rot, q_place)
        self.plan += [
            ("over", q_over, 0.0),
            ("lower", q_place, 0.0),
            ("open", q_place, 1.0),
            ("rise", q_rise, 1.0),
            ("home", C.HOME_ACTION[self.k : self.k + 6], 1.0),
        ]

    def act(self, qpos) -> np.ndarray:
        """The next action [14] given the world's qpos now."""
        if self.done:
            return self.action.copy()
        name, q_end, g_end = self.plan[self.phase]
        n = self.PHASE_STEPS[name]
        end = self.start.copy()
        end[self.k : self.k + 6], end[self.k + 6] = q_end, g_end
        self.t += 1
        self.action = (self.start + (end - self.start) * min(self.t / n, 1.0)).astype(np.float32)
        if self.t >= n:
            self.phase, self.t, self.start = self.phase + 1, 0, self.action.copy()
            if name == "lift":
                self._carry_plan(qpos)
            self.done = self.phase == len(self.plan)
        return self.action.copy()


# ---------------------------------------------------------------- the task's plan and episodes


def arm_for(point) -> str:
    """The arm on the point's side of the table."""
    return "left" if point[0] < 0 else "right"


def plan_substeps(poses) -> list[SubStep]:
    """The sub-steps that stack the kitchen from object poses [6, 7]: the bowl farther from the
    table's middle into the nearer one, each cup into the top bowl (first cup on the bowl's +y
    side, second on its -y side), the spoon into the first cup and the fork into the second. Each
    object is carried by the arm on its side of the table.

    Not yet handled: a target out of the carrying arm's reach (a bowl far on the other side needs
    a hand-over through the middle of the table), and choosing cups for the utensils."""
    poses = np.asarray(poses)
    b0, b1 = C.BOWLS
    near, far = (b0, b1) if abs(poses[b0, 0]) <= abs(poses[b1, 0]) else (b1, b0)
    steps = [SubStep(far, near, arm_for(poses[far]))]
    for slot, cup in zip((1, -1), C.CUPS, strict=True):
        steps.append(SubStep(cup, far, arm_for(poses[cup]), slot))
    for utensil, cup in zip(C.UTENSILS, C.CUPS, strict=True):
        steps.append(SubStep(utensil, cup, arm_for(poses[utensil])))
    return steps


def run_episode(poses, engine=None, steps: list[SubStep] | None = None) -> dict:
    """One expert episode on MuJoCo's C engine from object poses [6, 7], arms at home.

    Returns qpos [T + 1, 58] (the first is the start), action [T, 14], instruction [T] (index into
    `texts`, the sub-step each action belongs to), texts, reward [T + 1] and ik_error (the IK's
    position error at each sub-step's grasp and place)."""
    from envs import aloha as A

    engine = A.CEngine(num_threads=1) if engine is None else engine
    steps = plan_substeps(poses) if steps is None else steps
    action = C.HOME_ACTION.copy()
    qpos = np.asarray(A.qpos_from(action, poses))[None]
    qvel = np.zeros((1, engine.model.nv), np.float32)
    out = {"qpos": [qpos[0]], "action": [], "instruction": []}
    ik_error = []
    for i, step in enumerate(steps):
        primitive = PickPlace(engine.model, step, qpos[0], action)
        while not primitive.done:
            action = primitive.act(qpos[0])
            qpos, qvel = engine.step(qpos, qvel, A.ctrl_from_action(action[None]))
            out["qpos"].append(qpos[0])
            out["action"].append(action)
            out["instruction"].append(i)
        ik_error.append((primitive.grasp_err, primitive.place_err))
    out = {k: np.stack(v) for k, v in out.items()}
    out["texts"] = [s.text for s in steps]
    out["ik_error"] = np.array(ik_error)  # [sub-steps, 2]: grasp and place position errors (m)
    out["reward"] = np.asarray(T.score(A.object_poses(out["qpos"]))[0])
    return out
