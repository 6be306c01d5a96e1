"""The MJCF of the bimanual ALOHA-style kitchen scene, generated from `envs.aloha.constants`.

Two ViperX-300-like arms (6 revolute joints each: waist, shoulder, elbow, forearm roll, wrist angle,
wrist rotate; a parallel two-finger gripper on two slide joints), a table, two bowls, two cups and
two utensils with free joints.

Why primitives and not the robot's meshes: ACT's ViperX meshes need an old MuJoCo, and Menagerie's
model draws and collides with STL meshes; meshes cost MJX a convex-convex collision per pair (its
slowest path, limited to small hulls), and the renderer (`envs.aloha.render`, `mjx.ray`) would
cast against every triangle. Every geom here is a plane, capsule or box, so the scene has five
collision pair types (plane-box, plane-capsule, box-box, capsule-box, capsule-capsule), each one
MJX implements in 3.17 (`mjx.put_model` raises NotImplementedError otherwise: it lacks
box-cylinder, for one, and `mjx.ray` cannot hit cylinders). Each pair type is one more collision
function MJX compiles, which is why the spoon's head is a capsule and not a sphere.

Collision: only the finger pads of the arms collide (links pass through objects and each other;
the expert keeps them clear), and the contact filter (contype / conaffinity bits, CONTACT_BITS)
keeps the candidate pairs few, since MJX tests every candidate pair on every step:

    table        every object geom, the pads
    bowl base    bowl bases, cup bases, bowl walls, utensils, pads
    cup base     cup bases, bowl walls, utensils, pads
    walls        utensils, pads (bowl and cup walls alike)
    utensil      utensils, pads

A nested bowl or a cup in a bowl rests on its base and is held by base-wall contacts, so the task's
placements need no wall-wall contact. The price: walls pass through walls, so two containers pushed
together side by side meet only at their bases, after their rims have overlapped (by up to 9 cm
for two bowls); a wall dragged into another container's wall passes through it. The expert keeps
containers apart. MJX's `max_geom_pairs` (the nearest candidates of each collision function) and
`max_contact_points` (the deepest contacts) are custom numerics, ignored by the C engine, that keep
a step's constraint count near what is ever in contact (constants.MJX_MAX_*).

Options: Euler integration (joint damping is implicit in it), the CG solver and a sparse
Jacobian: MJX on CPU once hung inside LAPACK with Newton's dense Cholesky (see envs/tabletop/assets/
tabletop.xml).
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from envs.aloha import constants as C

# Contact bits: contype marks what a geom is, conaffinity what it accepts (module docstring).
_TABLE, _BOWL_BASE, _CUP_BASE, _BOWL_WALL, _CUP_WALL, _UTENSIL, _PAD = 1, 2, 4, 8, 16, 32, 64
CONTACT_BITS = {
    "table": (_TABLE, _BOWL_BASE | _CUP_BASE | _BOWL_WALL | _CUP_WALL | _UTENSIL | _PAD),
    "bowl_base": (_BOWL_BASE, _BOWL_BASE | _CUP_BASE | _BOWL_WALL | _UTENSIL | _PAD),
    "cup_base": (_CUP_BASE, _CUP_BASE | _BOWL_WALL | _UTENSIL | _PAD),
    "bowl_wall": (_BOWL_WALL, _UTENSIL | _PAD),
    "cup_wall": (_CUP_WALL, _UTENSIL | _PAD),
    "utensil": (_UTENSIL, _UTENSIL | _PAD),
    "pad": (_PAD, 0),
}
# Geom groups: what `mjx.ray` and MuJoCo's viewer draw (0-2) and what only collides (3).
VISIBLE_GROUPS = (1, 1, 1, 0, 0, 0)


def _f(*values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _rgba(rgb, alpha=1.0) -> str:
    return _f(*(np.asarray(rgb) / 255.0), alpha)


def _contact(kind: str) -> str:
    contype, conaffinity = CONTACT_BITS[kind]
    return f'contype="{contype}" conaffinity="{conaffinity}"'


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera `xyaxes` (x right, y up; it looks along -z) to look from pos at target."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward)


def _camera(name: str, spec: dict) -> str:
    x, y = look_at(spec["pos"], spec["target"])
    return (
        f'<camera name="{name}" mode="fixed" pos="{_f(spec["pos"])}" xyaxes="{_f(x, y)}" '
        f'fovy="{spec["fovy"]:g}"/>'
    )


# ---------------------------------------------------------------- arms


def _link_visuals(link: str) -> str:
    """Capsules and boxes that draw a link (no collision, no mass: inertia is explicit)."""
    off = C.LINK_OFFSETS
    caps = {
        "shoulder": ((0, 0, -0.01), (0, 0, 0.045), 0.034),
        "upper_arm": ((0, 0, 0), off["upper_forearm"], 0.024),
        "upper_forearm": ((0, 0, 0), off["lower_forearm"], 0.022),
        "lower_forearm": ((0, 0, 0), off["wrist"], 0.02),
        "wrist": ((0, 0, 0), off["gripper"], 0.018),
    }
    if link in caps:
        a, b, r = caps[link]
        return f'<geom class="arm_visual" type="capsule" fromto="{_f(a, b)}" size="{r}"/>'
    # The gripper: a palm block across the finger rail and a camera mount on top.
    return (
        '<geom class="arm_visual" type="box" pos="0.055 0 0" size="0.03 0.05 0.018"/>'
        '<geom class="arm_visual" type="box" pos="0.025 0 0.035" size="0.01 0.012 0.018"/>'
    )


def _finger(arm: str, side: str) -> str:
    """A finger on a slide joint along the gripper's +y (left) or -y (right) axis."""
    sign = 1.0 if side == "left" else -1.0
    px, pt, pw = C.PAD_HALF
    stem_len = (C.PAD_X - 0.085) / 2
    return (
        f'<body name="{arm}/{side}_finger" pos="0 0 0" gravcomp="1">'
        f'<inertial pos="{_f(C.PAD_X, sign * pt, 0)}" mass="{C.FINGER_MASS}" '
        f'diaginertia="1e-5 1e-5 1e-5"/>'
        f'<joint name="{arm}/{side}_finger" class="finger" axis="{_f(0, sign, 0)}"/>'
        f'<geom class="arm_visual" type="box" pos="{_f(0.085 + stem_len, sign * pt, 0)}" '
        f'size="{_f(stem_len, pt, pw * 0.8)}"/>'
        f'<geom name="{arm}/{side}_pad" class="pad" type="box" '
        f'pos="{_f(C.PAD_X, sign * pt, 0)}" size="{_f(px, pt, pw)}"/>'
        "</body>"
    )


