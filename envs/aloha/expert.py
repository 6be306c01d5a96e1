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

from envs.aloha import constants as C
from envs.aloha import tasks as T
from envs.aloha.scene import mj_model, wall_plates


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


# A top-down utensil grasp keeps the pads' lower edges this far above the table: the handle lies
# below the pads' centre, near their tips, and every millimetre nearer the table holds it deeper
# between the pads (at 3 mm it crept out of the tips during the carry).
PAD_TABLE_CLEARANCE = 0.001


# A cup is pinched this high (its centre of mass is at a third of its height, 2 cm): the lower the
# pinch, the less the carry's accelerations turn the cup in the hand.
CUP_GRASP_HEIGHT = 0.03


def grasp_pose(obj: int, pose, arm: str, closing=None) -> tuple[np.ndarray, np.ndarray]:
    """(tool centre point [3], gripper frame [3, 3]) that grasps object `obj` at pose [7].

    Bowl: the wall plate facing the arm, pinched three quarters of the way up, the gripper along
    the plate's slant. Cup: from above, the fingers either side of the whole cup, closing on the
    pair of wall plates facing most nearly along `closing` (default: across the arm's line of
    reach). Utensil: from above, the handle at its centre of mass, closing across the handle."""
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
        return pos + [0.0, 0.0, CUP_GRASP_HEIGHT], top_down(best)
    # At the centre of mass, with the pads' lower edges just clear of the table: pads pressed into
    # the table drag on it as they close and the handle slips out.
    axis = rot[:, 0]
    point = pos + axis * C.UTENSIL_COM_X
    point[2] = max(point[2], C.PAD_HALF[0] + PAD_TABLE_CLEARANCE)
    return point, top_down(np.cross([0.0, 0.0, 1.0], axis))


# ---------------------------------------------------------------- pick and place

APPROACH = 0.08  # pre-grasp distance back along the approach axis
LIFT = 0.15  # carrying height of the tool centre point above the grasp / the placing point
DROP = 0.012  # release height of a placed object above where it would rest
CUP_SLOT = 0.033  # cups sit this far from the top bowl's centre, either side
LIFTED = 0.5 * LIFT  # a grasp holds if the object rose by this much with the lift
REACH_TOL = 5e-3  # IK position error (m) below which a pose counts as reached
RISE = 0.1  # how far the opened gripper rises straight up from a placed object
LINE_SPACING = 0.02  # IK waypoints of a straight move are this far apart


@dataclasses.dataclass(frozen=True)
class SubStep:
    """One short-horizon instruction: put object `obj` into object `target` with `arm`.
    `slot` is the side of the top bowl a cup goes to, a horizontal direction [2] in the world
    (`slot_offset`)."""

    obj: int
    target: int
    arm: str
    slot: tuple[float, float] = (0.0, 0.0)

    @property
    def text(self) -> str:
        return T.instruction_text(self.obj, self.target)

    @property
    def placement(self) -> int:
        """Index of the placement (tasks.PLACEMENTS) this sub-step makes."""
        if self.obj in C.BOWLS:
            return 0
        return 1 + (C.CUPS + C.UTENSILS).index(self.obj)


def slot_offset(slot, bowl_pose) -> np.ndarray:
    """A cup's place [2] on a bowl, from its centre: CUP_SLOT along the diagonal of the bowl's
    square base nearest the direction `slot` [2]. The floor is that square (the walls start
    beyond it), and along a diagonal it reaches farthest, so a cup placed a little off still
    stands on it."""
    rot = quat_to_mat(bowl_pose[3:])[:2, :2]
    diagonals = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]) / np.sqrt(2)
    world = diagonals @ rot.T
    return CUP_SLOT * world[np.argmax(world @ np.asarray(slot, float))]


