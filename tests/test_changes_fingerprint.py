"""The change judgement's options (BuildOptions.changes, issue 15) are part of the landmark step's fingerprint: a
build into the same OUT with one ChangeOptions field changed runs the landmark step again (and only the steps
after it) and judges with the new value; the same options again reuse it; a value out of range is an InputError. Real builds of the sample's first frames
(as tests/test_resume.py's, a few seconds each)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mapper import build as build_module
from mapper.build import BuildOptions, build
from mapper.errors import InputError
from mapper.sfm import SfmOptions

FRAMES = 8
SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "hololens-000"


def sample_options() -> BuildOptions:
    options = BuildOptions(calibration=str(SAMPLE / "K.txt"), align_to=str(SAMPLE / "poses.txt"), progress=False,
                           sfm=SfmOptions(max_num_features=1024))
    options.traversal.max_frames = FRAMES
    return options


def step_status(out: Path) -> dict[str, str]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {s["step"]: s["status"] for s in manifest["steps"] if s["fingerprint"]}


def test_a_changed_change_option_runs_the_landmark_step_again(tmp_path, monkeypatch):
    walk = tmp_path / "walk"
    walk.mkdir()
    for path in sorted((SAMPLE / "images").iterdir())[:FRAMES]:
        (walk / path.name).symlink_to(path)
    judged_with = []
    real = build_module.build_landmarks

    def recording(*args, **kwargs):  # the real step; what it was asked to judge with is kept
        judged_with.append(kwargs.get("change_options"))
        return real(*args, **kwargs)

    monkeypatch.setattr(build_module, "build_landmarks", recording)
    out = tmp_path / "out"
    build(walk, out, sample_options())
    assert set(step_status(out).values()) == {"ran"} and judged_with[-1].min_expected == 3

    build(walk, out, sample_options())  # nothing changed: every step reused
    assert set(step_status(out).values()) == {"reused"} and len(judged_with) == 1

    options = sample_options()
    options.changes.min_expected = 4
    build(walk, out, options)
    status = step_status(out)
    order = list(status)
    before = order[:order.index("landmarks_and_map")]
    assert before and {status[s] for s in before} == {"reused"}
    assert status["landmarks_and_map"] == "ran" and len(judged_with) == 2 and judged_with[-1].min_expected == 4
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["changes"]["min_expected"] == 4  # kept with the build (an extend reads it back)


def test_a_change_option_out_of_range_is_an_input_error_before_any_work(tmp_path):
    options = sample_options()
    options.changes.min_expected = 0
    with pytest.raises(InputError, match="ChangeOptions.min_expected = 0 is out of range"):
        build(SAMPLE / "images", tmp_path / "out", options)
    assert not any(tmp_path.iterdir())


def test_a_changed_change_option_reruns_the_landmark_step_of_a_site_build(tmp_path, monkeypatch):
    """Two walks (the sample's first frames, overlapping): the site's landmark step is judged with the build's
    change options and runs again, alone, when one changes; the map records the new value."""
    from export.topomap import read_map
    from mapper.build import WalkSpec

    for label, frames in (("A", range(0, 10)), ("B", range(5, 15))):
        (tmp_path / label).mkdir()
        for path in [sorted((SAMPLE / "images").iterdir())[i] for i in frames]:
            (tmp_path / label / path.name).symlink_to(path)
    walks = [WalkSpec(label=label, path=str(tmp_path / label), calibration=str(SAMPLE / "K.txt")) for label in "AB"]
    judged_with = []
    real = build_module.build_landmarks

    def recording(*args, **kwargs):
        judged_with.append(kwargs.get("change_options"))
        return real(*args, **kwargs)

    monkeypatch.setattr(build_module, "build_landmarks", recording)

    def options(min_found: int) -> BuildOptions:
        chosen = BuildOptions(align_to=str(SAMPLE / "poses.txt"), progress=False, sfm=SfmOptions(max_num_features=1024))
        chosen.changes.min_found = min_found
        return chosen

    out = tmp_path / "out"
    build(None, out, options(2), walks=walks)
    assert judged_with[-1].min_found == 2
    build(None, out, options(3), walks=walks)
    status = step_status(out)
    assert status["landmarks_and_map"] == "ran" and judged_with[-1].min_found == 3
    assert {s for s, v in status.items() if v == "ran"} <= {"landmarks_and_map", "write_outputs"}, status
    assert read_map(out / "map.lmap").build_options["changes"]["min_found"] == 3