def _arm(arm: str) -> str:
    yaw = C.ARM_BASE_YAW[arm]
    quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    links = ["shoulder", "upper_arm", "upper_forearm", "lower_forearm", "wrist", "gripper"]
    inner = _finger(arm, "left") + _finger(arm, "right")
    inner += f'<site name="{arm}/tcp" pos="{_f(C.TCP_OFFSET)}" size="0.005" group="4"/>'
    inner += _camera(f"{arm}_wrist", C.WRIST_CAMERA)
    for link, joint in zip(reversed(links), reversed(C.ARM_JOINTS), strict=True):
        mass, inertia = C.LINK_INERTIA[link]
        com = np.asarray(C.LINK_OFFSETS.get(_next(link), (0.04, 0, 0)), float) / 2
        lo, hi = C.JOINT_RANGES[joint]
        inner = (
            f'<body name="{arm}/{link}" pos="{_f(C.LINK_OFFSETS[link])}" gravcomp="1">'
            f'<inertial pos="{_f(com)}" mass="{mass}" diaginertia="{_f(inertia)}"/>'
            f'<joint name="{arm}/{joint}" axis="{_f(C.JOINT_AXES[joint])}" range="{lo} {hi}" '
            f'damping="{C.JOINT_DAMPING[joint]}" armature="{C.JOINT_ARMATURE[joint]}"/>'
            f"{_link_visuals(link)}{inner}</body>"
        )
    return (
        f'<body name="{arm}/base" pos="{_f(C.ARM_BASE_POS[arm])}" quat="{_f(quat)}">'
        '<geom class="arm_visual" type="box" pos="0 0 0.02" size="0.06 0.06 0.04"/>'
        f"{inner}</body>"
    )


def _next(link: str) -> str | None:
    order = ["shoulder", "upper_arm", "upper_forearm", "lower_forearm", "wrist", "gripper"]
    i = order.index(link)
    return order[i + 1] if i + 1 < len(order) else None


