"""The localization benchmark's pure helpers: the protocols' frame splits, p90, the text table, the ablation's rows."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_localize as bench  # noqa: E402

from mapper.localize import LocalizeOptions  # noqa: E402


def test_return_split_is_the_issues_frames():
    names = [f"{n:05d}.jpg" for n in range(3, 299)]  # hololens-000's 296 frames
    map_names, query_names = bench.split_frames(names, bench.PROTOCOLS["return"])
    assert (map_names[0], map_names[-1], len(map_names)) == ("00003.jpg", "00150.jpg", 148)
    assert (query_names[0], query_names[-1], len(query_names)) == ("00160.jpg", "00206.jpg", 47)


@pytest.mark.parametrize("protocol", ["mod5", "kitti"])
def test_mod5_split_puts_each_frame_on_one_side(protocol):
    names = [f"{n:06d}.jpg" for n in reversed(range(160))]  # kitti00's 160 frames, out of order
    map_names, query_names = bench.split_frames(names, bench.PROTOCOLS[protocol])
    assert query_names == [f"{n:06d}.jpg" for n in range(0, 160, 5)]
    assert len(map_names) == 128 and not set(map_names) & set(query_names)
    assert map_names == sorted(map_names)


def test_p90_interpolates_and_is_nan_without_values():
    assert bench.p90(range(1, 11)) == pytest.approx(9.1)
    assert bench.p90([7.0]) == 7.0
    assert bench.p90([]) != bench.p90([])  # nan


def test_table_aligns_columns():
    text = bench.format_table(["method", "ms"], [["single", 93], ["sequence", "8"]])
    lines = text.split("\n")
    assert lines[0] == "method    ms"
    assert lines[1] == "--------  --"
    assert lines[2] == "single    93"
    assert lines[3] == "sequence   8"


def test_ablation_is_cumulative_and_ends_with_the_defaults():
    fields = {f.name for f in dataclasses.fields(LocalizeOptions)}
    for _, against, changes in bench.ABLATION:
        assert set(changes) <= fields and against in ("full", "landmarks")
    assert bench.ABLATION[-1][2] == {} and bench.ABLATION[-1][1] == "landmarks"
    landmark_rows = [LocalizeOptions(**changes) for _, against, changes in bench.ABLATION if against == "landmarks"]
    # Each row turns on what the one before it had off, and turns nothing off.
    checks = [(o.min_landmarks > 0, o.single_landmark_min_inliers < bench.NEVER, o.height_check,
               o.box_vote_weight > 1) for o in landmark_rows]
    on = [sum(c[i] for i in (0, 2, 3)) + (c[0] and c[1]) for c in checks]  # the lone rule only with min_landmarks
    assert on == sorted(on) and on[0] == 0 and on[-1] == 4 and len(set(on)) == len(on)


def test_targets_say_which_figure_misses():
    run = {"recall": {bench.WITHIN: 0.75}, "gross_errors": 1, "median_ms": 80.0, "median_cpu_ms": 25.0,
           "p90_ms": 120.0, "p90_cpu_ms": 40.0}
    lines = bench.target_lines({"return": {"methods": {"sequence": run}}})
    assert lines[0] == ("return sequence: within 75.0 % (>= 70 %: yes), gross 1 (0: no), median 80 ms wall / "
                        "25 ms CPU (<= 30: no / yes), p90 120 / 40 ms")
    assert lines[1] == "mod5 single: not measured"
