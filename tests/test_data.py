"""Episode dataset: round trip, flat layout, samplers, and the errors for bad datasets."""

import json
import os
import shutil
import stat
import subprocess
import sys

import numpy as np
import pytest

from vlp_jax import data, files

H, W = 24, 40
LENGTHS = (7, 1, 12, 5)  # one single-step episode exercises the edge cases


def make_episode(rng, length, seed, num_segments=3):
    # Segments of roughly equal length; instructions name their segment.
    segment = np.minimum(np.arange(length) * num_segments // length, num_segments - 1)
    segment = segment.astype(np.int32)  # [T]
    seg_end = np.array([np.flatnonzero(segment == s).max() for s in segment])  # [T]
    instruction = [f"push block {seed} to spot {s}" for s in segment]
    return {
        "image": rng.integers(0, 256, (length, H, W, 3), dtype=np.uint8),
        "effector_translation": rng.normal(size=(length, 2)).astype(np.float32),
        "effector_target": rng.normal(size=(length, 2)).astype(np.float32),
        "block_poses": rng.normal(size=(length, 8, 3)).astype(np.float32),
        "action": rng.normal(size=(length, 2)).astype(np.float32),
        "reward": rng.uniform(0, 100, length).astype(np.float32),
        "instruction": instruction,
        "goal": f"goal {seed % 2}",
        "segment_index": segment,
        "steps_to_go_segment": (seg_end - np.arange(length)).astype(np.int32),
        "steps_to_go_episode": (length - 1 - np.arange(length)).astype(np.int32),
        "is_terminal": np.arange(length) == length - 1,
        "task": "group_by_color",
        "seed": 1000 + seed,
        "success": seed % 2 == 0,
    }


@pytest.fixture(scope="module")
def episodes():
    rng = np.random.default_rng(0)
    return {
        "train": [make_episode(rng, n, i) for i, n in enumerate(LENGTHS)],
        "validation": [make_episode(rng, 4, 10 + i) for i in range(2)],
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, episodes):
    path = tmp_path_factory.mktemp("data") / "tabletop"
    # A generator, as data generation will pass, for the train split.
    splits = {"train": (ep for ep in episodes["train"]), "validation": episodes["validation"]}
    data.write_dataset(path, splits, image_shape=(H, W), num_shards=2)
    return path


@pytest.fixture(scope="module")
def flat(dataset):
    return data.load_flat(dataset, "train", progress=False)


def assert_same_episode(want, got):
    """Every key of the written episode `want` reads back in `got` with its dtype and values."""
    for key, value in want.items():
        if isinstance(value, np.ndarray):
            assert got[key].dtype == value.dtype, key
            np.testing.assert_array_equal(got[key], value, err_msg=key)
        else:
            assert got[key] == value, key


def test_round_trip_is_exact(dataset, episodes):
    for split in ("train", "validation"):
        reader = data.open_dataset(dataset, split)
        assert len(reader) == len(episodes[split])
        for want, got in zip(episodes[split], reader, strict=True):
            assert_same_episode(want, got)
            length = len(want["image"])
            assert got["num_steps"] == length
            np.testing.assert_array_equal(got["is_first"], np.arange(length) == 0)
            np.testing.assert_array_equal(got["is_last"], np.arange(length) == length - 1)
            np.testing.assert_array_equal(got["discount"], 1.0 - want["is_terminal"])
    assert data.open_dataset(dataset)[-1]["seed"] == episodes["train"][-1]["seed"]


def test_layout_is_rlds_for_tfds(dataset):
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(dataset / "tabletop" / data.VERSION))
    features = builder.info.features
    assert isinstance(features["steps"], tfds.features.Dataset)
    assert set(features["steps"].feature.keys()) >= {
        "observation",
        "action",
        "reward",
        "discount",
        "is_first",
        "is_last",
        "is_terminal",
    }
    assert builder.info.splits["train"].num_shards == 2
    assert not [p for p in os.listdir(dataset.parent) if "incomplete" in p]