def _arm_actuators(arm: str) -> str:
    out = []
    for joint in C.ARM_JOINTS:
        lo, hi = C.JOINT_RANGES[joint]
        f = C.JOINT_FORCE_LIMIT[joint]
        out.append(
            f'<position name="{arm}/{joint}" joint="{arm}/{joint}" kp="{C.JOINT_KP[joint]}" '
            f'ctrlrange="{lo} {hi}" forcerange="{-f} {f}"/>'
        )
    for side in ("left", "right"):
        out.append(
            f'<position name="{arm}/{side}_finger" joint="{arm}/{side}_finger" class="finger"/>'
        )
    return "".join(out)


# ---------------------------------------------------------------- objects


WALL_CLEARANCE = 5e-4  # the plates' lowest corner stays this far above the container's bottom


def wall_plates(spec: dict) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(centre [3], rotation [3, 3], half sizes [3]) of each wall plate of a container.

    Plate i faces azimuth 2 pi i / walls; its local x is the outward normal, y the tangent and z the
    slant (up the wall), leaning outward by atan((rim - bottom) / height) from vertical. Its
    mid-surface runs from just above the bottom (so that a container rests on its base alone, not
    on the plates' tilted bottom edges) to the rim at `height`."""
    n, h, t = spec["walls"], spec["height"], spec["wall_thickness"]
    r0, r1 = spec["bottom_apothem"], spec["rim_apothem"]
    tilt = np.arctan2(r1 - r0, h)
    z0 = t / 2 * np.sin(tilt) + WALL_CLEARANCE
    slant_half = (h - z0) / np.cos(tilt) / 2
    zc = (z0 + h) / 2
    rc = r0 + (r1 - r0) * zc / h
    # Wide enough to close the ring at the rim; the plates overlap lower down.
    width_half = (r1 + t / 2) * np.tan(np.pi / n)
    plates = []
    for i in range(n):
        phi = 2 * np.pi * i / n
        normal = np.array([np.cos(phi) * np.cos(tilt), np.sin(phi) * np.cos(tilt), -np.sin(tilt)])
        tangent = np.array([-np.sin(phi), np.cos(phi), 0.0])
        slant = np.cross(normal, tangent)
        centre = np.array([np.cos(phi) * rc, np.sin(phi) * rc, zc])
        rot = np.stack([normal, tangent, slant], axis=1)
        plates.append((centre, rot, np.array([t / 2, width_half, slant_half])))
    return plates


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot).reshape(-1))
    return q


def _container(name: str, spec: dict, rgb, kind: str) -> str:
    geoms = [
        f'<geom name="{name}/base" class="object" {_contact(kind + "_base")} type="box" '
        f'pos="{_f(0, 0, spec["base_thickness"] / 2)}" '
        f'size="{_f(spec["base_half_side"], spec["base_half_side"], spec["base_thickness"] / 2)}" '
        f'rgba="{_rgba(rgb)}"/>'
    ]
    for i, (centre, rot, half) in enumerate(wall_plates(spec)):
        geoms.append(
            f'<geom name="{name}/wall{i}" class="object" {_contact(kind + "_wall")} type="box" '
            f'pos="{_f(centre)}" quat="{_f(_quat(rot))}" size="{_f(half)}" rgba="{_rgba(rgb)}"/>'
        )
    return _object_body(name, spec["mass"], (0, 0, spec["height"] / 3), "".join(geoms))


def _utensil(name: str, body: str, rgb) -> str:
    """`name` is "spoon" (a capsule head across the handle) or "fork" (a flat box head)."""
    L, r = C.UTENSIL_HANDLE_HALF_LENGTH, C.UTENSIL_HANDLE_RADIUS
    geoms = (
        f'<geom name="{body}/handle" class="object" {_contact("utensil")} type="capsule" '
        f'fromto="{_f(-L, 0, 0, L, 0, 0)}" size="{r}" rgba="{_rgba(rgb)}"/>'
    )
    if name == "spoon":
        w = C.SPOON_HEAD_HALF_WIDTH
        x = C.HEAD_X[name]
        geoms += (
            f'<geom name="{body}/head" class="object" {_contact("utensil")} type="capsule" '
            f'fromto="{_f(x, -w, 0, x, w, 0)}" size="{C.SPOON_HEAD_RADIUS}" rgba="{_rgba(rgb)}"/>'
        )
    else:
        geoms += (
            f'<geom name="{body}/head" class="object" {_contact("utensil")} type="box" '
            f'pos="{_f(C.HEAD_X[name], 0, 0)}" size="{_f(C.FORK_HEAD_HALF)}" rgba="{_rgba(rgb)}"/>'
        )
    return _object_body(body, C.UTENSIL_MASS, (C.UTENSIL_COM_X, 0, 0), geoms)


