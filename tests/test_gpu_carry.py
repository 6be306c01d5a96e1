"""What one GPU device command carries fits: every git-tracked file plus the wheels of `.whl1/`
(scripts/gpu_wheels.sh, which records them in scripts/gpu_wheels.manifest) under 60 MiB, a margin
below the 64 MiB a command may carry. No network, no GPU."""

import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(ROOT, "scripts", "gpu_wheels.manifest")
WHEELS = os.path.join(ROOT, ".whl1")
MIB = 1024 * 1024
LIMIT = 60 * MIB


def manifest():
    """({wheel file name: bytes}, the total line's bytes) of scripts/gpu_wheels.manifest."""
    wheels, total = {}, None
    with open(MANIFEST) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            name, size = line.split()
            assert size.isdigit(), f"line {n}: {line!r}"
            if name == "total":
                assert total is None, f"line {n}: a second total"
                total = int(size)
            else:
                assert name.endswith(".whl") and name not in wheels, f"line {n}: {line!r}"
                wheels[name] = int(size)
    assert total is not None, "no total line"
    return wheels, total


def tracked_sizes():
    """{path: bytes} of every git-tracked file present in the working tree."""
    if shutil.which("git") is None or not os.path.exists(os.path.join(ROOT, ".git")):
        pytest.skip("no git checkout here (a copy without .git, like the GPU machine's): "
                    "the tracked files cannot be listed")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True,
                         timeout=60).stdout.decode()
    paths = (os.path.join(ROOT, p) for p in out.split("\0") if p)
    return {os.path.relpath(p, ROOT): os.path.getsize(p) for p in paths if os.path.isfile(p)}


def test_manifest_parses_and_its_total_is_the_sum_of_its_wheels():
    wheels, total = manifest()
    assert wheels, "the manifest lists no wheel"
    assert total == sum(wheels.values()), (total, sum(wheels.values()))


def test_manifest_matches_the_built_wheel_folder():
    if not os.path.isdir(WHEELS):
        pytest.skip(".whl1/ not built here (bash scripts/gpu_wheels.sh)")
    wheels, _ = manifest()
    built = {f: os.path.getsize(os.path.join(WHEELS, f)) for f in os.listdir(WHEELS)
             if f.endswith(".whl")}
    assert built == wheels, "scripts/gpu_wheels.manifest is stale: rerun bash scripts/gpu_wheels.sh"


def test_tracked_files_and_wheels_fit_in_one_device_command():
    sizes = tracked_sizes()
    _, wheels = manifest()
    tracked = sum(sizes.values())
    biggest = sorted(sizes.items(), key=lambda kv: -kv[1])[:8]
    assert tracked + wheels < LIMIT, (
        f"tracked files {tracked / MIB:.2f} MiB + .whl1/ wheels (scripts/gpu_wheels.manifest) "
        f"{wheels / MIB:.2f} MiB = {(tracked + wheels) / MIB:.2f} MiB, not under "
        f"{LIMIT // MIB} MiB; biggest tracked files: "
        + ", ".join(f"{p} {s / MIB:.2f} MiB" for p, s in biggest)
    )
