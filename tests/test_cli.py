"""The command lines as a user meets them: expected errors are one line, concurrent runs keep
each other's results. Each case runs the real `python -m ...` process."""

import json
import os
import subprocess
import sys

import pytest

# Every case starts a Python process (about 2 s of imports each): the slow tier.
pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT}


def cli(*argv, timeout=300):
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=timeout)


def assert_one_line_error(proc, prog, message):
    assert proc.returncode == 1, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert lines == [lines[0]] and lines[0].startswith(f"python -m {prog}: error: "), lines
    assert message in lines[0]


def test_generate_refuses_to_overwrite_what_is_not_a_dataset(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "thesis.tex").write_text("years of work")
    proc = cli("envs.generate", "--out", str(src), "--overwrite")
    assert_one_line_error(proc, "envs.generate", "neither an empty directory nor a complete")
    assert (src / "thesis.tex").read_text() == "years of work"
    assert "Failed to import warp" not in proc.stdout


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--config", "huge"], "unknown config 'huge'"),
])
def test_generate_argument_errors_are_one_line(tmp_path, argv, message):
    assert_one_line_error(cli("envs.generate", "--out", str(tmp_path / "d"), *argv),
                          "envs.generate", message)


def test_generate_into_an_unwritable_place_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    proc = cli("envs.generate", "--out", str(tmp_path / "file" / "d"), "--episodes", "1")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("python -m envs.generate: error: ")


def test_train_checks_num_steps_before_the_dataset(tmp_path):
    proc = cli("train", "--model", "vlm", "--config", "tiny", "--workdir", str(tmp_path / "w"),
               "--data", str(tmp_path / "absent"), "--config.num_steps=0")
    assert_one_line_error(proc, "train", "config.num_steps must be a positive int, got 0")
    assert not os.path.exists(tmp_path / "absent")  # no dataset was generated first


# Merges 40 entries into argv[1]'s summary, after a "go" line on stdin.
MERGER = """
import sys
from train.__main__ import merge_summary
print("ready", flush=True)
sys.stdin.readline()
for i in range(40):
    merge_summary(sys.argv[1], f"{sys.argv[2]}{i}", {"i": i})
"""


def test_concurrent_trainings_keep_each_others_summary_entries(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", MERGER, str(tmp_path), tag], cwd=ROOT,
                              env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for tag in ("video", "vlm")]
    for proc in procs:
        assert proc.stdout.readline().strip() == "ready"
    for proc in procs:
        proc.stdin.write("go\n")
        proc.stdin.flush()
    for proc in procs:
        proc.stdin.close()
        assert proc.wait(timeout=120) == 0
    with open(tmp_path / "train_summary.json") as f:
        summary = json.load(f)
    assert sorted(summary) == sorted(f"{tag}{i}" for tag in ("video", "vlm") for i in range(40))


def test_a_torn_summary_is_set_aside_not_fatal(tmp_path, capsys):
    from train.__main__ import SUMMARY, merge_summary

    (tmp_path / SUMMARY).write_text('{"video": {"held_out": {"psnr": 1')
    assert merge_summary(str(tmp_path), "vlm", {"steps": 1}) == {"vlm": {"steps": 1}}
    assert (tmp_path / f"{SUMMARY}.corrupt").read_text().startswith('{"video"')
    assert capsys.readouterr().err.count("unreadable") == 1


@pytest.mark.parametrize("argv, message", [
    (["eval.demo", "--bundle", "{tmp}/absent"], "no bundle at"),
    (["eval.train_report", "--workdir", "{tmp}/absent"], "train_summary.json: train first"),
    (["eval.judge", "--out", "{tmp}/j.npz", "--image-shape", "24by40"], "--image-shape must be"),
    (["envs.tabletop.measure_expert", "--out", "{tmp}/e.json", "--config.max_step=3"],
     "no key 'max_step'"),
    (["plan", "--stand-in", "--reset-seed", "0", "--goal", "g", "--out", "{tmp}/p",
      "--config", "cpu", "--config.beam=3"], "no key 'beam'"),
    (["eval", "--random-models", "--out", "{tmp}/e", "--config", "tiny"], "no 'tables' section"),
    (["eval.tabletop", "--random-models", "--out", "{tmp}/e", "--config", "aloha_cpu"],
     "its table is `python -m eval.aloha --config aloha_cpu`"),
])
def test_the_demo_report_and_judge_errors_are_one_line(tmp_path, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert_one_line_error(cli(*argv), argv[0], message)
    assert not os.listdir(tmp_path)  # nothing written