def test_flat_indices(flat, episodes):
    eps = episodes["train"]
    assert flat.num_steps == sum(LENGTHS) and flat.num_episodes == len(LENGTHS)
    np.testing.assert_array_equal(flat.episode_length, LENGTHS)
    np.testing.assert_array_equal(flat.episode_start, np.cumsum([0, *LENGTHS])[:-1])
    for e, ep in enumerate(eps):
        sl = slice(flat.episode_start[e], flat.episode_start[e] + LENGTHS[e])
        np.testing.assert_array_equal(flat.image[sl], ep["image"])
        np.testing.assert_array_equal(flat.action[sl], ep["action"])
        np.testing.assert_array_equal(flat.episode_index[sl], e)
        np.testing.assert_array_equal(flat.step_index[sl], np.arange(LENGTHS[e]))
        assert [flat.instructions[i] for i in flat.instruction_id[sl]] == ep["instruction"]
        assert {flat.goals[i] for i in flat.goal_id[sl]} == {ep["goal"]}
        np.testing.assert_array_equal(flat.episode_end[sl], sl.stop - 1)
        # Within an episode, steps_to_go_segment counts to the segment's last step.
        np.testing.assert_array_equal(
            flat.segment_end[sl] - np.arange(sl.start, sl.stop), ep["steps_to_go_segment"]
        )
    assert flat.seed.tolist() == [ep["seed"] for ep in eps]
    assert flat.task == ("group_by_color",) * len(eps)
    texts = data.all_texts(flat)
    assert texts == sorted({s for ep in eps for s in ep["instruction"]} | {"goal 0", "goal 1"})


def assert_same_flat(got, want):
    """Every field of two FlatDatasets is equal, arrays in dtype and value, the state arrays
    key by key."""
    for field in want.__dataclass_fields__:
        expected, value = getattr(want, field), getattr(got, field)
        arrays = {field: (expected, value)}
        if isinstance(expected, dict):
            assert value.keys() == expected.keys(), field
            arrays = {f"{field}.{k}": (expected[k], value[k]) for k in expected}
        if isinstance(expected, (np.ndarray, dict)):
            for name, (a, b) in arrays.items():
                assert b.dtype == a.dtype, name
                np.testing.assert_array_equal(b, a, err_msg=name)
        else:
            assert value == expected, field


def _episode_of(flat, index):
    return flat.episode_index[index]


def test_video_clips_clamp_at_segment_and_episode_end(flat):
    rng = np.random.default_rng(1)
    for text in ("instruction", "goal"):
        b = data.sample_video_clips(flat, rng, 64, num_frames=4, frame_stride=2, text=text)
        assert b["first_frame"].shape == (64, H, W, 3) and b["first_frame"].dtype == np.uint8
        assert b["clip"].shape == (64, 4, H, W, 3)
        idx = b["index"]  # [B, S + 1]
        np.testing.assert_array_equal(b["first_frame"], flat.image[idx[:, 0]])
        np.testing.assert_array_equal(b["clip"], flat.image[idx[:, 1:]])
        assert (np.diff(idx, axis=1) >= 0).all()
        assert (_episode_of(flat, idx) == _episode_of(flat, idx[:, :1])).all()
        limit = flat.segment_end if text == "instruction" else flat.episode_end
        want = np.minimum(idx[:, :1] + 2 * np.arange(5), limit[idx[:, :1]])
        np.testing.assert_array_equal(idx, want)
        if text == "instruction":
            seg = flat.segment_index[idx]
            assert (seg == seg[:, :1]).all()
            assert b["text"] == [flat.instructions[i] for i in flat.instruction_id[idx[:, 0]]]
        else:
            assert b["text"] == [flat.goals[i] for i in flat.goal_id[idx[:, 0]]]
    # A start on an episode's last step repeats that frame for the whole clip.
    last = int(flat.episode_end[0])
    clamped = np.minimum(last + 2 * np.arange(1, 5), flat.episode_end[last])
    assert (clamped == last).all()


def test_pair_samplers_stay_in_episode(flat):
    rng = np.random.default_rng(2)
    gp = data.sample_goal_policy(flat, rng, 256, max_horizon=3)
    assert gp["image"].shape == gp["goal_image"].shape == (256, H, W, 3)
    assert gp["action"].shape == (256, 2) and gp["action"].dtype == np.float32
    assert gp["horizon"].min() >= 1 and gp["horizon"].max() <= 3
    assert set(gp["horizon"].tolist()) == {1, 2, 3}
    # Recover each sample's step from its action (actions are distinct random floats).
    step = np.array([np.flatnonzero((flat.action == a).all(1))[0] for a in gp["action"]])
    np.testing.assert_array_equal(gp["image"], flat.image[step])
    np.testing.assert_array_equal(gp["goal_image"], flat.image[step + gp["horizon"]])
    assert (step + gp["horizon"] <= flat.episode_end[step]).all()
    assert (flat.episode_length[flat.episode_index[step]] > 1).all()

    inv = data.sample_inverse(flat, rng, 256)
    step = np.array([np.flatnonzero((flat.action == a).all(1))[0] for a in inv["action"]])
    assert (step < flat.episode_end[step]).all()
    np.testing.assert_array_equal(inv["next_image"], flat.image[step + 1])
    # Every step with a successor is reachable: 25 steps less one last step per episode.
    assert len(set(step.tolist())) == sum(LENGTHS) - len(LENGTHS)


