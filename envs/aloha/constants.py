"""Constants of the bimanual ALOHA-style kitchen scene, in metres, radians, kilograms and seconds.

Frame (as in ALOHA and MuJoCo Menagerie's `aloha`): the table top is z = 0; the left arm's base sits
at x = -0.469 facing +x, the right arm's at x = +0.469 facing -x; the operator stands at -y.
"""

import numpy as np

# ---------------------------------------------------------------- control

SIM_DT = 0.004  # physics step: soft contacts (solref time constant 0.01) need dt <= 0.005
CTRL_DT = 0.02  # 50 Hz control, as ALOHA / ACT
N_SUBSTEPS = int(round(CTRL_DT / SIM_DT))
# MJX's caps (custom numerics, ignored by the C engine): the nearest candidate pairs per collision
# function and the deepest contacts per contact dimension (every contact here has dimension 3). A
# fully stacked scene has about 50 close box-box candidates and fewer than 60 touching contacts.
MJX_MAX_GEOM_PAIRS = 64
MJX_MAX_CONTACT_POINTS = 128

# ---------------------------------------------------------------- arms (ViperX-300-like)

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_BASE_POS = {"left": (-0.469, -0.019, 0.02), "right": (0.469, -0.019, 0.02)}
ARM_BASE_YAW = {"left": 0.0, "right": np.pi}

# Parent-to-child offsets of the ViperX 300 chain (base -> shoulder -> ... -> gripper), each
# body's joint sits at its origin. Axes: waist z; shoulder, elbow, wrist_angle y; the rolls x.
# With every joint at zero the upper arm points up and forearm and gripper point forward (+x).
LINK_OFFSETS = {
    "shoulder": (0.0, 0.0, 0.079),
    "upper_arm": (0.0, 0.0, 0.04805),
    "upper_forearm": (0.05955, 0.0, 0.3),
    "lower_forearm": (0.2, 0.0, 0.0),
    "wrist": (0.1, 0.0, 0.0),
    "gripper": (0.069744, 0.0, 0.0),
}
# Per joint, one row: axis; range of the real arm (Interbotix vx300s), also the actuator's control
# range; position-servo gain kp (N m / rad), damping (N m s / rad), armature (kg m^2) and force
# limit (N m), after Menagerie's identified ALOHA model. Gravity is compensated on the arm bodies
# (gravcomp), as the real servos' holding torque does, so a fixed target holds a fixed pose.
_JOINT_TABLE = {
    "waist": ((0, 0, 1), (-3.14158, 3.14158), 43.0, 5.76, 0.05, 35.0),
    "shoulder": ((0, 1, 0), (-1.85005, 1.25664), 265.0, 20.0, 0.395, 144.0),
    "elbow": ((0, 1, 0), (-1.76278, 1.6057), 227.0, 18.49, 0.383, 59.0),
    "forearm_roll": ((1, 0, 0), (-3.14158, 3.14158), 78.0, 6.78, 0.14, 22.0),
    "wrist_angle": ((0, 1, 0), (-1.8675, 2.23402), 37.0, 6.28, 0.05, 35.0),
    "wrist_rotate": ((1, 0, 0), (-3.14158, 3.14158), 10.4, 1.2, 0.02, 35.0),
}
JOINT_AXES, JOINT_RANGES, JOINT_KP, JOINT_DAMPING, JOINT_ARMATURE, JOINT_FORCE_LIMIT = (
    {j: row[k] for j, row in _JOINT_TABLE.items()} for k in range(6)
)
# (mass, diagonal inertia) of each moving link, rounded from the vx300s' identified inertials.
LINK_INERTIA = {
    "shoulder": (0.80, (0.0012, 0.0011, 0.0009)),
    "upper_arm": (0.79, (0.0091, 0.0089, 0.0008)),
    "upper_forearm": (0.32, (0.0014, 0.0013, 0.0002)),
    "lower_forearm": (0.41, (0.0006, 0.0005, 0.0002)),
    "wrist": (0.12, (0.00005, 0.00005, 0.00004)),
    "gripper": (0.67, (0.0011, 0.0008, 0.0005)),
}

