"""The GPU runbook on CPU: its smoke stage end to end on `tiny` through scripts/gpu_runbook.sh, and
the distributions the GPU entry points load (no tensorflow-datasets, array_record or brax; nothing
outside the GPU image and the wheel list)."""

import glob
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ABSENT_ON_GPU = {"tensorflow-datasets", "array-record", "brax", "jaxopt", "opencv-python-headless"}
# The accelerator stack the image brings in its own builds, and mujoco 4's parts (a mujoco 3.x
# wheel holds them in one).
PROVIDED = {"jax", "jaxlib", "numpy", "scipy", "ml-dtypes", "opt-einsum", "mujoco-core",
            "mujoco-studio", "vlp-jax"}


def canonical(name):
    return name.lower().replace("_", "-").replace(".", "-")


def imports_tool(*args, env=None):
    return subprocess.run(
        [sys.executable, "scripts/gpu_imports.py", *args], cwd=ROOT, capture_output=True,
        text=True, check=True, env=env or dict(os.environ, JAX_PLATFORMS="cpu"), timeout=600,
    ).stdout


@pytest.fixture(scope="module")
def allowed():
    """What the GPU machine has: the image's packages plus the wheels gpu_wheels.sh fetches."""
    with open(os.path.join(ROOT, "scripts", "gpu_image_packages.txt")) as f:
        image = {canonical(line.split("==")[0]) for line in f if "==" in line}
    wheels = {canonical(r.split("==")[0]) for r in imports_tool("requirements").split()}
    return image | wheels | PROVIDED


@pytest.mark.slow
def test_gpu_entry_points_load_only_what_the_gpu_machine_has(allowed):
    report = json.loads(imports_tool("modules"))
    loaded = {canonical(d) for dists in report.values() for d in dists}
    assert not loaded & ABSENT_ON_GPU
    assert loaded <= allowed, sorted(loaded - allowed)
    assert "mujoco==" in imports_tool("requirements")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_runbook_smoke_runs_every_stage_on_tiny(tmp_path, allowed):
    out, log = tmp_path / "out", tmp_path / "imports.jsonl"
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        OUT=str(out),
        SCRATCH=str(tmp_path / "scratch"),
        PY=sys.executable,
        RUN=f"{sys.executable} scripts/gpu_imports.py",
        VLP_IMPORT_LOG=str(log),
        # CPU-sized: C-engine physics (MJX compiles slowly on a CPU), one cheap model, no MJX rows.
        GEN_BACKEND="cpu",
        GEN_C="0",
        EXPERT_BACKEND="cpu",
        TABLE_BACKEND="cpu",
        SMOKE_MODELS="vlm",
        BENCH_ENV_ARGS="--batches 1 --steps 1 --no-mjx",
        TABLE_ARGS="--episodes 1 --num-envs 1 --execution max_steps=4 --methods expert "
        "--tasks make_line --tables execution --gifs 0",
    )
    subprocess.run(
        ["bash", "scripts/gpu_runbook.sh", "smoke"], cwd=ROOT, env=env, check=True, timeout=900,
        capture_output=True,
    )
    text = (out / "smoke.log").read_text()
    assert "imports ok" in text and "stage smoke done" in text
    ends = [line for line in text.splitlines() if "] end " in line]
    assert ends and all(": rc 0," in line for line in ends), ends
    assert "budget spent" not in text
    for name in ("gen_mjx_smoke", "train_tiny_1", "bench_env", "planner_bench", "expert_mjx"):
        run = json.loads((out / f"{name}.json").read_text())["run"]
        assert run["card"] and run["commit"] and run["command"] and run["wall_s"] >= 0, name
    assert glob.glob(str(out / "bundle_tiny_1.tgz.part*"))
    assert glob.glob(str(out / "tables" / "*"))
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    modules = {row["module"] for row in rows}
    wanted = {"envs.generate", "train", "train.export", "envs.tabletop.bench", "plan.bench", "eval"}
    assert wanted <= modules
    loaded = {canonical(d) for row in rows for d in row["distributions"]}
    assert not loaded & ABSENT_ON_GPU
    assert loaded <= allowed, sorted(loaded - allowed)