def test_inverse_sampler_spacing(flat):
    rng = np.random.default_rng(4)
    one = data.sample_inverse(flat, np.random.default_rng(4), 64)
    np.testing.assert_array_equal(one["action"], data.sample_inverse(flat, rng, 64, 1)["action"])
    inv = data.sample_inverse(flat, rng, 512, spacing=4)
    # Recover each sample's step from its first image (images are distinct random arrays).
    flat_images = flat.image.reshape(flat.num_steps, -1)
    step = np.array([np.flatnonzero((flat_images == x.ravel()).all(1))[0] for x in inv["image"]])
    np.testing.assert_array_equal(inv["next_image"], flat.image[step + 4])
    assert (step + 4 <= flat.episode_end[step]).all()
    np.testing.assert_allclose(
        inv["action"], flat.action[step[:, None] + np.arange(4)].mean(1), rtol=1e-6
    )
    # Every step with 4 later steps in its episode is drawn: episodes of 7, 1, 12 and 5 steps.
    assert len(set(step.tolist())) == sum(max(n - 4, 0) for n in LENGTHS)
    with pytest.raises(ValueError, match="more than 12 steps"):
        data.sample_inverse(flat, rng, 4, spacing=12)
    with pytest.raises(ValueError, match="spacing"):
        data.sample_inverse(flat, rng, 4, spacing=0)


def test_text_samplers(flat):
    rng = np.random.default_rng(3)
    vlm = data.sample_vlm(flat, rng, 32)
    assert vlm["image"].shape == (32, H, W, 3)
    assert vlm["steps_to_go"].dtype == np.int32 and vlm["steps_to_go"].shape == (32,)
    assert len(vlm["goal"]) == len(vlm["action_text"]) == 32
    for goal, action in zip(vlm["goal"], vlm["action_text"], strict=True):
        assert goal in flat.goals and action in flat.instructions
    for text in ("goal", "instruction"):
        lp = data.sample_language_policy(flat, rng, 16, text=text)
        assert lp["image"].shape == (16, H, W, 3) and lp["action"].shape == (16, 2)
        assert all(t in (flat.goals if text == "goal" else flat.instructions) for t in lp["text"])
    with pytest.raises(ValueError, match="text must be"):
        data.sample_language_policy(flat, rng, 4, text="task")
    with pytest.raises(ValueError, match="Generator"):
        data.sample_vlm(flat, np.random.RandomState(0), 4)


def test_missing_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        data.open_dataset(tmp_path / "nowhere")


