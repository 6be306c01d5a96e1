"""Numbers checked at the door: argparse types for the commands' numeric flags, and seeds.

A flag declared `type=checks.positive_int` (or `nonnegative_int`, `positive_float`, `seed`)
turns a bad value into argparse's one-line usage error (exit status 2) before anything runs, so
`--steps -5` never trains a model of no steps and `--seed 2**40` never stands for another seed.
"""

from __future__ import annotations

import argparse
import math
import numbers

# jax.random.PRNGKey keeps the low 32 bits of a seed: 2**32 + 5 would be the board of seed 5.
MAX_SEED = 2**32 - 1


def check_seed(seed, what: str = "seed") -> int:
    """`seed` as an int; ValueError unless it is an integer in [0, 2**32), the seeds that
    `jax.random.PRNGKey` tells apart."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ValueError(f"{what} must be an int in [0, {MAX_SEED}], got {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(
            f"{what} must be in [0, {MAX_SEED}] (a PRNG key holds 32 bits of it), got {seed}"
        )
    return int(seed)


def _number(kind, text: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a{'n int' if kind is int else ' number'}, "
                                         f"got {text!r}") from None


def positive_int(text: str) -> int:
    """argparse type: an int >= 1."""
    value = _number(int, text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """argparse type: an int >= 0."""
    value = _number(int, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _number(float, text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def seed(text: str) -> int:
    """argparse type: a seed, an int in [0, 2**32)."""
    try:
        return check_seed(_number(int, text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
