"""The Table 1 judge: degenerate-frame fixtures are what they claim, a plan passes only on a valid
frame, and a briefly trained validity head already ranks clean frames above degenerate ones."""

import json

import jax
import numpy as np
import pytest

from envs.tabletop import constants as C
from envs.tabletop import tasks as T
from eval import judge as J

N = 48


@pytest.fixture(scope="module")
def boards():
    """N boards rendered clean, with some blocks removed, and empty: f32 [N, 24, 40, 3] each."""
    renders = jax.vmap(lambda k: J.board_renders(k, (24, 40), 2))(
        jax.random.split(jax.random.PRNGKey(5), N)
    )
    return [np.asarray(r, np.float32) / 255.0 for r in renders[:3]]


@pytest.fixture(scope="module")
def frames(boards):
    """kind -> f32 [N, 24, 40, 3]: the same N boards made into frames of that kind."""
    key = jax.random.PRNGKey(6)
    return {
        kind: np.asarray(J.degrade(key, *boards, np.full(N, i))) for i, kind in enumerate(J.KINDS)
    }


@pytest.fixture(scope="module")
def judge():
    return J.train_probe(jax.random.PRNGKey(0), steps=250, batch=32, width=16)


def _block_pixels(images):
    """Per frame, the share of pixels within 40/255 of some block colour."""
    rgb = np.asarray([C.RGB[c] for c in C.COLORS], np.float32) / 255.0  # [4, 3]
    dist = np.abs(images[..., None, :] - rgb).max(-1)  # [N, H, W, 4]
    return (dist.min(-1) < 40 / 255).mean(axis=(1, 2))


def _high_frequency(images):
    return np.abs(np.diff(images, axis=2)).mean(axis=(1, 2, 3))


@pytest.mark.slow
def test_degenerate_fixtures_are_what_they_claim(boards, frames):
    clean, _, _ = boards
    blocks = _block_pixels(clean)
    assert np.all(blocks > 0.005)
    assert np.abs(frames["clean"] - clean).mean() < 0.03  # light blur and noise only
    blank = frames["blank"]
    flat = blank.std(axis=(1, 2)).max(-1) < 1e-3
    assert np.all(flat | (_block_pixels(blank) == 0)) and flat.any() and not flat.all()
    assert np.all(_block_pixels(frames["erased"]) < blocks)
    edges = _high_frequency(clean)
    assert np.all(_high_frequency(frames["blurred"]) < 0.6 * edges)
    assert np.all(_high_frequency(frames["averaged"]) < edges)
    assert np.all(_high_frequency(frames["noisy"]) > 2 * edges)
    assert np.abs(frames["mixed"] - clean).max(axis=(1, 2, 3)).min() > 0.2
    contrast = lambda x: x.std(axis=(1, 2)).mean(-1)  # spatial, per channel
    assert np.all(contrast(frames["faded"]) < contrast(clean))
    images, poses, task_id, _, kinds = J.sample_judge_frames(jax.random.PRNGKey(0), 64)
    assert images.shape == (64, 24, 40, 3) and poses.shape == (64, 8, 3)
    assert 0 < int((np.asarray(kinds) == 0).sum()) < 64 and int(np.asarray(kinds).max()) <= 7
    assert np.all(np.asarray(J.sample_judge_frames(jax.random.PRNGKey(0), 4, kind="faded")[4]) == 7)
    with pytest.raises(ValueError, match="unknown frame kind"):
        J.sample_judge_frames(jax.random.PRNGKey(0), 2, kind="smudged")


class _StubProbe:
    """Reads every frame as the given positions, valid where `valid` says."""

    def __init__(self, xy, valid):
        self.xy, self.valid = xy, valid

    def read(self, images):
        n = len(images)
        return np.broadcast_to(self.xy, (n,) + self.xy.shape), np.broadcast_to(self.valid, (n,))


