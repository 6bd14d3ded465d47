"""``lmap evaluate`` lists each gross error (its error in m and deg, what the result said) and each failure (its
reason) by query, in the text output and in --json."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mapper.cli import main
from mapper.evaluate import evaluate_localization


def pose(x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    angle = np.radians(yaw_deg)
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    world_from_cam[0, 3] = x
    return world_from_cam


def localized(name: str, world_from_cam: np.ndarray, **fields) -> dict:
    return {"image": name, "localized": True, "world_from_cam": world_from_cam.reshape(-1).tolist(),
            "landmarks": [3, 7], "inliers": 42, "time_ms": 50.0, "reason": None, **fields}


def failed(name: str, reason, **fields) -> dict:
    return {"image": name, "localized": False, "world_from_cam": None, "landmarks": [], "inliers": 0,
            "time_ms": 40.0, "reason": reason, **fields}


@pytest.fixture
def files(tmp_path):
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg", "f.jpg"]
    (tmp_path / "gt.txt").write_text("".join(name + " " + " ".join(f"{v:g}" for v in pose(i).reshape(-1)) + "\n"
                                             for i, name in enumerate(names)))
    records = [localized("a.jpg", pose(0.0)),  # exact
               localized("b.jpg", pose(1.0 + 1.2), method="tracked"),  # 1.2 m off: gross
               failed("c.jpg", "too few PnP inliers (12 < 20)"),
               localized("d.jpg", pose(3.0, yaw_deg=25.0)),  # 25 deg off: gross
               failed("e.jpg", None, method="global", tracking_lost="12 tracked points (< 20)"),  # no reason
               localized("f.jpg", pose(5.1))]  # 0.1 m: not gross
    records[2]["reason"] += "\nsecond line\x1b[31m"  # a results file is input: its text is shown on one line
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return tmp_path


def test_gross_errors_and_failures_are_listed_by_query(files):
    evaluation = evaluate_localization(files / "results.jsonl", files / "gt.txt")
    assert evaluation.gross_errors == 2 and evaluation.failures == 2
    assert [q["image"] for q in evaluation.gross_error_queries] == ["b.jpg", "d.jpg"]
    tracked, turned = evaluation.gross_error_queries
    assert tracked["translation_m"] == pytest.approx(1.2) and tracked["rotation_deg"] == pytest.approx(0, abs=1e-6)
    assert tracked["method"] == "tracked" and tracked["inliers"] == 42 and tracked["landmarks"] == [3, 7]
    assert turned["translation_m"] == pytest.approx(0) and turned["rotation_deg"] == pytest.approx(25)
    assert "method" not in turned
    assert evaluation.failed_queries == [
        {"image": "c.jpg", "reason": "too few PnP inliers (12 < 20) second line [31m"},
        {"image": "e.jpg", "reason": "no reason given in the results file", "method": "global",
         "tracking_lost": "12 tracked points (< 20)"}]


def test_the_cli_prints_them_in_text_and_json(files):
    runner = CliRunner()
    text = runner.invoke(main, ["evaluate", str(files / "results.jsonl"), "--gt", str(files / "gt.txt")])
    assert text.exit_code == 0, text.output
    lines = text.output.splitlines()
    start = lines.index("gross errors by query (2):")
    assert lines[start + 1].split() == ["b.jpg", "1.200", "m", "0.00", "deg", "(42", "inliers;", "landmarks", "3,",
                                        "7;", "tracked)"]
    assert lines[start + 2].split()[:5] == ["d.jpg", "0.000", "m", "25.00", "deg"]
    assert lines[start + 3] == "failures by query (2):"
    assert lines[start + 4].split(None, 1) == ["c.jpg", "too few PnP inliers (12 < 20) second line [31m"]
    assert lines[start + 5].split(None, 1) == [
        "e.jpg", "global: no reason given in the results file (tracking lost: 12 tracked points (< 20))"]
    assert len(lines) == start + 6
    as_json = runner.invoke(main, ["evaluate", str(files / "results.jsonl"), "--gt", str(files / "gt.txt"), "--json"])
    figures = json.loads(as_json.output)
    assert [(q["image"], round(q["translation_m"], 3), round(q["rotation_deg"], 2))
            for q in figures["gross_error_queries"]] == [("b.jpg", 1.2, 0.0), ("d.jpg", 0.0, 25.0)]
    assert [(q["image"], q["reason"][:19]) for q in figures["failed_queries"]] == [
        ("c.jpg", "too few PnP inliers"), ("e.jpg", "no reason given in ")]


def test_nothing_to_list_prints_no_list(files):
    records = [json.loads(line) for line in (files / "results.jsonl").read_text().splitlines()]
    (files / "good.jsonl").write_text(json.dumps(records[0]) + "\n" + json.dumps(records[5]) + "\n")
    text = CliRunner().invoke(main, ["evaluate", str(files / "good.jsonl"), "--gt", str(files / "gt.txt")])
    assert text.exit_code == 0 and "by query" not in text.output
    assert "gross errors            0" in text.output