# Gripper: two fingers slide along the gripper's y axis. A finger's joint value is the distance
# of its inner pad face from the gripper's centre plane (so the gap is twice it).
FINGER_RANGE = (0.0, 0.041)  # physical rail limits
FINGER_CLOSED, FINGER_OPEN = 0.002, 0.037  # software limits: gripper command 0 and 1
FINGER_KP = 1000.0
FINGER_DAMPING = 30.0
FINGER_ARMATURE = 0.05
FINGER_FORCE_LIMIT = 10.0  # N per finger: ample to hold a 0.15 kg bowl by friction
FINGER_MASS = 0.05
PAD_X = 0.13  # pad centre along the gripper's approach axis (x) = the tool centre point
PAD_HALF = (0.02, 0.004, 0.011)  # (along approach, thickness, width)
TCP_OFFSET = (PAD_X, 0.0, 0.0)  # tool centre point in the gripper link's frame

# ---------------------------------------------------------------- action (ACT's layout)

# Per arm: 6 joint targets (rad), then the gripper command in [0, 1] (0 closed, 1 open); left arm
# first. 14 numbers.
ACTION_SIZE = 14
GRIPPER_RANGE = (0.0, 1.0)
_ARM_LOW = [JOINT_RANGES[j][0] for j in ARM_JOINTS] + [GRIPPER_RANGE[0]]
_ARM_HIGH = [JOINT_RANGES[j][1] for j in ARM_JOINTS] + [GRIPPER_RANGE[1]]
ACTION_LOW = np.array(_ARM_LOW * 2, np.float32)
ACTION_HIGH = np.array(_ARM_HIGH * 2, np.float32)
# A neutral pose above the table, gripper open (ACT's start pose, arms folded forward).
HOME_ARM = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0], np.float32)
HOME_ACTION = np.concatenate([HOME_ARM, [1.0], HOME_ARM, [1.0]]).astype(np.float32)

# ---------------------------------------------------------------- objects

# Order is the object index everywhere (qpos, poses, labels).
OBJECTS = ("red bowl", "blue bowl", "green cup", "yellow cup", "spoon", "fork")
BOWLS, CUPS, UTENSILS = (0, 1), (2, 3), (4, 5)
NUM_OBJECTS = len(OBJECTS)

# Containers: a flat square base plus a ring of flat wall plates leaning outward, so that two
# bowls nest. A container's body frame sits at the centre of its bottom face, z up. Apothems are
# of the plates' mid-surface.
BOWL = dict(
    walls=8,
    bottom_apothem=0.065,  # room for both cups side by side on the top bowl's floor
    rim_apothem=0.09,
    height=0.05,
    wall_thickness=0.005,
    base_half_side=0.044,  # the largest square inside the octagonal floor
    base_thickness=0.012,  # thick enough that a nested bowl's walls clear the lower one's
    mass=0.15,
)
CUP = dict(
    walls=6,
    bottom_apothem=0.024,
    rim_apothem=0.027,
    height=0.06,
    wall_thickness=0.004,
    base_half_side=0.016,
    base_thickness=0.005,
    mass=0.2,  # a mug: heavy enough not to tip when a utensil leans on its rim
)
# Utensils: a capsule handle along the body's x axis with a head at +x (spoon: a short capsule
# across the handle, fork: a flat box). The body frame is the handle's centre.
UTENSIL_HANDLE_HALF_LENGTH = 0.055
# A 13 mm round handle: a top-down pinch holds a handle lying on the table only below its centre
# line, near the pads' tips (the tips stay clear of the table), and a thinner one (10 mm) crept out
# of the tips under its own weight during the carry.
UTENSIL_HANDLE_RADIUS = 0.0065
SPOON_HEAD_RADIUS = 0.01
SPOON_HEAD_HALF_WIDTH = 0.005  # half-length of the head capsule's axis, across the handle
FORK_HEAD_HALF = (0.018, 0.009, 0.003)
UTENSIL_MASS = 0.03
# Centre of mass along the body's x axis: the head's side of the handle's centre. The expert grasps
# the handle here, so that gravity puts no torque on the pinch.
UTENSIL_COM_X = 0.01
# Head centre along the body's x axis (the handle's end is at -UTENSIL_HANDLE_HALF_LENGTH).
HEAD_X = {
    "spoon": UTENSIL_HANDLE_HALF_LENGTH + 0.6 * SPOON_HEAD_RADIUS,
    "fork": UTENSIL_HANDLE_HALF_LENGTH + 0.8 * FORK_HEAD_HALF[0],
}
# Radius of a disc around each object's origin that holds its footprint, for layouts.
FOOTPRINT_RADIUS = np.array(
    [BOWL["rim_apothem"] / np.cos(np.pi / 8) + 0.003] * 2
    + [CUP["rim_apothem"] / np.cos(np.pi / 6) + 0.002] * 2
    + [UTENSIL_HANDLE_HALF_LENGTH + 2 * SPOON_HEAD_RADIUS] * 2,
    np.float32,
)

