"""The bimanual ALOHA-style kitchen scene: MJCF on both engines, grasping, views, score, actions.

Two MJX programs are compiled (module fixture `mjx_rollout`: two worlds vmapped through
`AlohaEnv.init_state` and a scan of `AlohaEnv.step`; and the grasp-and-lift, physics only);
everything else runs on MuJoCo's C engine or in small jitted functions.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.aloha import constants as C
from envs.aloha import env as A
from envs.aloha import tasks as T
from envs.aloha.expert import (
    grasp_pose,
    gripper_rotation,
    plan_substeps,
    run_episode,
    sample_reachable_layout,
    solve_grasp_ik,
    solve_ik,
)
from envs.aloha.render import camera_rays, project
from envs.aloha.scene import WALL_CLEARANCE, mj_model, wall_plates
from envs.physics import physics_step

# ---------------------------------------------------------------- scene


def test_scene_is_primitives_that_mjx_collides():
    m = mj_model()
    assert (m.nq, m.nv, m.nu, m.ncam) == (A.NQ, 52, 16, 4)
    kinds = {mujoco.mjtGeom(t) for t in m.geom_type}
    g = mujoco.mjtGeom
    assert kinds <= {g.mjGEOM_PLANE, g.mjGEOM_SPHERE, g.mjGEOM_CAPSULE, g.mjGEOM_BOX}
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    mjx.put_model(m)  # raises NotImplementedError for a pair MJX cannot collide
    pairs = {(g(m.geom_type[a]), g(m.geom_type[b])) for a, b, _ in collision_driver.geom_pairs(m)}
    assert all(collision_driver.has_collision_fn(a, b) for a, b in pairs)
    # The pairs grasping and stacking rely on are candidates.
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)}
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    candidates = {tuple(sorted((a, b))) for a, b, _ in collision_driver.geom_pairs(m)}
    for a, b in (
        ("left/left_pad", "green_cup/wall0"),
        ("right/right_pad", "spoon/handle"),
        ("red_bowl/base", "blue_bowl/wall3"),
        ("green_cup/base", "red_bowl/wall5"),
        ("fork/head", "yellow_cup/wall1"),
        ("table", "red_bowl/base"),
    ):
        assert {a, b} <= names and tuple(sorted((gid(a), gid(b)))) in candidates, (a, b)
    for a, b in (("red_bowl/wall0", "blue_bowl/wall0"), ("left/left_pad", "left/right_pad")):
        assert tuple(sorted((gid(a), gid(b)))) not in candidates, (a, b)


def test_arm_kinematics_and_control_rate():
    m = mj_model()
    assert m.opt.timestep * C.N_SUBSTEPS == pytest.approx(0.02)  # 50 Hz control
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # all joints zero: upper arm up, forearm and gripper forward
    tcp = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "left/tcp")]
    base = np.array(C.ARM_BASE_POS["left"])
    reach = sum(C.LINK_OFFSETS[k][0] for k in C.LINK_OFFSETS) + C.PAD_X
    np.testing.assert_allclose(tcp - base, [reach, 0, 0.079 + 0.04805 + 0.3], atol=1e-6)
    assert m.njnt == 2 * 8 + C.NUM_OBJECTS


def test_bowls_nest_and_wall_plates_close_the_ring():
    for spec in (C.BOWL, C.CUP):
        plates = wall_plates(spec)
        assert len(plates) == spec["walls"]
        for centre, rot, half in plates:
            np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
            top = centre + rot[:, 2] * half[2]
            assert top[2] == pytest.approx(spec["height"], abs=1e-9)
            assert np.hypot(*top[:2]) == pytest.approx(spec["rim_apothem"], abs=1e-9)
            signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # [8, 3]
            corners = centre + (signs * half) @ rot.T
            assert corners[:, 2].min() == pytest.approx(WALL_CLEARANCE, abs=1e-9)
    # A bowl resting on another's base clears its walls (walls do not collide with walls).
    b = C.BOWL
    slope = (b["rim_apothem"] - b["bottom_apothem"]) / b["height"]
    horizontal_thickness = b["wall_thickness"] * np.hypot(1, slope)
    assert slope * b["base_thickness"] >= horizontal_thickness - 1e-9


def _layouts(n=300):
    return np.asarray(jax.jit(jax.vmap(A.sample_layout))(jax.random.split(jax.random.key(0), n)))


def test_layouts_keep_footprints_apart_on_the_table():
    poses = _layouts()
    xy = poses[..., :2]
    gap = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1) - (
        C.FOOTPRINT_RADIUS[:, None] + C.FOOTPRINT_RADIUS[None]
    )
    gap += np.eye(C.NUM_OBJECTS) * 1.0
    assert gap.min() >= C.LAYOUT_MARGIN - 1e-6
    r = C.FOOTPRINT_RADIUS
    assert np.all(np.abs(xy[..., 0]) + r <= C.WORKSPACE_X + 1e-6)
    assert np.all(xy[..., 1] - r >= C.WORKSPACE_Y[0] - 1e-6)
    assert np.all(xy[..., 1] + r <= C.WORKSPACE_Y[1] + 1e-6)
    np.testing.assert_allclose(np.linalg.norm(poses[..., 3:], axis=-1), 1.0, atol=1e-6)
    assert len(np.unique(np.round(xy[:, 0, 0], 3))) > 100, "layouts are diverse"


def test_layouts_keep_each_object_in_its_reach_region():
    """A random bowl in the middle, the other on a side's outer part, one cup and one utensil on
    each side; fallback layouts (rare) obey the same regions."""
    poses = _layouts()
    x = poses[..., 0]
    b0, b1 = C.BOWLS
    base = np.where(np.abs(x[:, b0]) <= np.abs(x[:, b1]), b0, b1)
    other = b0 + b1 - base
    rows = np.arange(len(poses))
    assert np.all(np.abs(x[rows, base]) <= C.CENTRE_X + 1e-6)
    assert 0.3 < np.mean(base == b0) < 0.7, "either bowl is the base"
    assert np.all(np.abs(x[rows, other]) >= C.SIDE_BOWL_X - 1e-6)
    x_side, _ = A.reach_regions()
    for i in (*C.CUPS, *C.UTENSILS):
        assert np.all(np.abs(x[:, i]) >= x_side[i, 0] - 1e-6)
        assert np.all(np.abs(x[:, i]) <= x_side[i, 1] + 1e-6)
    for pair in (C.CUPS, C.UTENSILS):
        assert np.all(np.sign(x[:, pair[0]]) == -np.sign(x[:, pair[1]])), "one of each per side"
    fallback = np.all(
        np.isin(np.round(np.abs(poses[..., :2]), 4), np.round(np.abs(C.FALLBACK_LAYOUT), 4)),
        axis=(1, 2),
    )
    assert fallback.mean() < 0.02


def test_every_sampled_object_is_in_grasp_reach_of_the_arm_on_its_side():
    """The regions' premise: each object's grasp is within reach of the arm on its side."""
    from envs.aloha.expert import arm_for

    m = mj_model()
    for poses in _layouts(4):
        for obj in range(C.NUM_OBJECTS):
            if obj == A.base_bowl(poses):
                continue
            arm = arm_for(poses[obj])
            tcp, rot = grasp_pose(obj, poses[obj], arm)
            _, err, _, _ = solve_grasp_ik(m, arm, tcp, rot)
            assert err < 5e-3, (obj, poses[obj, :2], err)


def test_reachable_layouts_draw_again_where_the_arm_on_a_side_cannot_serve_it():
    """Seed 0's layout is served as sampled; seed 4's puts the far bowl where only the arm across
    the table reaches it, so it is drawn again, from a key split from the seed's."""
    from envs.aloha.expert import REACH_TOL, sample_reachable_layout, side_reach_error

    m = mj_model()
    poses, draws = sample_reachable_layout(jax.random.key(0), m)
    assert draws == 1
    np.testing.assert_array_equal(poses, np.asarray(A.sample_layout(jax.random.key(0))))
    assert side_reach_error(np.asarray(A.sample_layout(jax.random.key(4))), m) > REACH_TOL
    poses, draws = sample_reachable_layout(jax.random.key(4), m)
    assert draws > 1 and side_reach_error(poses, m) <= REACH_TOL
    assert not np.array_equal(poses, np.asarray(A.sample_layout(jax.random.key(4))))


