"""Steps that fill a time budget, from a short probe run's measured training rate.

    python scripts/gpu_steps.py PROBE_WORKDIR SECONDS BATCH [--min N] [--fraction F]

Reads the probe's metrics.jsonl (train.loop's `train/samples_per_s`, compile and eval time
excluded; the last logged window, so the warm rate) and prints the number of optimiser steps of
BATCH examples that fit in SECONDS at `fraction` (default 0.85) of that rate, at least `min`.
Training with exactly that many steps lets the cosine schedule finish inside the budget.
"""

import argparse
import json
import os


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("probe")
    p.add_argument("seconds", type=float)
    p.add_argument("batch", type=int)
    p.add_argument("--min", type=int, default=50)
    p.add_argument("--fraction", type=float, default=0.85)
    a = p.parse_args()
    rates = []
    path = os.path.join(a.probe, "metrics.jsonl")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                rate = json.loads(line).get("train/samples_per_s")
                if rate:
                    rates.append(float(rate))
    if not rates:
        print(a.min)
        return
    print(max(a.min, int(rates[-1] * a.fraction * max(a.seconds, 0.0) / a.batch)))


if __name__ == "__main__":
    main()