RGB = {
    "red bowl": (200, 50, 45),
    "blue bowl": (45, 85, 210),
    "green cup": (40, 165, 70),
    "yellow cup": (235, 200, 40),
    "spoon": (225, 225, 230),
    "fork": (150, 90, 200),
}
TABLE_RGB = (150, 120, 90)
ARM_RGB = (40, 40, 45)
FINGER_RGB = (90, 90, 95)
BACKGROUND_RGB = (60, 62, 70)

# Layout (envs.aloha.env.sample_layout): footprints inside |x| <= WORKSPACE_X (clear of the arms'
# bases) and WORKSPACE_Y, at least LAYOUT_MARGIN apart; each object takes the first free one of
# LAYOUT_CANDIDATES uniform draws inside its reach region.
WORKSPACE_X = 0.40
WORKSPACE_Y = (-0.20, 0.25)
LAYOUT_MARGIN = 0.01
LAYOUT_CANDIDATES = 128
# Reach regions, as ALOHA's kitchen scenes are laid out (the objects between the arms). An arm
# reaches straight down to the table out to about 0.47 m from its base, that is to the table's
# middle (x = 0) and not beyond, so: the base bowl (the one the other is stacked into, and the cups
# into that) stands in the shared middle, |x| <= CENTRE_X, where a cup from either side lands in it
# from above; the other bowl stands on a random side, SIDE_BOWL_X <= |x| (its outer part, which
# leaves that side room for a cup and a utensil), and one cup and one utensil stand on each side,
# SIDE_X[0] <= |x| <= SIDE_X[1], where that side's arm picks them from above.
CENTRE_X = 0.03
SIDE_BOWL_X = 0.26
SIDE_X = (0.08, 0.34)
# For the rare draw that finds no room: one fixed layout inside the regions (base bowl first, then
# the other bowl, the cups and the utensils), mirrored at random, identities shuffled within kinds.
FALLBACK_LAYOUT = np.array(
    [(0.0, 0.13), (-0.28, 0.13), (-0.1, -0.1), (0.25, 0.15), (-0.25, -0.12), (0.24, -0.12)],
    np.float32,
)

# ---------------------------------------------------------------- cameras

# ALOHA's four views: cam_high (top), cam_low (front), and one on each wrist. Static cameras look
# from `pos` at `target`; fovy in degrees.
CAMERAS = ("top", "front", "left_wrist", "right_wrist")
STATIC_CAMERAS = {
    "top": dict(pos=(0.0, -0.30, 0.95), target=(0.0, 0.03, 0.0), fovy=48.0),
    "front": dict(pos=(0.0, -0.62, 0.32), target=(0.0, 0.05, 0.02), fovy=52.0),
}
# Wrist cameras ride on the gripper link, above the gripper, looking along the approach axis and
# down toward the fingertips.
WRIST_CAMERA = dict(pos=(0.045, 0.0, 0.06), target=(0.2, 0.0, -0.01), fovy=72.0)
IMAGE_SHAPE = (24, 40)  # the paper's base video resolution, per view