# ---------------------------------------------------------------- C engine


def _upright(xy):
    """Poses [6, 7] of the objects at `xy` [6, 2] on the table plane, unrotated."""
    poses = np.zeros((C.NUM_OBJECTS, 7), np.float32)
    poses[:, 3] = 1.0
    poses[:, :2] = xy
    return poses


def _far_layout():
    """Objects upright and apart, away from the middle of the table."""
    poses = _upright(
        [
            (-0.3, 0.16),
            (0.3, 0.16),
            (0.0, 0.19),
            (0.32, -0.12),
            (-0.3, -0.14),
            (0.0, -0.15),
        ]
    )
    for i in C.UTENSILS:
        z, pitch = A.utensil_rest(i)
        poses[i, 2] = z
        poses[i, 3:] = [np.cos(pitch / 2), 0, np.sin(pitch / 2), 0]
    return poses


def _c_rollout(poses, actions, target=C.HOME_ACTION):
    """Run actions [T, 14] through the C engine as AlohaEnv.step applies them; qpos [T, 58]."""
    engine = A.CEngine(num_threads=1)
    qpos = np.asarray(A.qpos_from(target, poses))[None]
    qvel = np.zeros((1, engine.model.nv), np.float32)
    target = np.asarray(target, np.float32)
    out = []
    for a in actions:
        target = A.next_target(target, np.asarray(a, np.float32))
        qpos, qvel = engine.step(qpos, qvel, A.ctrl_from_action(target[None]))
        out.append(qpos[0])
    return np.stack(out)


def test_objects_rest_and_arms_hold_their_targets():
    poses = _far_layout()
    qpos = _c_rollout(poses, [C.HOME_ACTION] * 25)  # 0.5 s
    drift = np.abs(A.object_poses(qpos[-1])[:, :3] - poses[:, :3]).max()
    assert drift < 3e-3, f"objects settled by {drift:.4f} m"
    np.testing.assert_allclose(A.joints_from_qpos(qpos[-1]), C.HOME_ACTION, atol=2e-3)


