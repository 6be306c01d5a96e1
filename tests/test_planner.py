"""The jitted planner (plan/search.py) against the plain reference and Algorithm 1's rules, on the
line-world stand-in, whose values are known."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plan import stand_in
from plan.config import PlanConfig, setting, value_clip_in_steps
from plan.reference import plan_reference
from plan.search import place_params, plan, select

# Noisy rollouts and a tight clip so that the filter discards, forces and beams get replaced:
# 4 clips of the stand-in's 3-step clips (frame stride 1) are 12 steps to go.
BUNDLE = stand_in.line_bundle(clip_len=3, noise=0.1)
CONFIG = PlanConfig(
    beams=2, text_branch=2, video_branch=2, horizon=6, replace_every=2, value_clip=4.0
)
GOALS = [stand_in.goal_text(8), stand_in.goal_text(1)]
IMAGES = np.asarray(stand_in.render(np.array([0.2, 0.9])) * 255 + 0.5).astype(
    np.uint8
)  # [2, 24, 40, 3]
KEYS = jax.random.split(jax.random.key(0), 2)


def assert_same_plan(p, q):
    """Every field of two Plans equal; floats to a few ulp (fusion may differ, e.g. by an FMA)."""
    for field in dataclasses.fields(p):
        x, y = getattr(p, field.name), getattr(q, field.name)
        if isinstance(x, list) or x is None:
            assert x == y, field.name
        elif x.dtype == np.float32:
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-5, err_msg=field.name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=field.name)


@pytest.fixture(scope="module")
def jitted():
    return plan(BUNDLE, IMAGES, GOALS, CONFIG, KEYS)


def test_jitted_equals_reference(jitted):
    assert jitted.tree_discarded.any() and jitted.tree_forced.any() and jitted.replaced.any()
    assert_same_plan(jitted, plan_reference(BUNDLE, IMAGES, GOALS, CONFIG, KEYS))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["video_plans", "execution"])
def test_named_settings_plan_as_the_reference(name):
    # The paper's settings, smaller in A, D and H where that keeps the test quick; video_plans
    # keeps a horizon past its replacement step (every 5 steps), so replacement is exercised.
    small = {"video_plans": dict(horizon=6), "execution": {}}[name]
    config = setting(name, text_branch=2, video_branch=2, ddim_steps=1, value_clip=4.0, **small)
    assert config.replace_every == 5 and config.beams == 2
    p = plan(BUNDLE, IMAGES, GOALS, config, KEYS)
    assert p.video.shape[1] == 1 + config.horizon * 3
    if name == "video_plans":
        steps_replaced = p.replaced.any(axis=(0, 2))  # [H]
        assert steps_replaced.tolist() == [False, False, False, False, True, False]
    assert_same_plan(p, plan_reference(BUNDLE, IMAGES, GOALS, config, KEYS))


def test_plan_shapes(jitted):
    n, h, b, a, d, s = 2, CONFIG.horizon, CONFIG.beams, CONFIG.text_branch, CONFIG.video_branch, 3
    assert jitted.video.shape == (n, 1 + h * s, 24, 40, 3) and jitted.video.dtype == np.uint8
    assert jitted.tree_clips.shape == (n, h, b, a, d, s, 24, 40, 3)
    assert jitted.tree_actions.shape == (n, h, b, a)
    assert len(jitted.text) == n and all(len(t) == h for t in jitted.text)
    np.testing.assert_array_equal(jitted.video[:, 0], IMAGES)


def test_select_hand_set_values():
    values = jnp.array([[-10.0, 30.0, -5.0, 100.0], [70.0, 90.0, 61.0, 80.0]])  # [2 beams, 4]
    beam_value = jnp.array([-20.0, 0.0])
    choice, kept, discarded, forced = select(values, beam_value, 50.0)
    # Beam 0: jumps 10, 50, 15, 120 -> only 100 is discarded (50 is not > 50); best survivor 30.
    # Beam 1: jumps 70, 90, 61, 80 -> all discarded; forced to the smallest jump (61).
    np.testing.assert_array_equal(
        discarded, [[False, False, False, True], [True, True, True, True]]
    )
    np.testing.assert_array_equal(choice, [1, 2])
    np.testing.assert_array_equal(forced, [False, True])
    np.testing.assert_array_equal(kept, [[True, True, True, False], [False, False, True, False]])


def test_filter_discards_exactly_large_jumps(jitted):
    p = jitted
    # The value each beam held when step t's candidates were made: after step t-1's replacement.
    held = np.concatenate(
        [np.repeat(p.initial_values[:, None, None], CONFIG.beams, 2), p.beam_values[:, :-1]], 1
    )
    for t in range(1, CONFIG.horizon):
        for n in range(2):
            if p.replaced[n, t - 1].any():
                held[n, t, p.replaced[n, t - 1]] = p.beam_values[n, t - 1].max()
    jump = p.tree_values - held[..., None, None]  # [N, H, B, A, D]
    np.testing.assert_array_equal(p.tree_discarded, jump > value_clip_in_steps(CONFIG, BUNDLE))
    flat_values = p.tree_values.reshape(p.tree_values.shape[:3] + (-1,))
    flat_jump = jump.reshape(flat_values.shape)
    forced = p.tree_discarded.reshape(flat_values.shape).all(-1)
    np.testing.assert_array_equal(p.tree_forced, forced)
    best_kept = np.where(p.tree_discarded.reshape(flat_values.shape), -np.inf, flat_values).argmax(
        -1
    )
    np.testing.assert_array_equal(p.beam_choice, np.where(forced, flat_jump.argmin(-1), best_kept))


def test_replacement_on_schedule(jitted):
    p = jitted
    for t in range(CONFIG.horizon):
        for n in range(2):
            v = p.beam_values[n, t]
            due = (t + 1) % CONFIG.replace_every == 0 and v.argmax() != v.argmin()
            expected = np.zeros(CONFIG.beams, bool)
            if due:
                expected[v.argmin()] = True
            np.testing.assert_array_equal(p.replaced[n, t], expected, err_msg=f"n={n} t={t}")


def test_best_valued_beam_is_returned(jitted):
    p = jitted
    final = p.beam_values[:, -1]  # [N, B]
    np.testing.assert_allclose(p.values[:, -1], final.max(-1))
    goal_tokens = jnp.asarray(BUNDLE.tokenizer.encode(GOALS, BUNDLE.goal_len))
    last_frame_value = stand_in.value_fn(
        {}, jnp.asarray(p.video[:, -1], jnp.float32) / 255.0, goal_tokens
    )
    np.testing.assert_allclose(last_frame_value, p.values[:, -1], atol=0.5)  # uint8 rounding
    # The plan's text is the tree's actions along its path.
    for n in range(2):
        for t in range(CONFIG.horizon):
            a = p.path_candidate[n, t] // CONFIG.video_branch
            assert p.text[n][t] == p.tree_actions[n, t, p.path_beam[n, t], a]


@pytest.mark.slow
def test_batched_equals_single_plans(jitted):
    for n in range(2):
        single = plan(BUNDLE, IMAGES[n : n + 1], GOALS[n : n + 1], CONFIG, KEYS[n : n + 1])
        assert single.text[0] == jitted.text[n]
        np.testing.assert_array_equal(single.video[0], jitted.video[n])
        np.testing.assert_array_equal(single.replaced[0], jitted.replaced[n])
        np.testing.assert_allclose(single.tree_values[0], jitted.tree_values[n], rtol=1e-6)


def test_sharded_equals_single_device(jitted):
    assert jax.device_count() >= 2  # conftest's fake devices
    one_device = plan(BUNDLE, IMAGES, GOALS, CONFIG, KEYS, devices=jax.devices()[:1])
    assert_same_plan(jitted, one_device)


@pytest.mark.slow
def test_params_committed_to_one_device_plan_on_the_mesh():
    # As vlp_jax.checkpoint.restore_params gives them: committed, here to a device the mesh
    # also holds but not its first, so that nothing could pass by accident.
    bundle = stand_in.conv_bundle(width=4, clip_len=2, image_shape=(8, 8))
    device = jax.devices()[-1]
    committed = dataclasses.replace(bundle, params=jax.device_put(bundle.params, device))
    leaf = committed.params["video"]["k1"]
    assert leaf.committed and leaf.sharding.device_set == {device}
    config = PlanConfig(beams=2, text_branch=2, video_branch=2, horizon=2, ddim_steps=2)
    images = np.full((2, 8, 8, 3), 128, np.uint8)
    assert jax.device_count() >= 2
    p = plan(committed, images, GOALS, config, KEYS)
    assert_same_plan(p, plan(bundle, images, GOALS, config, KEYS))
    assert_same_plan(p, plan_reference(committed, images, GOALS, config, KEYS))
    # Replicated over the mesh once; a second call with the same params copies nothing.
    placed = place_params(committed.params, jax.devices())
    assert placed["video"]["k1"].sharding.device_set == set(jax.devices())
    assert place_params(committed.params, jax.devices()) is placed
    assert_same_plan(p, plan(committed, images, GOALS, config, KEYS))
    assert place_params(committed.params, jax.devices()) is placed
    one = place_params(committed.params, jax.devices()[:1])
    assert one["video"]["k1"].sharding.device_set == {jax.devices()[0]}


@pytest.mark.slow
def test_chunked_video_calls_equal_one_call(jitted):
    chunked = dataclasses.replace(
        CONFIG, max_candidates_per_call=3
    )  # 16 candidates -> 6 chunks, padded
    assert_same_plan(jitted, plan(BUNDLE, IMAGES, GOALS, chunked, KEYS))


@pytest.mark.slow
def test_no_value_function():
    bundle = dataclasses.replace(BUNDLE, value_fn=None)
    config = dataclasses.replace(CONFIG, use_value=False, keep_tree_clips=False)
    p = plan(bundle, IMAGES, GOALS, config, KEYS)
    assert p.tree_clips is None and np.isnan(p.values).all() and not p.replaced.any()
    assert (p.beam_choice < CONFIG.video_branch).all()  # always the first action, a = 0
    assert p.text[0] == list(p.tree_actions[0, :, 0, 0])  # beam 0, never replaced, is returned
    assert len(set(p.beam_choice.ravel().tolist())) > 1  # the clip is random
    assert_same_plan(p, plan_reference(bundle, IMAGES, GOALS, config, KEYS))


@pytest.mark.slow
def test_smallest_budget():
    config = PlanConfig(beams=1, text_branch=1, video_branch=1, horizon=3, replace_every=1)
    p = plan(BUNDLE, IMAGES, GOALS, config, KEYS)
    assert p.video.shape == (2, 1 + 3 * 3, 24, 40, 3) and not p.replaced.any()
    assert_same_plan(p, plan_reference(BUNDLE, IMAGES, GOALS, config, KEYS))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(goals=["", stand_in.goal_text(1)]), "goal 0 is empty"),
        (dict(goals=GOALS[:1]), "1 goals for 2 images"),
        (dict(images=IMAGES[:, :12]), r"images must be \[N, 24, 40, 3\]"),
        (dict(images=IMAGES.astype(np.int32)), "uint8 or float32"),
        (dict(images=IMAGES.astype(np.float32)), r"in \[0, 1\]"),
        (dict(config=PlanConfig(text_branch=0)), "B\\*A\\*D=0"),
        (dict(config=PlanConfig(horizon=0)), "horizon must be >= 1"),
        (
            dict(bundle=dataclasses.replace(BUNDLE, video_fn=None)),
            r"no video model \(video_fn is None\)",
        ),
        (
            dict(bundle=dataclasses.replace(BUNDLE, value_fn=None)),
            r"no VLM value \(value_fn is None\)",
        ),
        (dict(rng=jax.random.split(jax.random.key(0), 3)), "one key or 2 keys"),
    ],
)
def test_bad_inputs_raise_one_clear_error(kwargs, message):
    args = dict(bundle=BUNDLE, images=IMAGES, goals=GOALS, config=CONFIG, rng=KEYS) | kwargs
    with pytest.raises(ValueError, match=message):
        plan(**args)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(guidance=float("nan")), r"guidance must be in \[0, 100.0\]"),
        (dict(guidance=-1.0), "guidance must be in"),
        (dict(guidance=1e6), "guidance must be in"),
        (dict(temperature=float("inf")), "temperature must be finite"),
        (dict(temperature=float("nan")), "temperature must be finite"),
        (dict(use_value=1), "use_value must be a bool"),
        (dict(keep_tree_clips="no"), "keep_tree_clips must be a bool"),
    ],
)
def test_plan_config_refuses_settings_that_give_junk(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PlanConfig(**kwargs).validate()


def test_plan_cli_tells_what_the_goal_loses_and_errors_in_one_line(tmp_path, capsys):
    import types

    from plan.__main__ import goal_notes
    from plan.__main__ import main as plan_main
    from vlp_jax import errors
    from vlp_jax.text import Tokenizer

    bundle = types.SimpleNamespace(tokenizer=Tokenizer.build(["push the red block"]), goal_len=6)
    assert goal_notes(bundle, "push the red block") == []
    unknown, cut = goal_notes(bundle, "push the mauve block to the far left")
    assert "['mauve']" in unknown and "<unk>" in unknown
    assert "first 4 words" in cut and "'to the far left' is cut" in cut
    assert goal_notes(BUNDLE, "anything at all, and long too: one two three four five") == []
    with pytest.raises(SystemExit) as exit_info:
        errors.run_main(plan_main, ["--bundle", str(tmp_path / "absent"), "--reset-seed", "0",
                                    "--goal", "g", "--out", str(tmp_path)], prog="python -m plan")
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and err.count("\n") == 1
    assert err.startswith("python -m plan: error: ") and "absent" in err


def test_viz_writes_gif_and_tree(jitted, tmp_path):
    from PIL import Image

    from plan import viz

    captions = viz.plan_captions(jitted, 1, GOALS[1])
    assert len(captions) == jitted.video.shape[1] and captions[1].startswith(
        f"1/6 {jitted.text[1][0]}"
    )
    gif = Image.open(viz.write_plan_gif(str(tmp_path / "plan.gif"), jitted, 1, GOALS[1]))
    assert gif.n_frames == jitted.video.shape[1]
    tree = viz.tree_image(jitted, 1)
    assert tree.dtype == np.uint8 and tree.shape[0] > CONFIG.horizon * CONFIG.beams * 24 * 3
    assert (tree == (255, 200, 0)).all(-1).any()  # the returned plan's path is drawn
    with pytest.raises(ValueError, match="keep_tree_clips=False"):
        viz.tree_image(dataclasses.replace(jitted, tree_clips=None))


def test_bench_counts_every_denoising_step():
    from plan.bench import matmul_flops
    from plan.search import bundle_program, prepare_inputs

    bundle = stand_in.conv_bundle(width=4, clip_len=2, image_shape=(8, 8))
    config = PlanConfig(beams=1, text_branch=2, video_branch=2, horizon=3, ddim_steps=5)
    images = np.full((1, 8, 8, 3), 128, np.uint8)
    f32_images, goal_tokens = prepare_inputs(bundle, images, GOALS[:1], config)
    program = bundle_program(bundle, config, tuple(jax.devices()))
    jaxpr = jax.make_jaxpr(program)(bundle.params, f32_images, goal_tokens, KEYS[:1]).jaxpr
    clips = config.horizon * config.beams * config.text_branch * config.video_branch
    assert matmul_flops(jaxpr) == clips * stand_in.conv_video_flops(4, 2, (8, 8), 5)


def test_twelve_channel_frames_plan_as_the_reference_and_as_three(jitted):
    """The line world on 4-view frames (12 channels, every one the position): the jitted planner
    equals the reference and makes the 3-channel plan in each view."""
    bundle = stand_in.line_bundle(clip_len=3, noise=0.1, channels=12)
    images = np.concatenate([IMAGES] * 4, axis=-1)  # [2, 24, 40, 12]
    p = plan(bundle, images, GOALS, CONFIG, KEYS)
    assert p.video.shape == jitted.video.shape[:-1] + (12,)
    assert_same_plan(p, plan_reference(bundle, images, GOALS, CONFIG, KEYS))
    for v in range(4):
        rgb = slice(3 * v, 3 * v + 3)
        view = dataclasses.replace(p, video=p.video[..., rgb], tree_clips=p.tree_clips[..., rgb])
        assert_same_plan(view, jitted)


# A 4-view scene (top, front, left wrist, right wrist): frames of 12 channels.
VIEWS_CONFIG = PlanConfig(
    beams=2, text_branch=1, video_branch=2, horizon=2, ddim_steps=1, keep_tree_clips=True
)
VIEWS_GOALS = ["put the cup in the drawer", "stack the bowls"]
VIEWS_IMAGES = np.random.default_rng(0).integers(0, 256, (2, 24, 40, 12), dtype=np.uint8)


@pytest.fixture(scope="module")
def four_view_bundle(perturbed):
    """Tiny random models of a 4-view scene: the video model makes 12-channel frames, the VLM
    reads their first 6 (the top and front views)."""
    import configs as experiments
    from vlp_jax import bundle
    from vlp_jax.models import video, vlm
    from vlp_jax.text import Tokenizer

    tokenizer = Tokenizer.build(VIEWS_GOALS + ["open the drawer", "pick up the cup"])
    k_vlm, k_video = jax.random.split(jax.random.key(0))
    vlm_config = experiments.network("tiny", "vlm")
    vlm_config.vocab_size, vlm_config.channels = tokenizer.vocab_size, 6
    video_config = experiments.network("tiny", "video")
    video_config.text.vocab_size, video_config.channels = tokenizer.vocab_size, 12
    # Nudged: fresh params predict v = 0, and the residual patch transformer would then copy the
    # first frame into every plan frame.
    video_params = perturbed(video.init(video_config, k_video))
    return bundle.from_models(
        vlm.init(vlm_config, k_vlm), vlm_config, video_params, video_config, tokenizer
    )


@pytest.fixture(scope="module")
def four_view_plan(four_view_bundle):
    return plan(four_view_bundle, VIEWS_IMAGES, VIEWS_GOALS, VIEWS_CONFIG, KEYS)


@pytest.mark.slow
def test_a_four_view_bundle_plans_on_twelve_channel_frames(four_view_bundle, four_view_plan):
    p, s = four_view_plan, four_view_bundle.clip_len
    n, h, b, a, d = 2, VIEWS_CONFIG.horizon, VIEWS_CONFIG.beams, 1, VIEWS_CONFIG.video_branch
    assert four_view_bundle.channels == 12
    assert p.video.shape == (n, 1 + h * s, 24, 40, 12) and p.video.dtype == np.uint8
    assert p.tree_clips.shape == (n, h, b, a, d, s, 24, 40, 12)
    np.testing.assert_array_equal(p.video[:, 0], VIEWS_IMAGES)
    assert np.isfinite(p.values).all() and np.isfinite(p.tree_values).all()
    with pytest.raises(ValueError, match=r"images must be \[N, 24, 40, 12\]"):
        plan(four_view_bundle, VIEWS_IMAGES[..., :3], VIEWS_GOALS, VIEWS_CONFIG, KEYS)


@pytest.mark.slow
def test_views_are_shown_side_by_side(four_view_plan, tmp_path):
    from PIL import Image

    from plan import viz
    from vlp_jax.viz import grid, views_side_by_side

    frames = np.zeros((2, 5, 24, 40, 12), np.uint8)  # [T, ..., H, W, 4 views * 3]
    for v in range(4):
        frames[..., 3 * v : 3 * v + 3] = (v * 60, v, 255 - v)
    side = views_side_by_side(frames)
    assert side.shape == (2, 5, 24, 160, 3)
    for v in range(4):
        assert (side[..., 40 * v : 40 * (v + 1), :] == (v * 60, v, 255 - v)).all()
    rgb = np.arange(24 * 40 * 3, dtype=np.uint16).reshape(1, 24, 40, 3)
    np.testing.assert_array_equal(views_side_by_side(rgb), rgb)  # one view: unchanged
    with pytest.raises(ValueError, match="3 per view"):
        views_side_by_side(np.zeros((24, 40, 4)))
    assert grid(frames[0], cols=5).shape == (2 + 24 + 2, 2 + 5 * (160 + 2), 3)
    scale = 2
    gif = Image.open(viz.write_plan_gif(str(tmp_path / "plan.gif"), four_view_plan, 1, scale=scale))
    assert gif.n_frames == four_view_plan.video.shape[1] and gif.size[0] == 4 * 40 * scale
    tree = viz.tree_image(four_view_plan, 1, scale=scale)
    assert tree.shape[1] > VIEWS_CONFIG.video_branch * 4 * 40 * scale


def test_the_planner_is_the_plan_package_s_not_the_library_s():
    import vlp_jax
    from plan import plan as public

    assert public is plan
    with pytest.raises(AttributeError, match="use `from plan import plan`"):
        vlp_jax.plan  # noqa: B018
