"""Worker-seconds of a test run, per file, from pytest's JUnit XML, side by side for several runs.

    make test PYTEST_ADDOPTS="--junitxml=run1.xml"   # and again for run2.xml, ...
    python scripts/test_times.py run1.xml run2.xml [--top 20]

Only tests present in every run count, so runs of slightly different suites compare fairly; an
unchanged file whose time moves between runs measures the machine, not the code.
"""

import argparse
import collections
import xml.etree.ElementTree as ET


def load(path: str) -> dict[tuple[str, str], float]:
    return {(tc.get("classname"), tc.get("name")): float(tc.get("time", 0.0))
            for tc in ET.parse(path).iter("testcase")}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="JUnit XML files written by pytest --junitxml")
    parser.add_argument("--top", type=int, default=20, help="files to list (default 20)")
    args = parser.parse_args(argv)
    if args.top < 1:
        parser.error(f"--top must be >= 1, got {args.top}")
    runs = [load(p) for p in args.runs]
    common = set.intersection(*(set(r) for r in runs))
    per_file = collections.defaultdict(lambda: [0.0] * len(runs))
    for key in common:
        for i, run in enumerate(runs):
            per_file[key[0]][i] += run[key]
    print(f"{len(common)} tests in every run; worker-seconds per run:",
          " ".join(f"{sum(r[k] for k in common):.0f}" for r in runs))
    for name, times in sorted(per_file.items(), key=lambda kv: -kv[1][-1])[: args.top]:
        print(f"{name:40s}", " ".join(f"{t:7.0f}" for t in times))


if __name__ == "__main__":
    main()