def _lift_actions(obj, xy, tcp, rot, arm="left", lift=0.12):
    """Open gripper above, descend, close, lift: the layout [6, 7] with `obj` at `xy` and the
    actions [135, 14]; the lift starts at step 95."""
    m = mj_model()
    poses = _far_layout()
    poses[obj, :2] = xy
    tcp = np.asarray(tcp, float)
    q_pre, _, _, rot = solve_grasp_ik(m, arm, tcp - rot[:, 0] * 0.1, rot)
    q_grasp, err, _ = solve_ik(m, arm, tcp, rot, q_init=q_pre)
    q_up, *_ = solve_ik(m, arm, tcp + [0, 0, lift], rot, q_init=q_grasp)
    assert err < 2e-3
    k = C.ARMS.index(arm) * 7
    actions, a = [], C.HOME_ACTION.copy()
    for q, g, n in ((q_pre, 1, 40), (q_grasp, 1, 30), (q_grasp, 0, 25), (q_up, 0, 40)):
        start = a.copy()
        end = a.copy()
        end[k : k + 6], end[k + 6] = q, g
        for s in range(n):
            a = start + (end - start) * (s + 1) / n
            actions.append(a)
    return poses, np.stack(actions).astype(np.float32)


_LIFT_START = 94  # the last step before the lift


def _grasp_and_lift(obj, xy, tcp, rot, arm="left", lift=0.12):
    """The object's height before and after the lift, on the C engine."""
    poses, actions = _lift_actions(obj, xy, tcp, rot, arm, lift)
    z = A.object_poses(_c_rollout(poses, actions))[:, obj, 2]
    return z[_LIFT_START], z[-1]


def test_closing_the_gripper_and_lifting_lifts_cup_bowl_and_utensils():
    """The gripper rises 0.12 m; the object must follow by more than 0.08 m (it may slip a bit)."""
    # Cup: fingers straddle the whole cup, closing onto two opposite wall plates (grasp_pose).
    cup = _far_layout()[2]
    cup[:2] = (-0.15, 0.0)
    before, after = _grasp_and_lift(2, (-0.15, 0.0), *grasp_pose(2, cup, "left"))
    assert after - before > 0.08, ("cup", before, after)
    # Bowl: fingers pinch the rim plate facing the arm, the gripper along the wall's slant.
    b = C.BOWL
    tilt = np.arctan2(b["rim_apothem"] - b["bottom_apothem"], b["height"])
    normal = np.array([-np.cos(tilt), 0.0, -np.sin(tilt)])
    slant = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])
    r = b["bottom_apothem"] + 0.75 * (b["rim_apothem"] - b["bottom_apothem"])
    tcp = (0.0 - r, 0.0, 0.75 * b["height"])
    before, after = _grasp_and_lift(0, (0.0, 0.0), tcp, gripper_rotation(-slant, normal))
    assert after - before > 0.08, ("bowl", before, after)
    # Spoon and fork: the handle at the centre of mass, top-down (grasp_pose), from the other arm.
    for obj in C.UTENSILS:
        pose = _far_layout()[obj]
        pose[:2] = (0.12, 0.0)
        tcp, rot = grasp_pose(obj, pose, "right")
        before, after = _grasp_and_lift(obj, (0.12, 0.0), tcp, rot, arm="right")
        assert after - before > 0.08, (C.OBJECTS[obj], before, after)


@pytest.mark.slow
def test_closing_the_gripper_and_lifting_lifts_cup_and_spoon_in_mjx():
    """The same grasp and lift on MJX (physics only, two worlds vmapped): the cup (left arm) and the
    spoon (right arm) rise by more than 0.08 m, and within 2 mm of the C engine's heights."""
    cup = _far_layout()[2]
    cup[:2] = (-0.15, 0.0)
    spoon = _far_layout()[C.UTENSILS[0]]
    spoon[:2] = (0.12, 0.0)
    cases = [
        (2, _lift_actions(2, (-0.15, 0.0), *grasp_pose(2, cup, "left"))),
        (
            C.UTENSILS[0],
            _lift_actions(
                C.UTENSILS[0], (0.12, 0.0), *grasp_pose(C.UTENSILS[0], spoon, "right"), arm="right"
            ),
        ),
    ]
    env = A.AlohaEnv()

    def run(poses, actions):
        target = jnp.asarray(C.HOME_ACTION, jnp.float32)
        data = mjx.make_data(env.sys).replace(
            qpos=A.qpos_from(target, poses), ctrl=A.ctrl_from_action(target)
        )

        def body(carry, a):
            data, target = carry
            target = A.next_target(target, a)
            data = physics_step(env.sys, data, A.ctrl_from_action(target), C.N_SUBSTEPS)
            return (data, target), data.qpos

        return jax.lax.scan(body, (data, target), actions)[1]

    layouts = np.stack([poses for _, (poses, _) in cases])
    actions = np.stack([acts for _, (_, acts) in cases])
    qpos = np.asarray(jax.jit(jax.vmap(run))(layouts, actions))
    for w, (obj, (poses, acts)) in enumerate(cases):
        z = A.object_poses(qpos[w])[:, obj, 2]
        assert z[-1] - z[_LIFT_START] > 0.08, (C.OBJECTS[obj], z[_LIFT_START], z[-1])
        z_c = A.object_poses(_c_rollout(poses, acts))[:, obj, 2]
        np.testing.assert_allclose(z[[_LIFT_START, -1]], z_c[[_LIFT_START, -1]], atol=2e-3)