def test_cpu_stage_steps_fill_the_budget_from_the_probes_rate(tmp_path):
    """scripts/gpu_steps.py: steps of BATCH at 85% of the probe's last measured rate that fit the
    seconds given (so the cosine schedule ends inside the budget); the floor without a rate."""
    probe = tmp_path / "probe"
    probe.mkdir()

    def steps(*args):
        out = subprocess.run(
            [sys.executable, "scripts/gpu_steps.py", str(probe), *map(str, args)], cwd=ROOT,
            capture_output=True, text=True, check=True,
        )
        return int(out.stdout)

    assert steps(100, 256) == 50  # no metrics yet: the floor
    rows = [{"step": 10, "train/samples_per_s": 900.0}, {"step": 20, "train/samples_per_s": 5000.0}]
    (probe / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert steps(100, 256) == int(5000 * 0.85 * 100 / 256)  # the warm (last) window
    assert steps(0.1, 256, "--min", 7) == 7  # less than the floor fits
    runbook = open(os.path.join(ROOT, "scripts", "gpu_runbook.sh")).read()
    assert "cpu1)" in runbook and "cpu2)" in runbook
    assert 'wait "${pids[@]}"' in runbook  # a bare `wait` would also wait for the log's tee


@pytest.mark.slow
def test_cpu_stage_trains_three_groups_side_by_side_and_ships_at_most_eight_files(tmp_path):
    """The `cpu1` stage end to end on `tiny` with CPU jax: data, the three groups of models as
    parallel processes (each probed, then sized), the report, the bf16 bundle in pieces."""
    out = tmp_path / "out"
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", OUT=str(out), SCRATCH=str(tmp_path / "scratch"),
        PY=sys.executable, CPU_CONFIG="tiny", CPU_TRAIN_S="6", CPU_PROBE_STEPS="2",
        CPU_MIN_STEPS="3", CPU_GEN_ARGS="--episodes 6 --validation-episodes 2",
        # The device command's 510 s would skip the report and export on a busy 2-core machine
        # (the stage is cut at its budget by design): here the limit is the subprocess timeout.
        BUDGET="840",
        # Multiples of the CPU devices the tests fake (conftest), which the subprocesses inherit.
        CPU_VIDEO_BATCH="8", CPU_POLICY_BATCH="8",
        # The shipped judge, as the stage's default: the report trains no probe of its own.
        CPU_REPORT_ARGS="--probe results/judge.npz --clips 2",
        # The probe's held-out clips (fill's), so that the run after it reads its programs back
        # from the compile cache instead of compiling them again.
        CPU_VIDEO_ARGS="--config.lr=7e-4 --config.warmup_steps=200 --config.eval.num_clips=4",
        # One model of each of the three trainers (the smoke stage trains the VLM's).
        CPU1_GROUPS="video -- goal_policy -- lang_policy_short",
        CPU_CURVE_POINTS="2", CPU_CURVE_ARGS="--clips 4",
    )
    subprocess.run(
        ["bash", "scripts/gpu_runbook.sh", "cpu1"], cwd=ROOT, env=env, check=True, timeout=900,
        capture_output=True,
    )
    files = sorted(p.name for p in out.iterdir())
    assert len(files) <= 8, files  # what one device command may bring back
    text = (out / "cpu1.log").read_text()
    assert "stage cpu1 done" in text and "budget spent" not in text
    for model in ("video", "goal_policy", "lang_policy_short"):
        assert f"train {model}: " in text and f"end {model}: rc 0," in text, text
    report = json.loads((out / "train_report_cpu_gpu_1.json").read_text())
    assert set(report["models"]) >= {"video", "goal_policy", "lang_policy_short"}
    assert glob.glob(str(out / "bundle_cpu_gpu_1.tgz.part*"))
    curve = json.loads((out / "video_curve_gpu_1.json").read_text())  # the kept checkpoints
    assert len(curve["points"]) >= 2 and "copy_block_error_m" in curve["baselines"]
    assert (out / "video_curve_gpu_1.png").stat().st_size > 0


@pytest.mark.slow
def test_cpu_tables_stage_runs_the_tables_on_the_carried_bundle(tmp_path):
    """The `cpu3` stage on the shipped bundles/cpu at a tiny budget: its table comes back stamped
    with the card (here the CPU), command and commit."""
    out = tmp_path / "out"
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", OUT=str(out), SCRATCH=str(tmp_path / "scratch"),
        PY=sys.executable,
        CPU_TABLE_ARGS="--episodes 1 --num-envs 1 --execution max_steps=2 --methods expert noop "
        "--tasks make_line --tables execution --gifs 0",
    )
    subprocess.run(
        ["bash", "scripts/gpu_runbook.sh", "cpu3"], cwd=ROOT, env=env, check=True, timeout=600,
        capture_output=True,
    )
    assert "stage cpu3 done" in (out / "cpu3.log").read_text()
    table = json.loads((out / "tables" / "execution.json").read_text())
    assert table["run"]["card"] and table["run"]["stage"] == "cpu3/tables", table["run"]
    assert "--workdir bundles/cpu" in table["run"]["command"]
