import ml_collections
import numpy as np
import pytest

from vlp_jax.text import BOS, EOS, PAD, UNK, Tokenizer, split_words, with_vocab_size

TEXTS = [
    "Push the red star to the left.",
    "move the blue cube closer to the green moon",
    "group the blocks by color",
    "put the red star in the top left corner",
]


@pytest.fixture
def tok():
    return Tokenizer.build(TEXTS)


def test_split_words_normalises():
    assert split_words("Push  the RED star, left.") == [
        "push",
        "the",
        "red",
        "star",
        ",",
        "left",
        ".",
    ]
    assert split_words("the block's side") == ["the", "block's", "side"]


def test_round_trip(tok):
    ids = tok.encode(TEXTS, max_len=16)
    assert ids.dtype == np.int32 and ids.shape == (4, 16)
    assert (ids[:, 0] == BOS).all()
    assert tok.decode(ids) == [
        "push the red star to the left.",
        "move the blue cube closer to the green moon",
        "group the blocks by color",
        "put the red star in the top left corner",
    ]
    # [L] -> str
    assert tok.decode(ids[2]) == "group the blocks by color"


def test_layout_and_padding(tok):
    ids = tok.encode("group the blocks", max_len=8)[0]
    assert ids[0] == BOS and ids[4] == EOS
    assert (ids[5:] == PAD).all() and (ids[1:4] > UNK).all()


def test_vocab_order_deterministic(tok):
    # "the" is the most frequent word, so it gets the first free id.
    assert tok.encode("the", 3)[0, 1] == 4
    assert Tokenizer.build(reversed(TEXTS)) == tok


def test_unknown_word_maps_to_unk(tok):
    ids = tok.encode("push the purple star", max_len=8)[0]
    assert ids[3] == UNK
    assert tok.decode(ids) == "push the <unk> star"


def test_min_count_drops_rare_words():
    tok = Tokenizer.build(TEXTS, min_count=2)
    assert "moon" not in tok.words and "the" in tok.words
    assert tok.vocab_size < Tokenizer.build(TEXTS).vocab_size


def test_truncation_keeps_eos(tok):
    ids = tok.encode(TEXTS[1], max_len=5)[0]
    assert ids.tolist()[0] == BOS and ids[-1] == EOS
    assert tok.decode(ids) == "move the blue"


def test_decode_stops_at_eos(tok):
    ids = tok.encode("group the blocks", 8)[0].copy()
    ids[5] = tok.encode("color", 3)[0, 1]  # junk after EOS is ignored
    assert tok.decode(ids) == "group the blocks"


@pytest.mark.parametrize("bad", ["", "   ", "\n\t"])
def test_empty_text_raises(tok, bad):
    with pytest.raises(ValueError, match="empty"):
        tok.encode(["push the star", bad], max_len=8)


def test_bad_arguments_raise(tok):
    with pytest.raises(ValueError, match="max_len"):
        tok.encode("push", max_len=1)
    with pytest.raises(ValueError, match="integer tokens"):
        tok.decode(np.zeros((2, 3, 4), np.int32))
    with pytest.raises(ValueError, match="out of range"):
        tok.decode(np.array([BOS, tok.vocab_size + 5, EOS]))
    with pytest.raises(ValueError, match="format_version"):
        Tokenizer.from_dict({"words": ["a"]})


def test_save_load(tok, tmp_path):
    path = tmp_path / "tokenizer.json"
    tok.save(path)
    loaded = Tokenizer.load(path)
    assert loaded == tok and loaded.vocab_size == tok.vocab_size
    np.testing.assert_array_equal(loaded.encode(TEXTS, 12), tok.encode(TEXTS, 12))
    assert Tokenizer.from_dict(tok.to_dict()) == tok


def test_lost_words_names_unknown_and_cut_words():
    tok = Tokenizer.build(["push the red block", "make a line"])
    assert tok.lost_words("push the red block", 8) == ([], [])
    assert tok.lost_words("push the purple block", 8) == (["purple"], [])
    # max_len 5 leaves 3 words: "gently" is past them, and not reported as unknown too.
    assert tok.lost_words("push the red block gently", 5) == ([], ["block", "gently"])


def test_with_vocab_size_sets_it_where_each_network_reads_it(tok):
    video = ml_collections.ConfigDict({"model": {"text": {"vocab_size": 512}, "width": 8}})
    vlm = ml_collections.ConfigDict({"model": {"vocab_size": 128, "width": 8}})
    got_video, got_vlm = (with_vocab_size(c, tok.vocab_size) for c in (video, vlm))
    assert got_video.model.text.vocab_size == got_vlm.model.vocab_size == tok.vocab_size
    assert "vocab_size" not in got_video.model and got_video.model.width == 8
    assert video.model.text.vocab_size == 512 and vlm.model.vocab_size == 128  # copies