def _full_stack():
    """Every placement done by hand: nested bowls, both cups in the top bowl, a utensil leaning in
    each cup."""
    p = _apart()
    bt, ct = C.BOWL["base_thickness"], C.CUP["base_thickness"]
    p[0, :2] = (0.0, 0.05)
    p[1, :3] = p[0, :3] + [0.0, 0.0, bt + 0.001]
    p[2, :3] = p[1, :3] + [0.033, 0.0, bt + 0.001]
    p[3, :3] = p[1, :3] + [-0.033, 0.0, bt + 0.001]
    p = _utensil_in(p, 4, 2, tilt_deg=10.0, low_end=(0.0, 0.0, ct + 0.012))
    return _utensil_in(p, 5, 3, tilt_deg=10.0, low_end=(0.0, 0.0, ct + 0.02))


def test_a_full_stack_stands_and_scores_100():
    poses = _full_stack()
    assert _reward(poses) == (100.0, True)
    qpos = _c_rollout(poses, [C.HOME_ACTION] * 50)  # 1 s
    final = A.object_poses(qpos[-1])
    assert _reward(final) == (100.0, True)
    moved = np.linalg.norm(final[:, :3] - poses[:, :3], axis=-1)
    assert moved[:4].max() < 5e-3, f"containers moved {moved[:4]}"  # utensils settle onto rims


@pytest.mark.slow
def test_expert_stacks_the_kitchen_with_a_label_per_sub_step():
    """On a layout every arm can serve (each target within reach of the arm on its object's side),
    the scripted expert does the five placements in order, one labelled sub-step each."""
    poses = _far_layout()
    poses[:4, :2] = [(-0.24, 0.08), (-0.02, 0.05), (-0.2, -0.13), (0.2, -0.08)]
    poses[4:, :2] = [(0.28, 0.15), (0.32, -0.16)]
    steps = plan_substeps(poses)
    assert [(s.obj, s.target, s.arm) for s in steps] == [
        (0, 1, "left"),
        (2, 0, "left"),
        (3, 0, "right"),
        (4, 2, "right"),
        (5, 3, "right"),
    ]
    ep = run_episode(poses, steps=steps)
    assert ep["texts"] == [
        "put the red bowl in the blue bowl",
        "put the green cup in the red bowl",
        "put the yellow cup in the red bowl",
        "put the spoon in the green cup",
        "put the fork in the yellow cup",
    ]
    assert ep["action"].shape == (len(ep["instruction"]), 14) and len(ep["qpos"]) == len(
        ep["reward"]
    )
    A.check_action(ep["action"])  # the expert's actions are valid
    np.testing.assert_array_equal(np.unique(ep["instruction"]), np.arange(5))
    assert np.all(np.diff(ep["instruction"]) >= 0), "sub-steps follow each other"
    assert np.nanmax(ep["ik_error"]) < 5e-3
    # Each sub-step adds its placement: 20 points after each.
    ends = np.flatnonzero(np.diff(np.r_[ep["instruction"], -1])) + 1
    np.testing.assert_array_equal(ep["reward"][ends], [20.0, 40.0, 60.0, 80.0, 100.0])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5, 7])
def test_expert_stacks_seeded_layouts(seed):
    """Whole episodes from sample_reachable_layout's seeds that the expert stacks
    (results/aloha_expert.json holds the rate over 100 seeds); a regression in grasping, carrying
    or placing shows here."""
    poses, _ = sample_reachable_layout(jax.random.key(seed))
    ep = run_episode(poses)
    assert ep["reward"][-1] == 100.0
    assert len(ep["texts"]) == 5 and np.all(ep["tries"] >= 1)


def test_cup_slots_lie_on_the_bowl_floor_diagonal_toward_the_arm():
    from envs.aloha.expert import CUP_SLOT, slot_offset

    for yaw in np.linspace(-np.pi, np.pi, 7):
        bowl = np.array([0, 0, 0, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        for hint in ((1.0, 0.0), (-1.0, 0.0)):
            off = slot_offset(hint, bowl)
            assert np.linalg.norm(off) == pytest.approx(CUP_SLOT)
            assert off @ np.asarray(hint) > 0, "on the side the hint points to"
            local = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]]) @ off
            np.testing.assert_allclose(np.abs(local), CUP_SLOT / np.sqrt(2), atol=1e-9)


