"""eval.video_curve's pieces: the named block, the extrapolation to the baseline, the chart."""

import json
import math

import pytest
from PIL import Image

from envs.tabletop import constants as C
from eval import video_curve as VC


def test_named_block_is_the_first_block_the_instruction_names():
    red_moon, blue_cube = C.BLOCK_NAMES.index("red moon"), C.BLOCK_NAMES.index("blue cube")
    assert VC.named_block("push the red moon next to the blue cube") == red_moon
    assert VC.named_block("slide blue cube toward the red moon") == blue_cube
    assert VC.named_block("group the blocks by color") == -1


def _points(values, start=1000):
    return [{"clips_seen": start * 2 ** i, "block_error_m": v} for i, v in enumerate(values)]


def test_extrapolation_meets_the_baseline_where_the_log_line_does():
    # error = 0.10 - 0.01 * log10(clips / 1000): meets 0.05 at 10**5 * 1000 clips.
    pts = [{"clips_seen": 1000 * 10 ** (i / 2), "block_error_m": 0.10 - 0.005 * i}
           for i in range(6)]
    out = VC.extrapolate(pts, "block_error_m", 0.05, higher=False)
    assert out["status"] == "extrapolated"
    assert math.isclose(out["clips_to_cross"], 1e8, rel_tol=1e-6)
    assert math.isclose(out["slope_per_decade"], -0.01, rel_tol=1e-6)


def test_extrapolation_says_when_it_has_crossed_stalled_or_too_little():
    crossed = VC.extrapolate(_points([0.09, 0.07, 0.04, 0.03]), "block_error_m", 0.05, False)
    assert crossed == {"status": "beats the baseline", "first_clips_seen": 4000}
    flat = VC.extrapolate(_points([0.09, 0.08, 0.08, 0.09, 0.09]), "block_error_m", 0.05, False)
    assert flat["status"] == "not improving over the last points"
    assert VC.extrapolate(_points([0.09, 0.08]), "block_error_m", 0.05, False)["status"] == (
        "too few points")
    assert VC.extrapolate([], "psnr", 30.0, True) == {"status": "no points"}
    # Higher is better: PSNR rising toward the copy baseline.
    psnr = [{"clips_seen": 10 ** i, "psnr": 20.0 + i} for i in range(3, 7)]
    out = VC.extrapolate(psnr, "psnr", 30.0, higher=True)
    assert out["status"] == "extrapolated" and out["clips_to_cross"] == pytest.approx(1e10)


def test_chart_draws_one_panel_per_measure_with_a_baseline(tmp_path):
    points = [dict(clips_seen=c, block_error_m=0.08 - 0.005 * i, named_block_error_m=0.1,
                   psnr=25.0 + i, ssim=0.8) for i, c in enumerate((1e3, 4e3, 1.6e4))]
    report = dict(points=points, workdir="w", model="video", clips=8, seed=0, judge="j",
                  device="cpu", baselines=dict(copy_block_error_m=0.05, copy_psnr=30.0))
    path = VC.chart(str(tmp_path / "curve.png"), report)
    img = Image.open(path)
    assert img.size[0] == 760 and img.size[1] > 2 * 220  # two panels: the measures with a baseline
    colors = {c for _, c in img.getcolors(maxcolors=1 << 16)}
    assert len(colors) > 2  # lines drawn, not a blank canvas


def test_ablation_rows_parse_and_bad_rows_are_refused_in_one_line():
    from eval import video_ablations as VA

    assert VA.parse_row("as trained:") == ("as trained", {})
    assert VA.parse_row("g4:guidance=4,residual_threshold=0.5") == (
        "g4", {"guidance": 4.0, "residual_threshold": 0.5})
    assert VA.parse_row("steps:sample_steps=16") == ("steps", {"sample_steps": 16})
    assert all(VA.parse_row(r) for r in VA.DEFAULT_ROWS)
    for bad, message in (("no colon", "NAME:KEY=VALUE"), ("x:lr=1", "KEY one of"),
                         ("x:guidance=big", "guidance must be a float"),
                         ("x:sample_steps=0", "must be positive")):
        with pytest.raises(ValueError, match=message):
            VA.parse_row(bad)


def _curve(points, copy_block=0.023, **extra):
    return {
        "points": [dict(step=s, clips_seen=256 * s, block_error_m=b, named_block_error_m=0.09,
                        psnr=26.0, ssim=0.8) for s, b in points],
        "baselines": dict(copy_block_error_m=copy_block, copy_named_block_error_m=0.09,
                          copy_psnr=30.7, copy_ssim=0.87, judge_error_on_true_frames_m=0.009),
        "run": {"command": "train --model video --config cpu --config.model.guidance=1.0"},
        **extra,
    }


def test_curve_table_names_the_best_point_and_the_last_when_the_run_got_worse(tmp_path):
    from eval import curve_table

    worse = _curve([(100, 0.04), (200, 0.026), (300, 0.035)], episodes=1000, sharing="2 runs")
    better = _curve([(100, 0.04), (200, 0.03)])
    rows = curve_table.rows({"worse": worse, "better": better})
    assert [r[4] for r in rows] == ["best", "last", "best"]  # no "last" row when best is last
    assert rows[0][5].startswith("51k") and rows[0][6] == "2.60" and rows[1][6] == "3.50"
    assert rows[0][1] == "--config.model.guidance=1.0" and rows[0][2] == "1000"
    for path, c in (("worse.json", worse), ("better.json", better)):
        (tmp_path / path).write_text(json.dumps(c))
    out = tmp_path / "t.md"
    text = curve_table.main([str(tmp_path / "worse.json"), str(tmp_path / "better.json"),
                             "--out", str(out)])
    assert "copy the first frame: block error 2.30 cm" in text and "- worse: 2 runs" in text
    assert out.read_text().startswith("Command: `python -m eval.curve_table")
    with pytest.raises(ValueError, match="no measured points"):
        curve_table.rows({"empty": _curve([])})
    # A variant config laid over the experiment is named beside the key overrides.
    command = ("train --model video --config cpu --config configs/variant_video_moving_cpu.py "
               "--config.model.moving_weight=3.0")
    assert curve_table._recipe(command) == (
        "variant_video_moving_cpu.py --config.model.moving_weight=3.0")
    assert curve_table._recipe("train --model video --config cpu") == "as configured"
