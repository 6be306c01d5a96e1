"""FLOP accounting shared by the benchmarks: a measured matmul peak to compare against, the
FLOPs XLA's cost analysis assigns to a compiled program, best-of-n wall-clock timing, and
`record_row`, which prints each measured row at once and rewrites the benchmark's JSON
(atomically, with `vlp_jax.files.save_json`) after it.

XLA counts the body of a loop (scan, while) once, whatever its trip count; a caller that times a
looping program multiplies by the trip count itself.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp

from vlp_jax.files import save_json


def best_seconds(fn, repeats: int) -> float:
    """The shortest wall-clock time of `repeats` calls of `fn` (which must block on its result)."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def matmul_peak(n: int, repeats: int = 5, dtype=None) -> float:
    """Measured FLOP/s of an [n, n] @ [n, n] product on the default device (best time).

    dtype None: bfloat16 on accelerators, float32 on a CPU (where XLA's bf16 is not faster and
    every model computes in float32).
    """
    if dtype is None:
        dtype = jnp.float32 if jax.default_backend() == "cpu" else jnp.bfloat16
    a = jax.random.normal(jax.random.key(0), (n, n), dtype)
    dot = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=jnp.float32))
    dot(a, a).block_until_ready()
    return 2.0 * n**3 / best_seconds(lambda: dot(a, a).block_until_ready(), repeats)


def compiled_flops(compiled) -> float:
    """FLOPs of a `jax.stages.Compiled` program by XLA's cost analysis (NaN when it has none)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax returned one dict per device program
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return float("nan")
    return float(cost["flops"])


def record_row(rows: list[dict], row: dict, line: str, out: str | None) -> None:
    """Appends `row` to `rows`, prints `line` at once and, when `out` is given, rewrites `out` as
    the JSON list of all `rows`, so a run stopped early keeps what it measured."""
    rows.append(row)
    print(line, flush=True)
    if out:
        save_json(out, rows)
