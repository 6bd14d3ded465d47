"""The `detect` step (mapper.detect.run_detection): files, their format, the summary."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from landmarks.options import DetectorOptions
from mapper.detect import (box_iou, box_repeatability, read_detections, read_tracks, run_detection)
from mapper.errors import InputError
from mapper.traversal import TraversalOptions, open_traversal
from tests.synthetic import render_posters


def check_output(out: Path, traversal, summary, overlays: bool) -> list[dict]:
    lines = (out / "detections.jsonl").read_text().splitlines()
    assert len(lines) == len(traversal.frames)
    records = [json.loads(line) for line in lines]
    assert records == read_detections(out)
    for i, (record, frame) in enumerate(zip(records, traversal.frames)):
        assert list(record) == ["frame", "index", "detected", "points", "boxes"]
        assert record["frame"] == frame.name and record["index"] == i
        assert record["detected"] is (i % 5 == 0)
        assert isinstance(record["points"], int) and record["points"] >= 0
        for box in record["boxes"]:
            x0, y0, x1, y1 = box
            assert -0.5 <= x0 < x1 <= traversal.width - 0.5 and -0.5 <= y0 < y1 <= traversal.height - 0.5
            assert x1 - x0 >= 7 and y1 - y0 >= 7
    # Tracks: same points as the summary, per frame, with ids.
    tracks = read_tracks(out)
    assert list(tracks) == traversal.names()
    for name, detection, record in zip(tracks, summary.detections, records):
        assert len(tracks[name]) == record["points"]
        np.testing.assert_array_equal(tracks[name].ids, detection.points.ids)
        np.testing.assert_allclose(tracks[name].xy, detection.points.xy)
    assert summary.points_by_frame().keys() == tracks.keys()
    sheet = cv2.imread(str(out / "detections_contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] >= traversal.width
    if overlays:
        assert len(list((out / "overlays").glob("*.jpg"))) == len(traversal.frames)
    else:
        assert not (out / "overlays").exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]  # temporary files renamed into place
    return records


def test_run_detection_on_rendered_frames(tmp_path):
    sequence = render_posters(n_frames=12)
    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    for i, frame in enumerate(sequence.frames):
        cv2.imwrite(str(frames_dir / f"{i:04d}.png"), frame)
    traversal = open_traversal(frames_dir)
    summary = run_detection(traversal, tmp_path / "out", DetectorOptions(), overlays=True, progress=False)
    records = check_output(tmp_path / "out", traversal, summary, overlays=True)
    assert summary.frames == 12 and summary.detection_frames == 3
    assert summary.boxes == sum(len(r["boxes"]) for r in records) and summary.mean_boxes_per_frame >= 1.5
    assert summary.repeatability is not None and summary.repeatability > 0.8  # two still-ish posters
    assert summary.frames_per_second > 0
    text = summary.format_summary()
    assert "frames/s" in text and "repeatability" in text and "12 frames" in text
    again = run_detection(traversal, tmp_path / "out", DetectorOptions(), progress=False)  # overwrite, no overlays
    assert read_detections(tmp_path / "out") == records and again.boxes == summary.boxes


def test_run_detection_on_hololens(tmp_path, hololens_dir):  # skipped with a reason when the data is absent
    traversal = open_traversal(hololens_dir / "images", TraversalOptions(max_frames=30))
    summary = run_detection(traversal, tmp_path, overlays=False, progress=False)
    records = check_output(tmp_path, traversal, summary, overlays=False)
    assert records[0]["frame"] == "00003.jpg"
    assert summary.mean_points_per_frame > 100 and summary.boxes > 0


def test_run_detection_on_the_shipped_sample(tmp_path, sample_dir):
    traversal = open_traversal(sample_dir / "images", TraversalOptions(max_frames=12))
    summary = run_detection(traversal, tmp_path, overlays=True, progress=False)
    check_output(tmp_path, traversal, summary, overlays=True)
    assert summary.frames == 12 and summary.detection_frames == 3 and summary.boxes > 0


def test_run_detection_refuses_bad_input(tmp_path):
    frames_dir = tmp_path / "tiny"
    frames_dir.mkdir()
    cv2.imwrite(str(frames_dir / "0.png"), np.zeros((12, 40), np.uint8))
    with pytest.raises(InputError, match="too small"):
        run_detection(open_traversal(frames_dir), tmp_path / "out", progress=False)
    cv2.imwrite(str(frames_dir / "0.png"), np.zeros((64, 64), np.uint8))
    with pytest.raises(InputError, match="detection_interval"):
        run_detection(open_traversal(frames_dir), tmp_path / "out", DetectorOptions(detection_interval=0),
                      progress=False)
    with pytest.raises(InputError, match="run `lmap detect`"):
        read_tracks(tmp_path / "nothing")


def test_iou_and_repeatability():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(1 / 3)
    assert box_iou((0, 0, 10, 10), (10, 0, 20, 10)) == 0.0
    frames = [[(0, 0, 10, 10), (50, 50, 60, 60)], [(1, 0, 11, 10)], [(40, 0, 50, 10)]]
    # frame 0: first box repeated (IoU 0.82), second not; frame 1: its box is gone in frame 2; frame 2 not compared.
    assert box_repeatability(frames) == (1, 3)
    assert box_repeatability([[(0, 0, 10, 10)], [(0, 0, 10, 20)]]) == (1, 1)  # IoU 0.5 counts