def _frame(x, y) -> np.ndarray:
    """Rotation [3, 3] with columns x, y (orthogonalised against x) and x cross y."""
    x = np.asarray(x, float) / np.linalg.norm(x)
    y = np.asarray(y, float) - x * (x @ np.asarray(y, float))
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _levelling(up) -> np.ndarray:
    """The rotation [3, 3] of least angle that turns the unit vector `up` [3] to the world's z."""
    up = np.asarray(up, float)
    axis = np.cross(up, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), up[2]
    if s < 1e-9:
        return np.eye(3)
    k = axis / s
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * skew + (1 - c) * skew @ skew


def place_tcp(step: SubStep, tcp_pos, tcp_rot, obj_pose, target_pose):
    """Where the tool centre point goes to release the carried object: (position [3], gripper frame
    [3, 3]), from the grasp as it is (tool centre point and frame, object pose [7]) and the target's
    pose [7].

    A bowl keeps the rotation it is carried in and a cup is turned upright; each is released
    DROP above its rest: a bowl on the other's base, a cup on the top bowl's floor at
    `step.slot`. A utensil goes in head down, its head's centre DROP above the cup's floor, with
    the gripper level and pointing away from the arm's base through the cup: the handle is
    grasped across, so turning it upright turns the gripper level, and of the level frames this
    is the one the arm reaches over the middle of the table (a turn about the handle's normal
    alone can point the gripper back at the arm)."""
    tcp_pos, tcp_rot = np.asarray(tcp_pos, float), np.asarray(tcp_rot, float)
    obj_pos, obj_rot = np.asarray(obj_pose[:3], float), quat_to_mat(obj_pose[3:])
    target = np.asarray(target_pose[:3], float)
    offset = tcp_rot.T @ (obj_pos - tcp_pos)  # the object's origin in the gripper frame
    if step.obj in C.BOWLS:
        goal = target + [0.0, 0.0, C.BOWL["base_thickness"] + DROP]
        return goal - tcp_rot @ offset, tcp_rot
    if step.obj in C.CUPS:
        # A cup hangs in the hand tilted by up to 20 degrees (the pinch turns a little in the lift
        # and the carry): the gripper turns by the tilt, so that the cup lands on its base.
        goal = target + [*slot_offset(step.slot, target_pose), C.BOWL["base_thickness"] + DROP]
        goal_rot = _levelling(obj_rot[:, 2]) @ tcp_rot
        return goal - goal_rot @ offset, goal_rot
    reach = -_toward_arm(step.arm, target)  # level, away from the arm's base
    handle = tcp_rot.T @ obj_rot[:, 0]  # the utensil's axis (handle to head) in the gripper frame
    # The gripper frame that maps its approach axis to `reach` and `handle` straight down.
    goal_rot = _frame(reach, [0.0, 0.0, -1.0]) @ _frame([1.0, 0.0, 0.0], handle).T
    obj_goal_rot = goal_rot @ tcp_rot.T @ obj_rot
    head = np.array([C.HEAD_X[C.OBJECTS[step.obj]], 0.0, 0.0])
    floor = C.CUP["base_thickness"] + C.SPOON_HEAD_RADIUS + DROP
    obj_goal = target + [0.0, 0.0, floor] - obj_goal_rot @ head
    return obj_goal - goal_rot @ offset, goal_rot


