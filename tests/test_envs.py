"""The tabletop world: physics, renderer, tasks, expert, data generation, bad inputs."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import constants as C
from envs.tabletop import expert as E
from envs.tabletop import tasks as T
from envs.tabletop.env import (
    BatchEnv,
    CEngine,
    TabletopEnv,
    clip_setpoint,
    poses_from_qpos,
    sample_layout,
)
from envs.tabletop.episodes import rollout_expert, success_summary
from envs.tabletop.render import render, world_to_pixel

R = C.BLOCK_RADIUS


def _row_layout():
    """Blocks in a row across the far half of the board, pusher near the robot."""
    poses = np.zeros((C.NUM_BLOCKS, 3), np.float32)
    poses[:, 0] = 0.45
    poses[:, 1] = np.linspace(-0.25, 0.25, C.NUM_BLOCKS)
    return poses, np.array([0.2, poses[3, 1]], np.float32)


def _run_c(poses, pusher, actions):
    engine = CEngine(num_threads=1)
    qpos = np.concatenate([pusher, poses.reshape(-1)])[None].astype(np.float32)
    qvel = np.zeros_like(qpos)
    setpoint = pusher[None].astype(np.float32)
    out = []
    for a in actions:
        setpoint = np.asarray(clip_setpoint(setpoint, np.asarray(a, np.float32)[None]), np.float32)
        qpos, qvel = engine.step(qpos, qvel, setpoint)
        out.append(qpos[0].copy())
    return np.stack(out)


# ---------------------------------------------------------------- physics


def test_pushing_moves_the_block_in_front_and_only_it():
    poses, pusher = _row_layout()
    qpos = _run_c(poses, pusher, [[0.03, 0.0]] * 12)
    final, _ = poses_from_qpos(qpos[-1])
    moved = np.linalg.norm(final[:, :2] - poses[:, :2], axis=-1)
    assert final[3, 0] > poses[3, 0] + 0.05, "the pushed block moved forward"
    assert moved[np.arange(8) != 3].max() < 0.02, "its neighbours stayed put"


def test_blocks_do_not_tunnel_or_leave_the_board():
    """At the maximum pusher speed (1 m/s) soft contacts let a block dent a wall transiently (up to
    2.5 cm here); it never passes through, and settles back against the wall within 1 mm."""
    poses, pusher = _row_layout()
    # Full-speed pushes into the far wall, then sideways sweeps through the row.
    actions = [[0.1, 0.0]] * 10 + [[0.0, 0.1]] * 8 + [[0.0, -0.1]] * 8 + [[-0.05, 0.1]] * 6
    traj = _run_c(poses, pusher, actions)
    blocks, _ = poses_from_qpos(traj)  # [T, 8, 3]
    xy = blocks[..., :2]
    dent = 0.025
    assert xy[..., 0].max() <= C.X_MAX - R + dent and xy[..., 0].min() >= C.X_MIN + R - dent
    assert xy[..., 1].max() <= C.Y_MAX - R + dent and xy[..., 1].min() >= C.Y_MIN + R - dent
    assert xy[-1, :, 0].max() <= C.X_MAX - R + 1e-3, "settled against the wall"
    # The pusher's reach ends IMAGE_MARGIN past the wall, where it just touches a block lying
    # against it; soft contact leaves the pushed block within about a centimetre of the wall.
    assert xy[-1, :, 0].max() > C.X_MAX - R - 0.015, "the block was pushed all the way"
    d = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1) + np.eye(8) * 1.0
    assert d.min() > 2 * R - 0.01, f"blocks interpenetrated: min centre distance {d.min():.4f}"
    order = np.argsort(xy[:, :, 1], axis=1)
    assert np.all(order == order[0]), "no block passed through another"


@pytest.mark.slow
def test_random_actions_keep_every_block_on_board():
    env = BatchEnv("group_by_color", num_envs=6, backend="cpu")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs, reward, _ = env.step(rng.uniform(-0.1, 0.1, (6, 2)))
    xy = obs["block_poses"][..., :2]
    assert np.all((xy[..., 0] > C.X_MIN) & (xy[..., 0] < C.X_MAX))
    assert np.all((xy[..., 1] > C.Y_MIN) & (xy[..., 1] < C.Y_MAX))
    assert reward.shape == (6,) and np.all((reward >= 0) & (reward <= 100))


def test_actions_are_clipped_to_range_and_reach():
    s = clip_setpoint(np.array([0.3, 0.0], np.float32), np.array([0.5, -0.5], np.float32))
    np.testing.assert_allclose(s, [0.4, -0.1], atol=1e-6)
    s = clip_setpoint(np.array([0.63, 0.34], np.float32), np.array([0.1, 0.1], np.float32))
    np.testing.assert_allclose(s, [C.PUSHER_X_RANGE[1], C.PUSHER_Y_RANGE[1]], atol=1e-6)


def test_the_pusher_never_leaves_the_picture():
    """Driven at full speed toward each corner and edge for 20 steps (through whatever blocks are
    in the way), the pusher's centre stays inside the drawn image, and its white disc is drawn."""
    directions = np.array(
        [[1, 1], [1, -1], [-1, 1], [-1, -1], [1, 0], [-1, 0], [0, 1], [0, -1]], np.float32
    )
    env = BatchEnv("group_by_color", num_envs=len(directions), backend="cpu")
    env.reset(seed=3)
    for _ in range(20):
        obs, _, _ = env.step(directions * C.ACTION_LIMIT)
    pusher = obs["effector_translation"]  # [8, 2]
    h, w = env.image_shape
    rc = world_to_pixel(pusher, h, w)  # [8, 2] (row, col) as floats
    assert np.all((rc >= -1e-3) & (rc <= np.array([h, w]) + 1e-3)), rc  # float rounding
    # The pixel under its centre is the pusher's: brighter by far than the same board drawn with
    # the pusher on the far side (a quarter of its disc covers a corner pixel 63%).
    row, col = np.minimum(rc.astype(int), [h - 1, w - 1]).T
    away = C.BOARD_CENTER + (C.BOARD_CENTER - pusher) * 0.5  # [8, 2], across the board
    without = np.asarray(jax.vmap(lambda p, q: render(p, q, h, w))(obs["block_poses"], away))
    n = np.arange(len(directions))
    brightness = lambda im: im[n, row, col].astype(int).mean(-1)  # noqa: E731
    gain = brightness(obs["image"]) - brightness(without)
    assert np.all(gain >= 60), gain
    # It reaches the rim: a block lying against a wall can still be pushed off it.
    assert np.isclose(np.abs(pusher[0] - [C.X_MAX, C.Y_MAX]).max(), C.IMAGE_MARGIN, atol=2e-3)