def test_plan_passes_only_on_a_valid_solved_frame():
    line = np.stack([np.full(8, T.LINE_X), np.linspace(-0.25, 0.25, 8)], -1).astype(np.float32)
    video = np.zeros((2, 5, 24, 40, 3), np.uint8)
    solved = np.concatenate([line, np.zeros((8, 1), np.float32)], -1)[None]
    assert np.asarray(T.score(T.task_index("make_line"), 0, solved)[1]).all()
    assert J.judge_plan(_StubProbe(line, True), video, "make_line", 0).tolist() == [True, True]
    assert J.judge_plan(_StubProbe(line, False), video, "make_line", 0).tolist() == [False, False]

    class PerFrame(_StubProbe):  # only frame 3 of each plan is valid
        def read(self, images):
            xy, _ = super().read(images)
            return xy, np.arange(len(images)) % 5 == 3

    assert J.judge_plan(PerFrame(line, None), video, "make_line", 0).tolist() == [True, True]
    spread = np.stack([np.linspace(0.2, 0.55, 8), np.linspace(-0.25, 0.25, 8)], -1)
    assert not J.judge_plan(_StubProbe(spread.astype(np.float32), True), video[0], "make_line", 0)


@pytest.mark.slow
def test_short_trained_judge_rejects_degenerate_frames_more_than_clean(judge, frames):
    clean = judge.validity(frames["clean"])
    for kind in ("blank", "blurred", "noisy", "averaged"):
        degenerate = judge.validity(frames[kind])
        assert degenerate.mean() < clean.mean() - 0.2, kind
    every = np.concatenate([judge.validity(frames[k]) for k in J.DEGENERATE])
    # The probability that a random clean frame scores above a random degenerate one (AUC).
    auc = np.mean(clean[:, None] > every[None, :])
    assert auc > 0.8


@pytest.mark.slow
def test_judge_report_and_round_trip(judge, tmp_path):
    metrics = J.validate(judge, jax.random.PRNGKey(9), 64)
    assert set(metrics["false_positive_rate"]) == set(J.DEGENERATE)
    assert all(0 <= v <= 1 for v in metrics["false_positive_rate"].values())
    for kind, rate in metrics["degenerate_passes"].items():
        assert rate <= metrics["false_positive_rate"][kind]  # a rejected frame never passes
    assert metrics["false_positive_rate"]["blank"] < metrics["clean_accepted"]
    path = judge.save(str(tmp_path / "judge.npz"))
    loaded = J.StateProbe.load(path)
    images = np.asarray(J.sample_frames(jax.random.PRNGKey(1), 4)[0])  # uint8 [4, 24, 40, 3]
    np.testing.assert_allclose(loaded.validity(images), judge.validity(images), atol=1e-6)
    # A probe saved without a validity head (format 1) is refused.
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["__meta__"]))
    meta.pop("format")
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(ValueError, match="no validity head"):
        J.StateProbe.load(str(tmp_path / "old.npz"))


@pytest.mark.slow
def test_judge_command_writes_the_report(tmp_path):
    out = str(tmp_path / "judge.npz")
    # 64 validation frames: the frame samplers test_judge_report_and_round_trip compiled.
    J.main(["--out", out, "--steps", "2", "--batch", "8", "--validation-frames", "64"])
    report = json.load(open(tmp_path / "judge.json"))
    for key in ("success_agreement", "false_positive_rate", "clean_accepted", "steps", "command"):
        assert key in report
    assert report["steps"] == 2 and J.StateProbe.load(out).image_shape == (24, 40)


@pytest.mark.slow
def test_shipped_judge_rejects_every_degenerate_kind_and_reads_clean_boards(frames, boards):
    """The judge `make eval` uses (results/judge.npz, `make judge`) on this file's fixtures: each
    degenerate kind is rejected, clean frames are accepted and their blocks read to ~1 cm."""
    probe = J.StateProbe.load("results/judge.npz")
    assert probe.validity(frames["clean"]).mean() > 0.9
    for kind in J.DEGENERATE:
        accepted = (probe.validity(frames[kind]) > J.VALID_THRESHOLD).mean()
        assert accepted <= 0.1, (kind, accepted)
    images, poses, _, _ = jax.device_get(J.sample_frames(jax.random.PRNGKey(11), N))
    error = np.linalg.norm(probe.predict(images) - poses[..., :2], axis=-1)
    assert np.median(error) < 0.015