def _grasp(model, step: SubStep, poses, q_from):
    """The grasp of `step.obj` at `poses` [6, 7]: (tool centre point [3], gripper frame [3, 3],
    pre-grasp joints [6], grasp joints [6], worst IK error of the two in m)."""
    # A cup closes across the line from the bowl's centre to its slot, so that neither finger
    # enters the other cup's slot; where IK cannot reach that pair of wall plates (it stalls in a
    # local minimum for some frames near the arm's base), the next pair round the cup, 60 degrees
    # off, is tried.
    closings = [None]
    if step.obj in C.CUPS:
        slot = slot_offset(step.slot, poses[step.target])
        closing = np.cross([0.0, 0.0, 1.0], [*slot, 0.0])
        rot = quat_to_mat(poses[step.obj][3:])
        normals = [rot @ p[1][:, 0] for p in wall_plates(C.CUP)[: C.CUP["walls"] // 2]]
        closings = sorted(normals, key=lambda n: -abs(n @ closing))
    best = None
    for closing in closings:
        tcp, rot = grasp_pose(step.obj, poses[step.obj], step.arm, closing)
        q_pre, pre_err, _, rot = solve_grasp_ik(
            model, step.arm, tcp - rot[:, 0] * APPROACH, rot, q_from
        )
        q_grasp, grasp_err, _ = solve_ik(model, step.arm, tcp, rot, q_pre)
        grasp = (tcp, rot, q_pre, q_grasp, max(pre_err, grasp_err))
        if best is None or grasp[4] < best[4]:
            best = grasp
        if best[4] <= REACH_TOL:
            break
    return best


def reach_error(model: mujoco.MjModel, step: SubStep, poses, target_pose=None) -> float:
    """The worst IK position error (m) of `step.arm` over the sub-step's grasp and its release
    above and at the place, planned from object poses [6, 7] with the object as grasped (the
    carry itself is planned again after the lift, from the grasp as it is). `target_pose` [7]
    stands in for the target's pose where it will have moved by then (a cup in the top bowl)."""
    poses = np.asarray(poses, float)
    tcp, rot, _, q_grasp, err = _grasp(model, step, poses, C.HOME_ARM)
    target = poses[step.target] if target_pose is None else target_pose
    goal, goal_rot = place_tcp(step, tcp, rot, poses[step.obj], target)
    solve = functools.partial(solve_ik_restarts, model, step.arm)
    q_over, over_err, _ = solve(goal + [0, 0, LIFT], goal_rot, q_grasp)
    _, place_err, _ = solve(goal, goal_rot, q_over)
    return max(err, over_err, place_err)


def straight_line(model, arm: str, start, end, rot, q_start, spacing: float = LINE_SPACING):
    """Joint waypoints [K, 6] that move `arm`'s tool centre point along the straight segment from
    `start` to `end` [3] with gripper frame `rot`, one IK solution every `spacing` metres, each
    from the one before. Joint-space interpolation between two poses bends the path; near objects
    a bend drags an open finger across a wall (and tips a cup), so moves near them are lines."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    k = max(1, int(np.ceil(np.linalg.norm(end - start) / spacing)))
    q, out = np.asarray(q_start, float), []
    for f in np.arange(1, k + 1) / k:
        q, *_ = solve_ik(model, arm, start + f * (end - start), rot, q, iters=50)
        out.append(q)
    return np.stack(out)


class PickPlace:
    """A pick-and-place sub-step as joint-space waypoints toward IK solutions, 50 Hz actions.

        pp = PickPlace(model, step, qpos, action)   # action: the targets in force now [14]
        while not pp.done:
            action = pp.act(qpos)                    # then step the world and read qpos

    Phases: open above the grasp, descend, close, lift; then, if the object rose with the
    gripper, from its pose in the hand measured after the lift: carry it above its place, lower,
    pause, open, rise and return home; if it did not (`failed`), open and return home.
    Descending, lifting, lowering and rising follow straight lines (`straight_line`); the moves
    between, high above the table, interpolate joints. The other arm holds its targets."""

    PHASE_STEPS = {
        "pre": 40,
        "down": 30,
        "close": 25,
        "lift": 40,
        "over": 60,
        "settle": 25,  # held at the place: the object comes to rest on it before the gripper opens
        "lower": 40,
        "open": 20,
        "rise": 30,
        "home": 40,
    }

    def __init__(self, model: mujoco.MjModel, step: SubStep, qpos, action):
        from envs.aloha import env as A

        self._A = A
        self.model, self.step = model, step
        self.k = C.ARMS.index(step.arm) * 7
        self.action = np.asarray(action, np.float32).copy()
        poses = A.object_poses(np.asarray(qpos))
        self.start_z = float(poses[step.obj, 2])
        q0 = self.action[self.k : self.k + 6]
        tcp, self.rot, q_pre, self.q_grasp, self.grasp_err = _grasp(model, step, poses, q0)
        self.grasp = (tcp, self.rot, poses[step.obj].copy())  # as planned, the object at rest
        line = functools.partial(straight_line, model, step.arm)
        pre = tcp - self.rot[:, 0] * APPROACH
        self.plan = [
            ("pre", q_pre[None], 1.0),
            (
                "down",
                np.concatenate([line(pre, tcp, self.rot, q_pre)[:-1], self.q_grasp[None]]),
                1.0,
            ),
            ("close", self.q_grasp[None], 0.0),
            ("lift", line(tcp, tcp + [0, 0, LIFT], self.rot, self.q_grasp), 0.0),
        ]
        self.phase, self.t, self.start = 0, 0, self.action.copy()
        self.place_err = np.nan
        self.done = self.failed = False

    def _after_lift(self, qpos) -> None:
        """Waypoints of the carry, from the grasp as it is after the lift; or, if the object did
        not rise with the gripper, of letting go."""
        A = self._A
        poses = A.object_poses(np.asarray(qpos))
        home = C.HOME_ACTION[None, self.k : self.k + 6]
        q_now = self.action[self.k : self.k + 6]
        if poses[self.step.obj, 2] - self.start_z < LIFTED:
            self.failed = True
            self.plan += [("open", q_now[None], 1.0), ("home", home, 1.0)]
            return
        data = mujoco.MjData(self.model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, data)
        site = tcp_site(self.model, self.step.arm)
        tcp_pos, tcp_rot = data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()
        # A bowl hangs from its rim in the hand, and swings back level as it lands, so it is
        # placed from the grasp as planned (the bowl upright); a cup or utensil, from the grasp as
        # it is.
        held = self.grasp if self.step.obj in C.BOWLS else (tcp_pos, tcp_rot, poses[self.step.obj])
        goal, goal_rot = place_tcp(self.step, *held, poses[self.step.target])
        solve = functools.partial(solve_ik_restarts, self.model, self.step.arm)
        line = functools.partial(straight_line, self.model, self.step.arm)
        above = goal + [0, 0, LIFT]
        q_over, *_ = solve(above, goal_rot, q_now)
        q_place, self.place_err, _ = solve(goal, goal_rot, q_over)
        lower = np.concatenate([line(above, goal, goal_rot, q_over)[:-1], q_place[None]])
        self.plan += [
            ("over", q_over[None], 0.0),
            ("lower", lower, 0.0),
            ("settle", q_place[None], 0.0),
            ("open", q_place[None], 1.0),
            ("rise", line(goal, goal + [0, 0, RISE], goal_rot, q_place), 1.0),
            ("home", home, 1.0),
        ]

    def act(self, qpos) -> np.ndarray:
        """The next action [14] given the world's qpos now."""
        if self.done:
            return self.action.copy()
        name, qs, g_end = self.plan[self.phase]
        n = self.PHASE_STEPS[name]
        self.t += 1
        # Through the phase's waypoints at an even pace, from the targets it started from.
        path = np.concatenate([self.start[None, self.k : self.k + 6], qs])
        f = min(self.t / n, 1.0) * (len(path) - 1)
        i = min(int(f), len(path) - 2)
        self.action = self.start.copy()
        self.action[self.k : self.k + 6] = path[i] + (path[i + 1] - path[i]) * (f - i)
        g0 = self.start[self.k + 6]
        self.action[self.k + 6] = g0 + (g_end - g0) * min(self.t / n, 1.0)
        self.action = self.action.astype(np.float32)
        if self.t >= n:
            self.phase, self.t, self.start = self.phase + 1, 0, self.action.copy()
            if name == "lift":
                self._after_lift(qpos)
            self.done = self.phase == len(self.plan)
        return self.action.copy()


# ---------------------------------------------------------------- the task's plan and episodes


def arm_for(point) -> str:
    """The arm on the point's side of the table."""
    return "left" if point[0] < 0 else "right"


def _other(arm: str) -> str:
    return C.ARMS[1 - C.ARMS.index(arm)]


def _choose_arm(model, step: SubStep, poses, target_pose=None) -> SubStep:
    """`step` with the arm on its object's side, or the other arm where only that one reaches
    both the grasp and the place (reach_error)."""
    err = reach_error(model, step, poses, target_pose)
    if err <= REACH_TOL:
        return step
    other = dataclasses.replace(step, arm=_other(step.arm))
    if reach_error(model, other, poses, target_pose) < err:
        return other
    return step


def plan_substeps(poses, model: mujoco.MjModel | None = None) -> list[SubStep]:
    """The sub-steps that stack the kitchen from object poses [6, 7] (`planned_substeps`)."""
    return [step for step, _ in planned_substeps(poses, model)]


def planned_substeps(poses, model: mujoco.MjModel | None = None) -> list[tuple[SubStep, object]]:
    """(sub-step, target pose [7] or None) of each sub-step that stacks the kitchen from object
    poses [6, 7], the target pose being where the target will stand when the sub-step starts (None:
    where it stands now). The plan: the bowl farther from the
    table's middle into the nearer one (the base bowl), each cup into the top bowl, each utensil
    into a cup, in that order.

    Arms: each object is carried by the arm on its side of the table, unless only the other arm
    reaches its grasp and its place (then that one carries it; no hand-over is ever needed in
    layouts from sample_reachable_layout, in which the arm on each object's side reaches it and its
    target). Slots: a cup goes to the side of the top bowl its arm
    comes from (the left arm's toward -x), so that the two cups never cross; two cups of one arm
    go to its front and back. Each utensil goes into the cup its own arm placed, or, where one arm
    placed both, the two utensils into different cups."""
    from envs.aloha import env as A

    model = mj_model() if model is None else model
    poses = np.asarray(poses, float)
    near = A.base_bowl(poses)
    far = C.BOWLS[1 - C.BOWLS.index(near)]
    steps = [(_choose_arm(model, SubStep(far, near, arm_for(poses[far])), poses), None)]
    # The top bowl once stacked: on the base bowl's base.
    top = poses[near].copy()
    top[2] += C.BOWL["base_thickness"]
    cup_steps = [_choose_arm(model, SubStep(c, far, arm_for(poses[c])), poses, top) for c in C.CUPS]
    arms = [s.arm for s in cup_steps]
    if arms[0] != arms[1]:
        slots = [(1.0 if a == "right" else -1.0, 0.0) for a in arms]
    else:
        slots = [(0.0, 1.0), (0.0, -1.0)]
    cup_steps = [
        dataclasses.replace(s, slot=slot) for s, slot in zip(cup_steps, slots, strict=True)
    ]
    steps += [(step, top) for step in cup_steps]
    cup_of_arm = {s.arm: s.obj for s in cup_steps}
    utensil_arms = [arm_for(poses[u]) for u in C.UTENSILS]
    if utensil_arms[0] != utensil_arms[1] and len(cup_of_arm) == 2:
        cups = [cup_of_arm[a] for a in utensil_arms]
    else:
        cups = list(C.CUPS)
    for utensil, cup in zip(C.UTENSILS, cups, strict=True):
        slot = next(s.slot for s in cup_steps if s.obj == cup)
        cup_pose = top.copy()
        cup_pose[:2] += slot_offset(slot, top)
        cup_pose[2] += C.BOWL["base_thickness"]
        cup_pose[3:] = (1.0, 0.0, 0.0, 0.0)
        step = _choose_arm(model, SubStep(utensil, cup, arm_for(poses[utensil])), poses, cup_pose)
        steps.append((step, cup_pose))
    return steps


def side_reach_error(poses, model: mujoco.MjModel | None = None) -> float:
    """The worst IK position error (m, reach_error) over the sub-steps planned from poses [6, 7]
    of the arm on each object's side (infinite where the plan gives a sub-step to the other arm:
    the long reach across the table swings the object through the air)."""
    model = mj_model() if model is None else model
    poses = np.asarray(poses, float)
    worst = 0.0
    for step, target in planned_substeps(poses, model):
        if step.arm != arm_for(poses[step.obj]):
            return np.inf
        worst = max(worst, reach_error(model, step, poses, target))
    return worst


MAX_LAYOUT_DRAWS = 16


def sample_reachable_layout(rng, model: mujoco.MjModel | None = None) -> tuple[np.ndarray, int]:
    """(object poses [6, 7], draws) of a layout from env.sample_layout in which the arm on
    each object's side reaches its grasp and place (side_reach_error <= REACH_TOL), and how many
    layouts were drawn for it: `rng` itself first, then keys split from it, up to
    MAX_LAYOUT_DRAWS (the last is kept whatever its reach).

    The reach regions keep most layouts reachable, but IK has no room in a few (an object near
    the end of its region with its target beyond the other end): objects are placed where the arms
    reach them, as a real kitchen scene is laid out. The filter needs IK, so it runs outside jit;
    AlohaEnv.reset draws from the unfiltered sampler."""
    import jax

    from envs.aloha import env as A

    model = mj_model() if model is None else model
    key = rng
    for draw in range(1, MAX_LAYOUT_DRAWS):
        poses = np.asarray(A.sample_layout(key))
        if side_reach_error(poses, model) <= REACH_TOL:
            return poses, draw
        rng, key = jax.random.split(rng)
    return np.asarray(A.sample_layout(key)), MAX_LAYOUT_DRAWS


def run_episode(poses, engine=None, steps: list[SubStep] | None = None, attempts: int = 3) -> dict:
    """One expert episode on MuJoCo's C engine from object poses [6, 7], arms at home.

    Each sub-step is tried up to `attempts` times: after a try its placement is read from the
    world (tasks.placements), and a grasp that slipped or a placement that missed is tried
    again from where the object lies now, under the same instruction. A sub-step that fails every
    try is left undone and the episode goes on with the next.

    Returns qpos [T + 1, 58] (the first is the start), action [T, 14], instruction [T] (index into
    `texts`, the sub-step each action belongs to), texts, reward [T + 1], tries [sub-steps] (how
    many tries each sub-step took; 0 for those never started) and ik_error [tries, 2] (each try's IK
    position error at the grasp and at the place; NaN for a place never planned)."""
    from envs.aloha import env as A

    engine = A.CEngine(num_threads=1) if engine is None else engine
    steps = plan_substeps(poses, engine.model) if steps is None else steps
    action = C.HOME_ACTION.copy()
    qpos = np.asarray(A.qpos_from(action, poses))[None]
    qvel = np.zeros((1, engine.model.nv), np.float32)
    out = {"qpos": [qpos[0]], "action": [], "instruction": []}
    ik_error, tries = [], np.zeros(len(steps), np.int32)
    for i, step in enumerate(steps):
        for _ in range(attempts):
            tries[i] += 1
            primitive = PickPlace(engine.model, step, qpos[0], action)
            while not primitive.done:
                action = primitive.act(qpos[0])
                qpos, qvel = engine.step(qpos, qvel, A.ctrl_from_action(action[None]))
                out["qpos"].append(qpos[0])
                out["action"].append(action)
                out["instruction"].append(i)
            ik_error.append((primitive.grasp_err, primitive.place_err))
            if bool(T.placements(A.object_poses(qpos[0]))[step.placement]):
                break
    out = {k: np.stack(v) for k, v in out.items()}
    out["texts"] = [s.text for s in steps]
    out["tries"] = tries
    out["ik_error"] = np.array(ik_error)
    out["reward"] = np.asarray(T.score(A.object_poses(out["qpos"]))[0])
    return out
