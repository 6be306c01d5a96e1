"""Constants of the tabletop pushing board (Language-Table-like), in metres and seconds."""

import numpy as np

# Board extent, as in Language Table (x: away from the robot, y: left/right).
X_MIN, X_MAX = 0.15, 0.60
Y_MIN, Y_MAX = -0.3048, 0.3048
BOARD_CENTER = np.array([(X_MIN + X_MAX) / 2, 0.0], np.float32)

# Collision radii (all collision is planar circle-circle: spheres on planar joints).
BLOCK_RADIUS = 0.03
PUSHER_RADIUS = 0.012

# Control.
CTRL_DT = 0.1  # 10 Hz control
SIM_DT = 0.02  # physics step; CTRL_DT / SIM_DT substeps in a lax.scan
N_SUBSTEPS = int(round(CTRL_DT / SIM_DT))
ACTION_LIMIT = 0.1  # |delta x|, |delta y| of the pusher target per control step
# The camera draws IMAGE_MARGIN of border around the board (render.py). The pusher may move over
# the board's rim (it passes above the walls, as Language Table's arm does) by exactly that much:
# its centre never leaves the picture (as Language Table bounds its workspace inside the camera's
# view), and a pusher on the rim touches a block lying against the wall (BLOCK_RADIUS + IMAGE_MARGIN
# = BLOCK_RADIUS + PUSHER_RADIUS from the block's centre), so it can still get behind it.
IMAGE_MARGIN = 0.012
PUSHER_REACH_MARGIN = IMAGE_MARGIN
PUSHER_X_RANGE = (X_MIN - PUSHER_REACH_MARGIN, X_MAX + PUSHER_REACH_MARGIN)
PUSHER_Y_RANGE = (Y_MIN - PUSHER_REACH_MARGIN, Y_MAX + PUSHER_REACH_MARGIN)
# What the top-down camera's image spans: x at its top and bottom edges, y at its left and right
# edges (metres; render.pixel_centres). A policy's keypoint reader places its pixel grid on it.
IMAGE_EXTENT = (X_MAX + IMAGE_MARGIN, X_MIN - IMAGE_MARGIN, Y_MAX + IMAGE_MARGIN,
                Y_MIN - IMAGE_MARGIN)

# The 8-block set: 4 colours x 2 shapes. Order is the block index everywhere (qpos, poses, labels).
COLORS = ("red", "blue", "green", "yellow")
SHAPES = ("cube", "moon")
BLOCKS = tuple((c, s) for c in COLORS for s in SHAPES)
BLOCK_NAMES = tuple(f"{c} {s}" for c, s in BLOCKS)
NUM_BLOCKS = len(BLOCKS)
BLOCK_COLOR_INDEX = np.array([COLORS.index(c) for c, _ in BLOCKS], np.int32)
BLOCK_SHAPE_INDEX = np.array([SHAPES.index(s) for _, s in BLOCKS], np.int32)

RGB = {
    "red": (220, 40, 40),
    "blue": (40, 80, 230),
    "green": (30, 170, 60),
    "yellow": (240, 210, 30),
}
BOARD_RGB = (200, 200, 200)
BORDER_RGB = (90, 90, 90)
PUSHER_RGB = (255, 255, 255)

# Minimum centre distance between blocks (and block-pusher) in a sampled layout.
MIN_SEPARATION = 2 * BLOCK_RADIUS + 0.005