def test_incomplete_dataset(dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    os.remove(copy / data.MARKER)
    with pytest.raises(ValueError, match=r"incomplete \(half-written\?\)"):
        data.load_flat(copy)


@pytest.mark.parametrize("damage", ["truncate", "garble"])
def test_corrupt_record_file(dataset, tmp_path, damage):
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    shard = copy / "tabletop" / data.VERSION / "tabletop-train.array_record-00001-of-00002"
    size = os.path.getsize(shard)
    with open(shard, "r+b") as f:
        if damage == "truncate":
            f.truncate(size // 2)
        else:
            f.seek(size // 2)
            f.write(b"garbage!" * 64)
    with pytest.raises(ValueError, match="00001-of-00002 is corrupt"):
        data.load_flat(copy, progress=False)


def test_unknown_split(dataset):
    with pytest.raises(ValueError, match="no split 'test'.*'train', 'validation'"):
        data.open_dataset(dataset, "test")


def test_write_rejects_bad_episodes_and_existing_path(dataset, episodes, tmp_path):
    bad = dict(episodes["train"][0], action=np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match=r"episode 0: action must have shape \[7, 2\]"):
        data.write_episodes(tmp_path / "bad", [bad], image_shape=(H, W))
    assert not os.path.exists(tmp_path / "bad")
    assert os.listdir(tmp_path) == [".bad.lock"]  # the temporary directory is gone too
    with pytest.raises(FileExistsError):
        data.write_episodes(dataset, [], image_shape=(H, W))


def _episode_source(height: int, width: int) -> str:
    """Python source binding `ep` to a two-step episode of black [height, width] images, for the
    scripts run in a subprocess (which import numpy as np)."""
    return f"""ep = dict(image=np.zeros((2, {height}, {width}, 3), np.uint8),
          effector_translation=np.zeros((2, 2)), effector_target=np.zeros((2, 2)),
          block_poses=np.zeros((2, 8, 3)), action=np.zeros((2, 2)), reward=np.zeros(2),
          instruction=["a", "b"], goal="g", segment_index=np.zeros(2, np.int32),
          steps_to_go_segment=np.zeros(2, np.int32), steps_to_go_episode=np.zeros(2, np.int32),
          is_terminal=np.zeros(2, bool), task="t", seed=0, success=True)"""


def test_no_tensorflow_import(tmp_path):
    script = f"""
import sys, numpy as np
from vlp_jax import data, files
{_episode_source(4, 6)}
data.write_episodes({str(tmp_path / "d")!r}, [ep], image_shape=(4, 6))
flat = data.load_flat({str(tmp_path / "d")!r}, progress=False)
assert flat.instructions == ("a", "b")
assert "tensorflow" not in sys.modules, "tensorflow was imported"
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_overwrite_replaces_only_an_empty_folder_or_a_dataset(dataset, episodes, tmp_path):
    thesis = tmp_path / "src"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("years of work")
    with pytest.raises(FileExistsError, match="neither an empty directory nor a complete"):
        data.write_episodes(thesis, episodes["train"][:1], image_shape=(H, W), overwrite=True)
    assert (thesis / "thesis.tex").read_text() == "years of work"
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="neither"):
        data.write_episodes(tmp_path / "file", episodes["train"][:1], image_shape=(H, W),
                            overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    data.write_episodes(empty, episodes["train"][:1], image_shape=(H, W), overwrite=True)
    copy = shutil.copytree(dataset, tmp_path / "copy")
    data.write_episodes(copy, episodes["train"][:2], image_shape=(H, W), overwrite=True)
    assert len(data.open_dataset(copy)) == 2


def test_empty_split_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="split 'train' holds no episodes"):
        data.write_episodes(tmp_path / "none", [], image_shape=(H, W))
    assert not os.path.exists(tmp_path / "none")


def test_leftovers_of_killed_writers_go_and_datasets_are_readable_by_others(episodes, tmp_path):
    leftover = tmp_path / ".d.incomplete-dead"
    leftover.mkdir()
    (leftover / "part").write_text("x")
    path = data.write_episodes(tmp_path / "d", episodes["train"][:1], image_shape=(H, W))
    assert sorted(os.listdir(tmp_path)) == [".d.lock", "d"]
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o777 & ~files.current_umask()


# Writes a one-episode dataset to argv[1], pausing after its first episode until stdin closes.
SLOW_WRITER = f"""
import sys, numpy as np
from vlp_jax import data
{_episode_source(24, 40)}
def episodes():
    yield ep
    print("writing", file=sys.stderr, flush=True)
    sys.stdin.read()
data.write_episodes(sys.argv[1], episodes(), image_shape=(24, 40))
"""


def test_a_second_writer_is_refused_while_the_first_writes(episodes, tmp_path):
    path = tmp_path / "d"
    first = subprocess.Popen([sys.executable, "-c", SLOW_WRITER, str(path)],
                             stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while "writing" not in first.stderr.readline():  # tfds and tqdm print first
        assert first.poll() is None, first.stderr.read()
    with pytest.raises(files.LockedError, match=f"dataset {path} is in use by another process"):
        data.write_episodes(path, episodes["train"], image_shape=(H, W), overwrite=True)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err[-2000:]
    assert len(data.open_dataset(path)) == 1  # the first writer's episode, whole
    # A writer that waits for the lock meets the finished dataset, and does not replace it.
    with pytest.raises(FileExistsError, match="exists"):
        data.write_dataset(path, {"train": episodes["train"]}, image_shape=(H, W), wait=True)


def test_trainings_that_start_together_generate_the_dataset_once(tmp_path):
    import threading

    from train import common

    path = tmp_path / "d"
    first = subprocess.Popen([sys.executable, "-c", SLOW_WRITER, str(path)],
                             stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while "writing" not in first.stderr.readline():
        assert first.poll() is None, first.stderr.read()
    # The second training finds no dataset, starts generating, and waits for the first's lock.
    second = []
    thread = threading.Thread(target=lambda: second.append(common.ensure_dataset(path, "tiny")))
    thread.start()
    thread.join(timeout=3)
    assert thread.is_alive()  # waiting, not failing
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err[-2000:]
    thread.join(timeout=120)
    assert second == [str(path)] and len(data.open_dataset(path)) == 1  # the first's dataset


def test_flat_storage_loads_what_rlds_loads_without_tensorflow_datasets(
    tmp_path, dataset, episodes, flat
):
    path = tmp_path / "flat"
    splits = {"train": (ep for ep in episodes["train"]), "validation": episodes["validation"]}
    data.write_flat(path, splits, image_shape=(H, W))
    with pytest.raises(ValueError, match="load_flat"):
        data.open_dataset(path)
    code = (
        "import sys; from vlp_jax import data; "
        f"f = data.load_flat({str(path)!r}, progress=False); "
        "assert 'tensorflow_datasets' not in sys.modules and 'array_record' not in sys.modules; "
        "print(f.num_steps)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout) == sum(LENGTHS)
    in_memory = data.flat_from_episodes(episodes["train"], (H, W), progress=False)
    for got in (data.load_flat(path, progress=False), in_memory):
        assert_same_flat(got, flat)
    with pytest.raises(FileExistsError):
        data.write_flat(path, splits, image_shape=(H, W))


def test_flat_writes_keep_the_overwrite_checks_and_the_writer_lock(episodes, tmp_path):
    thesis = tmp_path / "src"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("years of work")
    with pytest.raises(FileExistsError, match="neither an empty directory nor a complete"):
        data.write_flat(thesis, {"train": episodes["train"][:1]}, image_shape=(H, W),
                        overwrite=True)
    assert (thesis / "thesis.tex").read_text() == "years of work"
    with pytest.raises(ValueError, match="split 'train' holds no episodes"):
        data.write_flat(tmp_path / "none", {"train": []}, image_shape=(H, W))
    assert not os.path.exists(tmp_path / "none")
    path = tmp_path / "d"
    with files.lock(tmp_path / ".d.lock", what="test"):
        # Locks are per open file: this process's own write is refused like another's.
        with pytest.raises(files.LockedError, match=f"dataset {path} is in use"):
            data.write_flat(path, {"train": episodes["train"][:1]}, image_shape=(H, W))
    data.write_flat(path, {"train": episodes["train"][:1]}, image_shape=(H, W))
    data.write_flat(path, {"train": episodes["train"][:2]}, image_shape=(H, W), overwrite=True)
    assert data.load_flat(path, progress=False).num_episodes == 2
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o777 & ~files.current_umask()


# A bimanual kitchen in the shape the ALOHA scene will have: 4 camera views per step, 14-dim
# actions, its own state arrays. Declared here, as the code that writes its episodes will.
KITCHEN = data.Domain(
    name="aloha_kitchen",
    views=4,
    state={
        "qpos": (("observation", "qpos"), np.float32, (14,)),
        "object_poses": (("observation", "object_poses"), np.float32, (6, 7)),
    },
    action_dim=14,
)
KH, KW = 4, 6
KITCHEN_LENGTHS = (5, 1, 3)


def make_kitchen_episode(rng, length, seed):
    ep = make_episode(rng, length, seed)
    for key in data.TABLETOP.state:
        del ep[key]
    return ep | {
        "image": rng.integers(0, 256, (length, 4, KH, KW, 3), dtype=np.uint8),
        "action": rng.normal(size=(length, 14)).astype(np.float32),
        "qpos": rng.normal(size=(length, 14)).astype(np.float32),
        "object_poses": rng.normal(size=(length, 6, 7)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def kitchen_episodes():
    rng = np.random.default_rng(5)
    return {
        "train": [make_kitchen_episode(rng, n, i) for i, n in enumerate(KITCHEN_LENGTHS)],
        "validation": [make_kitchen_episode(rng, 2, 10)],
    }


@pytest.fixture(scope="module")
def kitchen_flat(kitchen_episodes):
    return data.flat_from_episodes(
        kitchen_episodes["train"], (KH, KW), domain=KITCHEN, progress=False
    )


def _load_json(path):
    with open(path) as f:
        return json.load(f)


def test_a_domain_dataset_reads_back_equal_in_both_layouts(
    tmp_path, kitchen_episodes, kitchen_flat
):
    import tensorflow_datasets as tfds

    rlds, flat = tmp_path / "rlds", tmp_path / "flat"
    data.write_dataset(rlds, kitchen_episodes, image_shape=(KH, KW), domain=KITCHEN, num_shards=1)
    data.write_flat(flat, kitchen_episodes, image_shape=(4, KH, KW, 3), domain=KITCHEN)
    for path, storage in ((rlds, "rlds"), (flat, "flat")):
        marker = _load_json(path / data.MARKER)
        assert marker["storage"] == storage and marker["name"] == "aloha_kitchen"
        assert marker["image_shape"] == [4, KH, KW, 3]
        assert marker["domain"] == KITCHEN.to_json()
        assert data.Domain.from_json(marker["domain"]) == KITCHEN
    # RLDS tooling sees the views and the state arrays where the domain put them.
    features = tfds.builder_from_directory(str(rlds / "aloha_kitchen" / data.VERSION)).info.features
    steps = features["steps"].feature
    assert steps["observation"]["image"].shape == (4, KH, KW, 3)
    assert steps["observation"]["object_poses"].shape == (6, 7)
    assert steps["action"].shape == (14,)
    for split, eps in kitchen_episodes.items():
        reader = data.open_dataset(rlds, split)
        assert reader.domain == KITCHEN and reader.image_shape == (4, KH, KW, 3)
        for want, got in zip(eps, reader, strict=True):
            assert not set(data.TABLETOP.state) & set(got)
            assert_same_episode(want, got)
    loaded = data.load_flat(flat, progress=False)
    assert_same_flat(loaded, kitchen_flat)
    assert_same_flat(data.load_flat(rlds, progress=False), kitchen_flat)
    assert loaded.domain == KITCHEN and loaded.image.shape == (sum(KITCHEN_LENGTHS), 4, KH, KW, 3)
    train = kitchen_episodes["train"]
    for key in ("image", "action"):
        np.testing.assert_array_equal(getattr(loaded, key), np.concatenate([e[key] for e in train]))
    for key in KITCHEN.state:
        np.testing.assert_array_equal(loaded.state[key], np.concatenate([e[key] for e in train]))
    texts = [loaded.instructions[i] for i in loaded.instruction_id]
    assert texts == [s for e in train for s in e["instruction"]]
    assert [loaded.goals[i] for i in loaded.goal_id[loaded.episode_start]] == [
        e["goal"] for e in train
    ]
    validation = data.load_flat(flat, "validation", progress=False)
    np.testing.assert_array_equal(validation.image, kitchen_episodes["validation"][0]["image"])


def test_samplers_keep_the_view_axis_and_the_action_size(kitchen_flat):
    ds, rng, views = kitchen_flat, np.random.default_rng(6), (4, KH, KW, 3)
    b = data.sample_video_clips(ds, rng, 8, num_frames=3, frame_stride=2)
    assert b["first_frame"].shape == (8, *views) and b["clip"].shape == (8, 3, *views)
    np.testing.assert_array_equal(b["clip"], ds.image[b["index"][:, 1:]])
    assert data.sample_vlm(ds, rng, 8)["image"].shape == (8, *views)
    gp = data.sample_goal_policy(ds, rng, 8, max_horizon=2)
    assert gp["image"].shape == gp["goal_image"].shape == (8, *views)
    assert gp["action"].shape == (8, 14) and gp["action"].dtype == np.float32
    inv = data.sample_inverse(ds, rng, 8, spacing=2)
    assert inv["image"].shape == inv["next_image"].shape == (8, *views)
    assert inv["action"].shape == (8, 14) and inv["action"].dtype == np.float32
    lp = data.sample_language_policy(ds, rng, 8)
    assert lp["image"].shape == (8, *views) and lp["action"].shape == (8, 14)


@pytest.mark.parametrize("storage", data.STORAGES)
@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda ep: dict(ep, image=ep["image"][:, :3]),
            r"episode 0: image must be uint8 \[T, 4, 4, 6, 3\] \(4 views\), "
            r"got uint8 \[5, 3, 4, 6, 3\]",
        ),
        (
            lambda ep: dict(ep, action=ep["action"][:, :2]),
            r"episode 0: action must have shape \[5, 14\] \(T=5\), got \[5, 2\]",
        ),
        (
            lambda ep: {k: v for k, v in ep.items() if k != "qpos"},
            r"episode 0: missing keys \['qpos'\]; domain 'aloha_kitchen' expects \[",
        ),
    ],
    ids=["views", "action_dim", "state_key"],
)
def test_a_bad_domain_episode_is_one_clear_error(
    tmp_path, kitchen_episodes, storage, damage, message
):
    write = data.write_dataset if storage == "rlds" else data.write_flat
    bad = damage(kitchen_episodes["train"][0])
    with pytest.raises(ValueError, match=message) as error:
        write(tmp_path / "bad", {"train": [bad]}, image_shape=(KH, KW), domain=KITCHEN)
    assert "\n" not in str(error.value)
    assert not os.path.exists(tmp_path / "bad")


def test_domain_description_image_shapes_and_json():
    assert data.Domain.from_json(json.loads(json.dumps(KITCHEN.to_json()))) == KITCHEN
    assert hash(data.Domain.from_json(KITCHEN.to_json())) == hash(KITCHEN)
    assert data.Domain.from_json(data.TABLETOP.to_json()) == data.TABLETOP
    for shape in ((KH, KW), (KH, KW, 3), (4, KH, KW, 3)):
        assert KITCHEN.check_image_shape(shape) == (4, KH, KW, 3)
    assert data.TABLETOP.check_image_shape((KH, KW)) == (KH, KW, 3)
    with pytest.raises(ValueError, match=r"\(4, H, W, 3\).*got \(3, 4, 6, 3\)"):
        KITCHEN.check_image_shape((3, KH, KW, 3))
    with pytest.raises(ValueError, match=r"\(H, W\) or \(H, W, 3\).*got \(4, 4, 6, 3\)"):
        data.TABLETOP.check_image_shape((4, KH, KW, 3))
    good = {"qpos": (("observation", "qpos"), np.float32, (14,))}
    for state, message in [
        ({"action": (("observation", "a"), np.float32, (2,))}, "state key 'action'"),
        ({"pixels": (("observation", "image"), np.uint8, (3,))}, "collides with observation/image"),
        ({"torque": (("action", "torque"), np.float32, (2,))}, "collides with action"),
        (good | {"qpos2": (("observation", "qpos"), np.float32, (2,))}, "collides"),
        ({"label": (("label",), "U8", ())}, "dtype must be bool, int or float"),
        ({"qpos": (("observation",), np.float32)}, r"must be \(path, dtype, shape\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            data.Domain("kitchen", 4, state, 14)
    with pytest.raises(ValueError, match="action_dim must be an int >= 1"):
        data.Domain("kitchen", 4, good, 0)
    with pytest.raises(ValueError, match="domain must be a vlp_jax.data.Domain"):
        data.flat_from_episodes([], (KH, KW), domain=KITCHEN.to_json())


def test_markers_record_the_domain_and_one_without_it_is_the_tabletop(
    tmp_path, dataset, episodes, flat
):
    assert _load_json(dataset / data.MARKER)["domain"] == data.TABLETOP.to_json()
    assert data.open_dataset(dataset).domain == data.TABLETOP and flat.domain == data.TABLETOP
    # Every dataset written before domains existed: its marker records none.
    old = shutil.copytree(dataset, tmp_path / "old")
    marker = _load_json(old / data.MARKER)
    del marker["domain"]
    files.save_json(old / data.MARKER, marker)
    assert_same_flat(data.load_flat(old, progress=False), flat)
    # A flat cache of that time stored the state arrays under their own names: refused clearly.
    cache = data.write_flat(
        tmp_path / "cache", {"train": episodes["train"][:1]}, image_shape=(H, W)
    )
    marker = _load_json(os.path.join(cache, data.MARKER))
    del marker["domain"]
    files.save_json(os.path.join(cache, data.MARKER), marker)
    with pytest.raises(ValueError, match="layout before domains.*regenerate it: python -m envs"):
        data.load_flat(cache, progress=False)
    data.check_writable(cache, overwrite=True)  # and a regeneration may replace it