def test_utensil_goes_in_head_down_with_the_gripper_pointing_away_from_the_arm():
    from envs.aloha.expert import SubStep, place_tcp, quat_to_mat

    cup = np.array([0.02, 0.05, 0.024, 1, 0, 0, 0])
    spoon = _far_layout()[4]
    for arm in C.ARMS:
        tcp, rot = grasp_pose(4, spoon, arm)
        goal, goal_rot = place_tcp(SubStep(4, 2, arm), tcp, rot, spoon, cup)
        away = cup[:2] - np.asarray(C.ARM_BASE_POS[arm][:2])
        assert goal_rot[2, 0] == pytest.approx(0.0, abs=1e-9), "gripper level"
        assert goal_rot[:2, 0] @ away > 0.99 * np.linalg.norm(away), "pointing away from the arm"
        # The handle (object x) down, in the gripper frame as grasped: straight down but for the
        # spoon's pitch on the table (its head is thicker than its handle, 2.5 degrees).
        handle = goal_rot @ (rot.T @ quat_to_mat(spoon[3:])[:, 0])
        assert handle[2] == pytest.approx(-np.cos(A.utensil_rest(4)[1]), abs=1e-6)


def test_utensils_are_grasped_at_the_centre_of_mass_with_the_pads_clear_of_the_table():
    from envs.aloha.expert import PAD_TABLE_CLEARANCE, quat_to_mat

    for obj in C.UTENSILS:
        pose = _far_layout()[obj].copy()
        yaw = 0.7
        pose[3:] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        tcp, rot = grasp_pose(obj, pose, "left")
        axis = quat_to_mat(pose[3:])[:, 0]
        np.testing.assert_allclose(tcp[:2], pose[:2] + C.UTENSIL_COM_X * axis[:2], atol=1e-9)
        assert tcp[2] - C.PAD_HALF[0] == pytest.approx(PAD_TABLE_CLEARANCE), "pads' tips"
        assert abs(rot[:, 1] @ axis) < 1e-9, "closing across the handle"
        assert tcp[2] - C.PAD_HALF[0] < pose[2], "the pads' tips below the handle's centre line"


def test_a_cup_tilted_in_the_hand_is_placed_upright():
    from envs.aloha.expert import DROP, SubStep, mat_to_quat, place_tcp, quat_to_mat, slot_offset

    bowl = np.array([0.0, 0.05, 0.012, 1, 0, 0, 0])
    cup = _far_layout()[2].copy()
    cup[:3] = (-0.15, 0.0, 0.15)
    tcp, rot = grasp_pose(2, cup, "left")
    # The cup turns 15 degrees in the hand about the pinch axis (the gripper's y).
    turn = np.array([[np.cos(0.26), 0, np.sin(0.26)], [0, 1, 0], [-np.sin(0.26), 0, np.cos(0.26)]])
    cup_rot = rot @ turn @ rot.T @ quat_to_mat(cup[3:])
    tilted = np.concatenate([cup[:3], mat_to_quat(cup_rot)])
    assert cup_rot[2, 2] < np.cos(np.deg2rad(14))
    goal, goal_rot = place_tcp(SubStep(2, 0, "left", slot=(-1.0, 0.0)), tcp, rot, tilted, bowl)
    placed = goal_rot @ rot.T @ cup_rot  # the cup's rotation once the gripper is at the goal
    assert placed[2, 2] == pytest.approx(1.0, abs=1e-9), "upright"
    bottom = goal + goal_rot @ (rot.T @ (cup[:3] - tcp))
    expected = bowl[:3] + [*slot_offset((-1.0, 0.0), bowl), C.BOWL["base_thickness"] + DROP]
    np.testing.assert_allclose(bottom, expected, atol=1e-9)


# ---------------------------------------------------------------- MJX (one compile)

_STEPS = 15  # 0.3 s


def _free_motion_actions():
    """A fixed target (both arms swing, left gripper open, right closes), with a NaN action at step
    3 (holds the targets) and an out-of-range one at step 5 (clips to the same targets)."""
    target = C.HOME_ACTION.copy()
    target[:6] = [0.3, -0.6, 0.9, 0.5, -0.2, -0.4]
    target[7:13] = [-0.3, -0.5, 0.8, -0.5, 0.0, 0.3]
    target[[6, 13]] = [1.0, 0.0]
    actions = np.tile(target, (_STEPS, 1))
    actions[3, 2] = np.nan
    actions[5, [6, 13]] = [1.5, -0.5]
    return actions.astype(np.float32)


@pytest.fixture(scope="module")
def mjx_rollout():
    env = A.AlohaEnv()
    layouts = np.stack([_far_layout(), np.asarray(A.sample_layout(jax.random.key(3)))])

    def run(poses, actions):
        state = env.init_state(poses, jax.random.key(0))

        def body(s, a):
            s = env.step(s, a)
            return s, (s.pipeline_state.qpos, s.obs["image"], s.reward, s.metrics)

        return state.obs, jax.lax.scan(body, state, actions)[1]

    actions = np.stack([_free_motion_actions()] * 2)
    obs0, (qpos, images, reward, metrics) = jax.jit(jax.vmap(run))(layouts, actions)
    return dict(
        layouts=layouts,
        actions=actions,
        obs0=jax.tree.map(np.asarray, obs0),
        qpos=np.asarray(qpos),
        images=np.asarray(images),
        reward=np.asarray(reward),
        invalid=np.asarray(metrics["invalid_action"]),
    )