def _object_body(name: str, mass: float, com, geoms: str) -> str:
    # Inertia of a thin shell/rod is small; a uniform estimate keeps free bodies well conditioned.
    i = mass * 0.004
    return (
        f'<body name="{name}" pos="0 0 0"><freejoint name="{name}"/>'
        f'<inertial pos="{_f(com)}" mass="{mass}" diaginertia="{_f(i, i, i)}"/>{geoms}</body>'
    )


def object_body_name(index: int) -> str:
    return C.OBJECTS[index].replace(" ", "_")


# ---------------------------------------------------------------- the scene


def mjcf() -> str:
    """The scene as an MJCF string."""
    objects = ""
    for i, name in enumerate(C.OBJECTS):
        body = object_body_name(i)
        if i in C.BOWLS:
            objects += _container(body, C.BOWL, C.RGB[name], "bowl")
        elif i in C.CUPS:
            objects += _container(body, C.CUP, C.RGB[name], "cup")
        else:
            objects += _utensil(name, body, C.RGB[name])
    cameras = "".join(_camera(n, C.STATIC_CAMERAS[n]) for n in ("top", "front"))
    return f"""<mujoco model="aloha_kitchen">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{C.SIM_DT}" integrator="Euler" solver="CG" jacobian="sparse" iterations="20"
          ls_iterations="10" cone="pyramidal"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <!-- Unused, but mjx.ray (3.17) indexes mat_rgba and fails on a model with no material. -->
  <asset><material name="unused" rgba="1 1 1 1"/></asset>
  <custom>
    <numeric name="max_geom_pairs" data="{C.MJX_MAX_GEOM_PAIRS}"/>
    <numeric name="max_contact_points" data="{C.MJX_MAX_CONTACT_POINTS}"/>
  </custom>
  <default>
    <geom contype="0" conaffinity="0" friction="0.8 0.005 0.0001" solref="0.01 1"
          solimp="0.9 0.95 0.001"/>
    <default class="arm_visual">
      <geom group="2" mass="0" rgba="{_rgba(C.ARM_RGB)}"/>
    </default>
    <!-- Pads: a harder contact (solimp dmax 0.99; mixed with an object's 0.95, 0.97) regularises
         the friction of a pinch less, so that a held utensil creeps less out of the fingertips
         under its weight (soft friction slips slowly under any steady load). -->
    <default class="pad">
      <geom group="1" {_contact("pad")} condim="3" friction="1.2 0.01 0.0001"
            solimp="0.95 0.99 0.001" rgba="{_rgba(C.FINGER_RGB)}"/>
    </default>
    <default class="object">
      <geom group="1" condim="3"/>
    </default>
    <default class="finger">
      <joint type="slide" range="{_f(C.FINGER_RANGE)}" damping="{C.FINGER_DAMPING}"
             armature="{C.FINGER_ARMATURE}"/>
      <position kp="{C.FINGER_KP}" ctrlrange="{_f(C.FINGER_CLOSED, C.FINGER_OPEN)}"
                forcerange="{-C.FINGER_FORCE_LIMIT} {C.FINGER_FORCE_LIMIT}"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="0 -0.4 1.5" dir="0 0.3 -1" directional="true"/>
    {cameras}
    <geom name="table" type="plane" size="0 0 1" {_contact("table")} group="3"
          rgba="0 0 0 0"/>
    <geom name="table_top" type="box" pos="0 0 -0.02" size="0.62 0.45 0.02" group="0"
          rgba="{_rgba(C.TABLE_RGB)}"/>
    {_arm("left")}
    {_arm("right")}
    {objects}
  </worldbody>
  <actuator>
    {_arm_actuators("left")}
    {_arm_actuators("right")}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(mjcf())