def test_layouts_keep_minimum_separation():
    poses, pusher = jax.vmap(sample_layout)(jax.random.split(jax.random.PRNGKey(0), 500))
    pts = np.concatenate([np.asarray(poses)[..., :2], np.asarray(pusher)[:, None]], axis=1)
    d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1) + np.eye(9) * 1.0
    assert d.min() >= C.MIN_SEPARATION - 1e-6
    assert np.all((pts[..., 0] > C.X_MIN + R) & (pts[..., 0] < C.X_MAX - R))
    assert len(np.unique(np.round(pts[:, 0, 0], 4))) > 50, "layouts are diverse"


def test_same_seed_same_episode():
    a = rollout_expert("make_line", 2, 30, seed=5, backend="cpu")
    b = rollout_expert("make_line", 2, 30, seed=5, backend="cpu")
    c = rollout_expert("make_line", 2, 30, seed=6, backend="cpu")
    for key in ("image", "block_poses", "action", "primitive"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["block_poses"], c["block_poses"])


# ---------------------------------------------------------------- MJX route

_MJX_SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, jax.numpy as jnp, numpy as np
    from envs.tabletop.env import TabletopEnv
    env = TabletopEnv("group_by_color")
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    for _ in range(4):
        state = step(state, jnp.full((4, 2), 0.02))
    q = np.asarray(state.pipeline_state.qpos)
    assert np.all(np.isfinite(q)) and state.obs["image"].shape == (4, 24, 40, 3)
    print("MJX_OK", int(state.info["step"][0]))
    """
)


@pytest.mark.slow
def test_mjx_batched_rollout_does_not_hang():
    """MJX once froze on CPU inside LAPACK (dense Cholesky); Euler + CG + sparse avoids it. A
    regression would hang, so the rollout runs in a subprocess under a timeout."""
    root = os.path.dirname(os.path.dirname(__file__))
    out = subprocess.run(
        [sys.executable, "-c", _MJX_SCRIPT], cwd=root, capture_output=True, text=True, timeout=420
    )
    assert "MJX_OK 4" in out.stdout, out.stderr[-2000:]


@pytest.mark.slow
def test_mjx_and_c_engine_agree_on_the_same_actions():
    """Stated tolerance: positions within 5 mm over 16 control steps of free motion and a clean push
    (the pusher drives one block 5 cm forward, then leaves it). Contact-rich sequences (a block
    dragged along a wall, squeezed between pusher and neighbours) diverge by centimetres within a
    few steps, since the two engines resolve contacts with different solvers; `make bench` reports
    that drift on expert episodes."""
    poses, pusher = _row_layout()
    actions = np.array([[0.03, 0.0]] * 9 + [[-0.03, 0.02]] * 7, np.float32)
    c_qpos = _run_c(poses, pusher, actions)
    env = TabletopEnv("group_by_color")
    from mujoco import mjx

    from envs.physics import physics_step
    from envs.tabletop.env import qpos_from

    def run(p, e, actions):
        d = mjx.forward(env.sys, mjx.make_data(env.sys).replace(qpos=qpos_from(p, e), ctrl=e))

        def f(carry, a):
            d, s = carry
            s = clip_setpoint(s, a)
            d = physics_step(env.sys, d, s, C.N_SUBSTEPS)
            return (d, s), d.qpos

        return jax.lax.scan(f, (d, e), actions)[1]

    m_qpos = np.asarray(jax.jit(run)(jnp.asarray(poses), jnp.asarray(pusher), jnp.asarray(actions)))
    c_blocks, _ = poses_from_qpos(c_qpos)
    assert c_blocks[-1, 3, 0] - poses[3, 0] > 0.04, "the scenario really pushes a block"
    np.testing.assert_allclose(m_qpos[:, :2], c_qpos[:, :2], atol=5e-3)  # pusher
    m_blocks, _ = poses_from_qpos(m_qpos)
    np.testing.assert_allclose(m_blocks[..., :2], c_blocks[..., :2], atol=5e-3)


def test_the_c_engine_backend_steps_the_env_inside_jit_and_vmap():
    """TabletopEnv(backend="cpu") calls CEngine.step from its jitted step (a host callback): one
    world, or a vmapped batch, moves exactly as when the engine is stepped directly."""
    poses, pusher = _row_layout()
    actions = np.array([[0.03, 0.0]] * 3, np.float32)
    expected = _run_c(poses, pusher, actions)  # [T, 26]
    env = TabletopEnv("make_line", backend="cpu")
    goal = (jnp.int32(T.task_index("make_line")), jnp.int32(0), jnp.int32(0))
    one = env.reset_to(jnp.asarray(poses), jnp.asarray(pusher), *goal, jax.random.PRNGKey(0))
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), one)
    step, batch_step = jax.jit(env.step), jax.jit(jax.vmap(env.step))
    for t, a in enumerate(actions):
        one, batch = step(one, jnp.asarray(a)), batch_step(batch, jnp.asarray(np.stack([a, a])))
        np.testing.assert_array_equal(one.pipeline_state.qpos, expected[t])
        np.testing.assert_array_equal(batch.pipeline_state.qpos, np.stack([expected[t]] * 2))
    assert one.obs["image"].shape == (24, 40, 3) and batch.obs["image"].shape == (2, 24, 40, 3)
    assert int(one.info["step"]) == 3


@pytest.mark.slow
def test_brax_wrappers_apply():
    from brax.envs.wrappers import training

    env = training.wrap(TabletopEnv("make_line"), episode_length=3, action_repeat=1)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    state = jax.jit(env.step)(state, jnp.zeros((2, 2)))
    assert state.obs["image"].shape == (2, 24, 40, 3)
    assert np.asarray(state.info["steps"]).tolist() == [1.0, 1.0]


# ---------------------------------------------------------------- renderer


def test_render_shapes_dtype_and_resolutions():
    poses, pusher = sample_layout(jax.random.PRNGKey(1))
    for h, w in ((24, 40), (48, 80)):
        img = np.asarray(render(poses, pusher, height=h, width=w))
        assert img.shape == (h, w, 3) and img.dtype == np.uint8
    batch = render(jnp.stack([poses] * 3), jnp.stack([pusher] * 3))
    assert batch.shape == (3, 24, 40, 3)
    np.testing.assert_array_equal(np.asarray(batch[0]), np.asarray(render(poses, pusher)))


def test_render_draws_each_block_in_its_colour_where_it_is():
    poses, pusher = _row_layout()
    img = np.asarray(render(poses, pusher, height=48, width=80)).astype(int)
    rc = np.round(world_to_pixel(poses[:, :2], 48, 80) - 0.5).astype(int)
    for i, (colour, _) in enumerate(C.BLOCKS):
        window = img[rc[i, 0] - 1 : rc[i, 0] + 2, rc[i, 1] - 1 : rc[i, 1] + 2].reshape(-1, 3)
        dist = np.abs(window - np.array(C.RGB[colour])).sum(-1)
        assert dist.min() < 60, f"block {C.BLOCK_NAMES[i]} not drawn at its pose"


def test_shapes_are_distinguishable_at_base_resolution():
    """A cube and a moon of the same colour at the same place give different images at 24 x 40."""
    poses, pusher = _row_layout()
    moved = poses.copy()
    moved[[0, 1], :2] = poses[[1, 0], :2]  # swap red cube and red moon
    a = np.asarray(render(poses, pusher)).astype(int)
    b = np.asarray(render(moved, pusher)).astype(int)
    assert np.abs(a - b).sum() > 300


def test_render_rejects_bad_shapes():
    with pytest.raises(ValueError, match="block_poses"):
        render(jnp.zeros((7, 3)), jnp.zeros(2))


# ---------------------------------------------------------------- tasks


def _poses(xy):
    p = np.zeros((C.NUM_BLOCKS, 3), np.float32)
    p[:, :2] = xy
    return jnp.asarray(p)


def test_move_to_area_reward_and_inclusive_boundaries():
    tid, area = T.task_index("move_to_area"), T.AREAS.index("top left corner")
    corner = T.AREA_CORNERS[area]
    inside = np.tile(corner - [0.1, 0.1], (8, 1))
    r, s = T.score(tid, area, _poses(inside))
    assert float(r) == 100.0 and bool(s)
    edge = inside.copy()
    edge[0] = corner - [0.2, 0.27]  # exactly on the boundary: inside
    edge[1] = corner - [0.2 + 1e-3, 0.1]  # just past it in x: outside
    edge[2] = corner - [0.1, 0.27 + 1e-3]  # just past it in y: outside
    r, s = T.score(tid, area, _poses(edge))
    assert float(r) == pytest.approx(100 * 6 / 8) and not bool(s)
    r, _ = T.score(tid, T.AREAS.index("bottom right corner"), _poses(inside))
    assert float(r) == 0.0


def test_group_by_color_reward_and_boundary():
    tid = T.task_index("group_by_color")
    xy = np.zeros((8, 2), np.float32)
    xy[:, 0] = 0.3
    xy[0::2, 1] = np.array([-0.25, -0.05, 0.15, 0.25])  # first block of each colour
    xy[1::2, 1] = xy[0::2, 1] + np.array([0.1, 0.1001, 0.05, 0.3])  # partners
    r, s = T.score(tid, 0, _poses(xy))
    assert float(r) == pytest.approx(50.0) and not bool(s)  # colours 0 (== 0.1) and 2 together
    xy[1::2, 1] = xy[0::2, 1] + 0.05
    r, s = T.score(tid, 0, _poses(xy))
    assert float(r) == 100.0 and bool(s)


def test_make_line_reward_and_boundary():
    tid = T.task_index("make_line")
    xy = np.stack([np.full(8, T.LINE_X), np.linspace(-0.25, 0.25, 8)], -1)
    xy[0, 0] = T.LINE_X + 0.0499  # at the boundary (float32): on the line
    xy[1, 0] = T.LINE_X - 0.0505  # just off
    r, s = T.score(tid, 0, _poses(xy))
    assert float(r) == pytest.approx(100 * 7 / 8) and not bool(s)


def test_score_batches_and_jits():
    poses, _ = jax.vmap(sample_layout)(jax.random.split(jax.random.PRNGKey(2), 5))
    r, s = jax.jit(T.score)(jnp.full(5, 1), jnp.zeros(5, jnp.int32), poses)
    assert r.shape == (5,) and s.dtype == jnp.bool_


def test_templates_round_trip_and_bad_names():
    pid = T.primitive_id("next_to", "red moon", "blue cube")
    assert T.instruction_text(pid) == "push the red moon next to the blue cube"
    assert (
        T.instruction_text(T.primitive_id("to_area", 6, 1))
        == "push the yellow cube to the top right corner"
    )
    assert len(set(T.all_instruction_texts())) == len(T.all_instruction_texts())
    with pytest.raises(ValueError, match="unknown colour 'purple'"):
        T.block_index("purple cube")
    with pytest.raises(ValueError, match="unknown shape"):
        T.primitive_id("to_line", "red star")
    with pytest.raises(ValueError, match="unknown task"):
        T.task_index("stack_blocks")
    with pytest.raises(ValueError, match="unknown task"):
        BatchEnv("stack_blocks", 1)


def test_bad_goals_ids_and_world_settings_give_clear_errors():
    with pytest.raises(ValueError, match="unknown task 'stack'"):
        T.Goal("stack", 0, 0)
    with pytest.raises(ValueError, match="move_to_area takes argument 0..3, got 4"):
        T.Goal("move_to_area", 4, 0)
    with pytest.raises(ValueError, match="paraphrases 0..1, got 2"):
        T.Goal("make_line", 0, 2)
    poses = jnp.zeros((8, 3))
    with pytest.raises(ValueError, match=r"task_id must be ints in \[0, 3\), got 3"):
        T.score(3, 0, poses)
    with pytest.raises(ValueError, match="argument must be ints"):
        T.score(jnp.zeros(2, jnp.int32), jnp.array([0, 9]), jnp.zeros((2, 8, 3)))
    with pytest.raises(ValueError, match="no next_to primitive for block 1 and argument 1"):
        T.primitive_id("next_to", 1, 1)  # a block next to itself
    with pytest.raises(ValueError, match="no to_area primitive"):
        T.primitive_id("to_area", 0, 5)  # there are four areas
    with pytest.raises(ValueError, match="no to_line primitive"):
        T.primitive_id("to_line", 9)
    for kwargs, message in (
        (dict(num_envs=2.0), "num_envs must be an int"),
        (dict(num_envs=True), "num_envs must be an int"),
        (dict(num_envs=2, image_shape=(0, 0)), "image_shape must be two ints"),
        (dict(num_envs=2, image_shape=(24, 40, 3)), "image_shape must be two ints"),
        (dict(num_envs=2, supersample=0), "supersample must be an int >= 1"),
    ):
        with pytest.raises(ValueError, match=message):
            BatchEnv("make_line", **kwargs)
    with pytest.raises(RuntimeError, match="before reset"):
        BatchEnv("make_line", 1).step(np.zeros((1, 2)))


# ---------------------------------------------------------------- bad actions


@pytest.mark.slow
def test_bad_actions_give_clear_errors():
    env = BatchEnv("make_line", num_envs=2, backend="cpu")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected actions \[2, 2\]"):
        env.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 2\]"):
        env.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([[0.0, np.nan], [0.0, 0.0]]))
    # The C engine's reset: step checks the action before any physics, and MJX's forward pass
    # run eagerly (op by op) takes minutes on a CPU.
    single = TabletopEnv("make_line", backend="cpu")
    state = single.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="NaN"):
        single.step(state, jnp.array([jnp.nan, 0.0]))
    with pytest.raises(ValueError, match="one action"):
        single.step(state, jnp.zeros((2, 2)))


@pytest.mark.slow
def test_nan_inside_jit_is_zeroed_and_counted():
    env = TabletopEnv("make_line")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))  # eagerly, MJX's forward takes minutes
    after = jax.jit(env.step)(state, jnp.array([jnp.nan, 0.0]))
    assert float(after.metrics["invalid_action"]) == 1.0
    np.testing.assert_allclose(after.info["setpoint"], state.info["setpoint"])


# ---------------------------------------------------------------- expert and data


@pytest.fixture(scope="module")
def expert_batch():
    return {
        task: rollout_expert(task, 8, 600, seed=100 + i, backend="cpu")
        for i, task in enumerate(T.TASKS)
    }


@pytest.mark.slow
def test_expert_solves_a_seeded_batch_of_each_task(expert_batch):
    for task, traj in expert_batch.items():
        summary = success_summary(traj)[task]
        assert summary["success"] >= 0.875, (task, summary)


@pytest.mark.slow
def test_expert_labels_are_valid_instructions(expert_batch):
    valid = set(T.all_instruction_texts())
    for traj in expert_batch.values():
        texts = {T.instruction_text(p) for p in np.unique(traj["primitive"])}
        assert texts <= valid
        assert np.all(np.diff(traj["segment"], axis=1) >= 0), "segments only advance"


def test_expert_state_initialises_per_episode_speed():
    speeds = jax.vmap(E.init_state)(jax.random.split(jax.random.PRNGKey(0), 64)).speed
    assert 0.02 < float(speeds.min()) < float(speeds.max()) <= 0.04


@pytest.mark.slow
def test_generated_dataset_round_trip(tmp_path, expert_batch):
    from envs.generate import episodes_from_rollout
    from vlp_jax.data import load_flat, open_dataset, write_dataset

    traj = expert_batch["group_by_color"]
    episodes = list(episodes_from_rollout(traj, np.arange(8)))[:3]
    path = write_dataset(
        str(tmp_path / "ds"),
        {"train": episodes[:2], "validation": episodes[2:]},
        image_shape=(24, 40),
    )
    back = open_dataset(path, "train")[1]
    np.testing.assert_array_equal(back["image"], episodes[1]["image"])
    np.testing.assert_array_equal(back["action"], episodes[1]["action"])
    assert back["instruction"] == episodes[1]["instruction"]
    assert back["goal"] == episodes[1]["goal"]
    # Steps-to-go counts down to 0 at the episode's end and at each segment's end.
    ep = episodes[0]
    assert (
        ep["steps_to_go_episode"][-1] == 0 and ep["steps_to_go_episode"][0] == len(ep["action"]) - 1
    )
    ends = np.flatnonzero(ep["steps_to_go_segment"] == 0)
    assert ends[-1] == len(ep["action"]) - 1
    assert np.all(np.diff(ep["segment_index"])[ends[:-1]] == 1)
    # A segment is one instruction's run: one text inside it, another text after it.
    segment, text = ep["segment_index"], np.array(ep["instruction"])
    assert all(len(set(text[segment == s])) == 1 for s in np.unique(segment))
    changes = np.diff(segment) == 1
    assert changes.any() and np.all(text[1:][changes] != text[:-1][changes])
    flat = load_flat(path, "validation", progress=False)
    assert flat.num_steps == len(episodes[2]["action"])


@pytest.mark.slow
def test_mjx_rollout_path_matches_the_cpu_route_before_contact():
    """The accelerator's data path (one jitted scan of expert + MJX physics) produces the same
    trajectory layout as the CPU route, and the same poses while the pusher is still travelling."""
    a = rollout_expert("group_by_color", 2, 6, seed=3, backend="mjx")
    b = rollout_expert("group_by_color", 2, 6, seed=3, backend="cpu")
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    np.testing.assert_allclose(a["block_poses"], b["block_poses"], atol=1e-3)
    np.testing.assert_allclose(a["effector_translation"], b["effector_translation"], atol=1e-3)
    np.testing.assert_array_equal(a["image"][:, 0], b["image"][:, 0])
