"""Word-level tokenizer for instructions and goals.

The vocabulary is built from the dataset's own strings (short-horizon instructions and long-horizon
goals), so it is small and closed; anything unseen maps to UNK. Ids 0..3 are reserved:
PAD=0, BOS=1, EOS=2, UNK=3. Every encoded row is `BOS w1 ... wn EOS PAD ... PAD`.

A network's vocabulary is the tokenizer's, known only once the tokenizer is built; `with_vocab_size`
is the one place that writes it into a model config, because the networks read it from different
keys.
"""

from __future__ import annotations

import collections
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

PAD, BOS, EOS, UNK = 0, 1, 2, 3
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>", "<unk>")
_FORMAT_VERSION = 1

# A word is a run of letters/digits, optionally with inner apostrophes ("block's"); every other
# non-space character is its own token, so "left." -> ["left", "."].
_PUNCT = r"[^\w\s]|_"
_PUNCT_RE = re.compile(_PUNCT)
_TOKEN_RE = re.compile(r"[^\W_]+(?:'[^\W_]+)*|" + _PUNCT)


def split_words(text: str) -> list[str]:
    """Normalises `text` (lowercase) and splits it into words and punctuation marks."""
    if not isinstance(text, str):
        raise ValueError(f"expected a str, got {type(text).__name__}")
    return _TOKEN_RE.findall(text.lower())


def _join_words(words: Sequence[str]) -> str:
    """Inverse of `split_words` up to whitespace: punctuation attaches to the word before it."""
    out = ""
    for w in words:
        if out and _PUNCT_RE.fullmatch(w):
            out += w
        else:
            out += (" " if out else "") + w
    return out


class Tokenizer:
    """Closed word vocabulary; `encode` gives int32 [B, max_len] rows, `decode` inverts them."""

    def __init__(self, words: Sequence[str]):
        words = list(words)
        if len(set(words)) != len(words):
            raise ValueError("vocabulary words must be unique")
        clash = set(words) & set(SPECIAL_TOKENS)
        if clash:
            raise ValueError(f"vocabulary must not contain special tokens, got {sorted(clash)}")
        self._id_to_word = list(SPECIAL_TOKENS) + words
        self._word_to_id = {w: i for i, w in enumerate(self._id_to_word)}

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1) -> Tokenizer:
        """Vocabulary of every word seen at least `min_count` times, most frequent first."""
        if min_count < 1:
            raise ValueError(f"min_count must be >= 1, got {min_count}")
        if isinstance(texts, str):
            texts = [texts]
        counts = collections.Counter()
        for text in texts:
            counts.update(split_words(text))
        # Frequency then alphabetical order, so the same texts always give the same ids.
        words = sorted(
            (w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w)
        )
        return cls(words)

    @property
    def vocab_size(self) -> int:
        return len(self._id_to_word)

    @property
    def words(self) -> list[str]:
        """Non-special words in id order (id = index + 4)."""
        return self._id_to_word[len(SPECIAL_TOKENS) :]

    def encode(self, texts: str | Sequence[str], max_len: int) -> np.ndarray:
        """int32 [B, max_len] (B = 1 for a single str): BOS, word ids, EOS, then PAD.

        Texts longer than `max_len - 2` words are truncated; the EOS is always kept. Neither that
        nor UNK for unknown words is reported here (training encodes millions of texts);
        `lost_words` says what a text loses, for a caller to tell its user.
        """
        if max_len < 2:
            raise ValueError(f"max_len must be >= 2 (room for BOS and EOS), got {max_len}")
        if isinstance(texts, str):
            texts = [texts]
        texts = list(texts)
        out = np.full((len(texts), max_len), PAD, dtype=np.int32)  # [B, max_len]
        for b, text in enumerate(texts):
            words = split_words(text)
            if not words:
                raise ValueError(
                    f"cannot encode empty or whitespace-only text (item {b}: {text!r})"
                )
            ids = [self._word_to_id.get(w, UNK) for w in words[: max_len - 2]]
            row = [BOS, *ids, EOS]
            out[b, : len(row)] = row
        return out

    def lost_words(self, text: str, max_len: int) -> tuple[list[str], list[str]]:
        """What `encode(text, max_len)` loses: (words outside the vocabulary, which become UNK;
        words past the first `max_len - 2`, which are cut), each in text order."""
        words = split_words(text)
        unknown = [w for w in words[: max_len - 2] if w not in self._word_to_id]
        return unknown, words[max_len - 2 :]

    def decode(self, tokens) -> list[str] | str:
        """Text of [B, L] (-> list of B str) or [L] (-> str) ids; stops at EOS, drops BOS/PAD."""
        arr = np.asarray(tokens)
        if arr.ndim not in (1, 2) or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(
                f"expected integer tokens of shape [L] or [B, L], got {arr.dtype} {arr.shape}"
            )
        rows = arr[None] if arr.ndim == 1 else arr
        texts = []
        for row in rows:
            words = []
            for t in row.tolist():
                if t == EOS:
                    break
                if t in (PAD, BOS):
                    continue
                if not 0 <= t < self.vocab_size:
                    raise ValueError(f"token id {t} out of range [0, {self.vocab_size})")
                words.append(self._id_to_word[t])
            texts.append(_join_words(words))
        return texts[0] if arr.ndim == 1 else texts

    def to_dict(self) -> dict:
        return {"format_version": _FORMAT_VERSION, "words": self.words}

    @classmethod
    def from_dict(cls, d: Mapping) -> Tokenizer:
        if d.get("format_version") != _FORMAT_VERSION or not isinstance(d.get("words"), list):
            raise ValueError(
                f"expected a tokenizer dict with format_version={_FORMAT_VERSION} and a 'words' "
                f"list, got keys {sorted(d)}"
            )
        return cls(d["words"])

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Tokenizer:
        with open(path, encoding="utf-8") as f:
            return cls.from_dict(json.load(f))

    def __eq__(self, other) -> bool:
        return isinstance(other, Tokenizer) and self._id_to_word == other._id_to_word

    def __hash__(self) -> int:
        return hash(tuple(self._id_to_word))

    def __repr__(self) -> str:
        return f"Tokenizer(vocab_size={self.vocab_size})"


def with_vocab_size(config, vocab_size: int):
    """A copy of one model's config (an `ml_collections.ConfigDict` holding its network under
    `model`) with the vocabulary size set where the network reads it: `model.text.vocab_size` for
    the video models, whose text encoder's settings are a sub-config, else `model.vocab_size`.
    The input config is not changed."""
    config = config.copy_and_resolve_references()
    if "text" in config.model:
        config.model.text.vocab_size = vocab_size
    else:
        config.model.vocab_size = vocab_size
    return config