@pytest.mark.slow
def test_mjx_and_c_engine_agree_on_free_motion(mjx_rollout):
    """Stated tolerance: arm joints within 1e-3 rad and objects within 1 mm over 0.3 s of a fixed
    target (the arms swing by up to half a radian, the pads touch nothing, objects rest)."""
    r = mjx_rollout
    for w in range(2):
        c_qpos = _c_rollout(r["layouts"][w], r["actions"][w])
        m_qpos = r["qpos"][w]
        assert np.abs(c_qpos[-1, A.ARM_QPOS] - C.HOME_ACTION[np.r_[0:6, 7:13]]).max() > 0.3
        np.testing.assert_allclose(m_qpos[:, :16], c_qpos[:, :16], atol=1e-3)
        np.testing.assert_allclose(
            A.object_poses(m_qpos)[..., :3], A.object_poses(c_qpos)[..., :3], atol=1e-3
        )


@pytest.mark.slow
def test_invalid_actions_inside_jit_are_held_or_clipped_and_counted(mjx_rollout):
    r = mjx_rollout
    expected = np.zeros(_STEPS)
    expected[[3, 5]] = 1.0
    np.testing.assert_array_equal(r["invalid"], np.stack([expected] * 2))
    assert np.all(np.isfinite(r["qpos"]))


@pytest.mark.slow
def test_views_have_the_documented_shapes_and_show_the_scene(mjx_rollout):
    r = mjx_rollout
    h, w = C.IMAGE_SHAPE
    assert r["obs0"]["image"].shape == (2, 4, h, w, 3) and r["obs0"]["image"].dtype == np.uint8
    assert r["images"].shape == (2, _STEPS, 4, h, w, 3)
    assert r["obs0"]["joints"].shape == (2, 14) and r["obs0"]["object_poses"].shape == (2, 6, 7)
    # The red bowl is drawn in its colour where the top camera sees it.
    qpos0 = np.asarray(A.qpos_from(C.HOME_ACTION, r["layouts"][0]))
    top = r["obs0"]["image"][0, C.CAMERAS.index("top")].astype(int)
    for obj in (0, 1):
        centre = r["layouts"][0][obj, :3] + [0, 0, 0.01]
        row, col = np.round(project(mj_model(), qpos0, "top", centre, h, w) - 0.5).astype(int)
        window = top[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2].reshape(-1, 3)
        hue = np.asarray(C.RGB[C.OBJECTS[obj]]) / max(C.RGB[C.OBJECTS[obj]])
        cos = (window @ hue) / (np.linalg.norm(window, axis=-1) * np.linalg.norm(hue) + 1e-9)
        assert cos.max() > 0.97, f"{C.OBJECTS[obj]} not drawn at its place in the top view"
    # The top, front and wrist views differ, and the wrist views follow their grippers.
    views = r["obs0"]["image"][0].astype(int)
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3)):
        assert np.abs(views[i] - views[j]).mean() > 5, (C.CAMERAS[i], C.CAMERAS[j])
    last = r["images"][0, -1].astype(int)
    for cam in ("left_wrist", "right_wrist"):
        k = C.CAMERAS.index(cam)
        assert np.abs(last[k] - views[k]).mean() > 5, f"{cam} did not move with its arm"


def test_camera_rays_span_the_field_of_view():
    rays = camera_rays(24, 40, 60.0)
    assert rays.shape == (24, 40, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    # The ray through the top row's centres climbs (1 - 1/24) tan(30 deg) per unit forward.
    assert rays[0, 20, 1] / -rays[0, 20, 2] == pytest.approx((1 - 1 / 24) * np.tan(np.pi / 6))
    assert rays[0, 0, 0] < 0 < rays[0, -1, 0] and rays[0, 0, 1] > 0 > rays[-1, 0, 1]


_GL_SCRIPT = textwrap.dedent(
    """
    import numpy as np
    from envs.aloha import env as A
    from envs.aloha import constants as C
    from envs.aloha.render import GLRenderer
    poses = np.zeros((6, 7), np.float32); poses[:, 3] = 1
    poses[:, 0] = np.linspace(-0.3, 0.3, 6)
    renderer = GLRenderer()
    img = renderer(np.asarray(A.qpos_from(C.HOME_ACTION, poses)))
    renderer.close()
    print("GL_OK", img.shape, img.dtype, int(img.std() > 5))
    """
)


def test_mujoco_gl_renderer_views_when_egl_works():
    """MuJoCo's OpenGL renderer draws the same four cameras (host reference; skipped where no EGL
    context can be made)."""
    root = os.path.dirname(os.path.dirname(__file__))
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _GL_SCRIPT],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    if "GL_OK" not in out.stdout:
        pytest.skip(f"no EGL context here: {out.stderr.strip().splitlines()[-1:]}")
    h, w = C.IMAGE_SHAPE
    assert f"GL_OK (4, {h}, {w}, 3) uint8 1" in out.stdout


# ---------------------------------------------------------------- score


def _apart():
    return _upright(
        [
            (-0.25, 0.1),
            (0.25, 0.1),
            (-0.1, -0.1),
            (0.1, -0.1),
            (-0.3, -0.15),
            (0.3, -0.15),
        ]
    )


def _tilted(deg, axis=(1.0, 0.0, 0.0)):
    a = np.deg2rad(deg) / 2
    return np.concatenate([[np.cos(a)], np.sin(a) * np.asarray(axis)]).astype(np.float32)


def _reward(poses):
    reward, success = jax.jit(T.score)(jnp.asarray(poses))
    return float(reward), bool(success)


def _stack_bowls(p, top=1, bottom=0, offset=(0.0, 0.0, 0.01)):
    p[top, :3] = p[bottom, :3] + np.asarray(offset, np.float32)
    return p


def _utensil_in(p, u, cup, tilt_deg=0.0, low_end=(0.0, 0.0, 0.005)):
    """Utensil head down in the cup, its head centre at cup + low_end, leaning by tilt_deg."""
    k = C.UTENSILS.index(u)
    head = T.UTENSIL_ENDS[k, 1, 0]
    a = np.deg2rad(90.0 - tilt_deg)  # pitch about y: body x toward -z
    axis_world = np.array([np.cos(a), 0.0, -np.sin(a)])  # direction of the head from the centre
    p[u, :3] = p[cup, :3] + np.asarray(low_end) - axis_world * head
    p[u, 3:] = [np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]
    return p


def test_score_counts_each_placement():
    assert _reward(_apart()) == (0.0, False)
    p = _stack_bowls(_apart())
    assert _reward(p) == (20.0, False)
    p[2, :3] = p[1, :3] + [0.03, 0.0, 0.01]  # both cups on the top bowl's floor
    p[3, :3] = p[1, :3] + [-0.03, 0.0, 0.01]
    assert _reward(p) == (60.0, False)
    p = _utensil_in(p, 4, 2)
    assert _reward(p) == (80.0, False)
    p = _utensil_in(p, 5, 2, tilt_deg=30.0, low_end=(-0.01, 0.0, 0.01))  # both in one cup
    assert _reward(p) == (100.0, True)


def test_score_order_and_targets():
    # Cups count only in the top bowl of a stack: in a lone bowl, or beside the stack, they do not.
    p = _apart()
    p[2, :3] = p[0, :3] + [0.0, 0.0, 0.01]
    assert _reward(p) == (0.0, False)
    p = _stack_bowls(_apart(), top=0, bottom=1)  # either bowl may be on top
    p[2, :3] = p[0, :3] + [0.0, 0.0, 0.01]
    assert _reward(p) == (40.0, False)
    p[3, :3] = p[0, :3] + [T.CUP_IN_BOWL_RADIUS + 1e-3, 0.0, 0.01]
    assert _reward(p) == (40.0, False)
    # A utensil counts in either cup, stacked or not; lying on the table it does not.
    p = _utensil_in(_apart(), 4, 3)
    assert _reward(p) == (20.0, False)
    q = _apart()
    q[4, :3] = q[3, :3] + [0.0, 0.0, 0.0]
    assert _reward(q) == (0.0, False)


def test_score_boundaries_are_inclusive():
    eps = 1e-4
    r = T.BOWL_IN_BOWL_RADIUS
    assert _reward(_stack_bowls(_apart(), offset=(r - eps, 0, 0.01)))[0] == 20.0
    assert _reward(_stack_bowls(_apart(), offset=(r + eps, 0, 0.01)))[0] == 0.0
    # dz == 0 counts (bowls count either way round, so the lower bound is tried on a cup).
    for dz, reward in ((0.0, 40.0), (-eps, 20.0)):
        p = _stack_bowls(_apart())
        p[2, :3] = p[1, :3] + [0.0, 0.0, dz]
        assert _reward(p)[0] == reward, dz
    h = T.BOWL_IN_BOWL_HEIGHT
    assert _reward(_stack_bowls(_apart(), offset=(0, 0, h - eps)))[0] == 20.0
    assert _reward(_stack_bowls(_apart(), offset=(0, 0, h + eps)))[0] == 0.0
    max_tilt = np.rad2deg(T.MAX_TILT)
    for deg, reward in ((max_tilt - 0.5, 20.0), (max_tilt + 0.5, 0.0)):
        p = _stack_bowls(_apart())
        p[1, 3:] = _tilted(deg)
        assert _reward(p)[0] == reward, deg
    # Utensil: the lower end within the cup's inner radius, between its bottom and rim.
    rc = T.CUP_INNER_RADIUS
    assert _reward(_utensil_in(_apart(), 4, 2, low_end=(rc - eps, 0, 0.005)))[0] == 20.0
    assert _reward(_utensil_in(_apart(), 4, 2, low_end=(rc + eps, 0, 0.005)))[0] == 0.0
    assert _reward(_utensil_in(_apart(), 4, 2, low_end=(0, 0, T.CUP_DEPTH - eps)))[0] == 20.0
    assert _reward(_utensil_in(_apart(), 4, 2, low_end=(0, 0, T.CUP_DEPTH + eps)))[0] == 0.0
    p = _utensil_in(_apart(), 4, 2)
    p[2, 3:] = _tilted(max_tilt + 0.5)  # a tipped cup holds nothing
    assert _reward(p)[0] == 0.0


def test_score_batches_jits_and_checks_shapes():
    batch = np.stack([_apart(), _stack_bowls(_apart()), _utensil_in(_apart(), 5, 3)])
    reward, success = jax.jit(T.score)(jnp.asarray(batch.reshape(3, 1, 6, 7)))
    assert reward.shape == (3, 1) and success.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(reward)[:, 0], [0.0, 20.0, 20.0])
    with pytest.raises(ValueError, match=r"object poses \[\.\.\., 6, 7\]"):
        T.score(jnp.zeros((6, 3)))
    assert T.instruction_text(2, 1) == "put the green cup in the blue bowl"


# ---------------------------------------------------------------- bad actions


def test_bad_actions_give_one_clear_error_each():
    good = C.HOME_ACTION.copy()
    A.check_action(good)
    A.check_action(np.stack([good, good]))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 14\].*got \(13,\)"):
        A.check_action(good[:13])
    nan = good.copy()
    nan[4] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        A.check_action(nan)
    high = good.copy()
    high[8] = 1.3  # right shoulder, limit 1.25664
    with pytest.raises(ValueError, match=r"out of range at index \(8,\).*right shoulder"):
        A.check_action(high)
    grip = good.copy()
    grip[6] = -0.1
    with pytest.raises(ValueError, match="left gripper"):
        A.check_action(grip)
    env = A.AlohaEnv.__new__(A.AlohaEnv)  # the action is checked before the state is read
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(None, jnp.asarray(nan))
    with pytest.raises(ValueError, match="one action"):
        env.step(None, jnp.stack([jnp.asarray(good)] * 2))


def test_action_controls_round_trip():
    a = C.HOME_ACTION.copy()
    a[[6, 13]] = [0.25, 0.75]
    ctrl = A.ctrl_from_action(a)
    assert ctrl.shape == (16,)
    np.testing.assert_allclose(ctrl[[6, 7]], A.finger_from_gripper(0.25))
    qpos = np.asarray(A.qpos_from(a, _apart()))
    np.testing.assert_allclose(A.joints_from_qpos(qpos), a, atol=1e-6)
    held = A.next_target(a, np.full(14, np.nan, np.float32))
    np.testing.assert_array_equal(held, a)
    clipped = A.next_target(a, np.full(14, 9.0, np.float32))
    np.testing.assert_allclose(clipped, C.ACTION_HIGH)


@pytest.mark.slow
def test_an_expert_run_becomes_a_dataset_episode_that_round_trips(tmp_path):
    """aloha_episodes.episode_from_run: one step per RECORD_EVERY ticks, the four views of the
    world at its first tick, the target commanded at its last, steps-to-go per sub-step and
    episode; the episode writes and reads back in both dataset layouts."""
    from envs.aloha import episodes as G
    from vlp_jax import data

    poses = np.asarray(A.sample_layout(jax.random.PRNGKey(3)))
    ticks = 2 * G.RECORD_EVERY + 2  # 12 ticks -> steps at ticks 0, 5, 10
    qpos0 = np.asarray(A.qpos_from(C.HOME_ACTION, poses))
    qpos = np.repeat(qpos0[None], ticks + 1, axis=0)
    action = np.repeat(C.HOME_ACTION[None], ticks, axis=0).copy()
    action[:, 0] = np.linspace(0.0, 0.5, ticks)  # a distinct target at every tick
    run = {
        "qpos": qpos,
        "action": action,
        "instruction": np.r_[[0] * 7, [1] * 5],
        "texts": ["put the blue bowl in the red bowl", "put the green cup in the blue bowl"],
    }
    ep = G.episode_from_run(run, T.GOAL_TEMPLATES[0], 7, (8, 12), 1)
    assert ep["image"].shape == (3, 4, 8, 12, 3) and ep["image"].dtype == np.uint8
    np.testing.assert_allclose(ep["action"][:, 0], action[[4, 9, 11], 0])
    assert ep["instruction"] == [run["texts"][0], run["texts"][0], run["texts"][1]]
    assert list(ep["steps_to_go_segment"]) == [1, 0, 0]
    assert list(ep["steps_to_go_episode"]) == [2, 1, 0]
    assert ep["joints"].shape == (3, 14) and ep["object_poses"].shape == (3, 6, 7)
    for write in (data.write_dataset, data.write_flat):
        path = str(tmp_path / write.__name__)
        write(path, {"train": [ep], "validation": [ep]}, image_shape=(8, 12), domain=G.DOMAIN)
        ds = data.load_flat(path, progress=False)
        assert ds.domain == G.DOMAIN and ds.image.shape == (3, 4, 8, 12, 3)
        np.testing.assert_array_equal(ds.image, ep["image"])
        np.testing.assert_array_equal(ds.state["object_poses"], ep["object_poses"])
        # The targets in force, derived: the joints at the first step, then the last action.
        np.testing.assert_array_equal(ds.state["joint_targets"][0], ep["joints"][0])
        np.testing.assert_array_equal(ds.state["joint_targets"][1:], ep["action"][:-1])
