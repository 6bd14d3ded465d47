"""`lmap extend` takes the earlier build's options from its manifest: they must come back exactly as they were
(else the earlier walks' steps would not be reused), and a manifest that is not this lmap's is refused clearly."""

from __future__ import annotations

import json

import pytest

from mapper.build import BuildOptions, WalkSpec, options_dict
from mapper.errors import InputError
from mapper.extend import load_earlier, options_from_dict
from mapper.traversal import FrameRange, TraversalOptions


def test_build_options_come_back_from_the_manifest_unchanged():
    default = BuildOptions()
    assert options_from_dict(BuildOptions, json.loads(json.dumps(options_dict(default)))) == default
    changed = BuildOptions(traversal=TraversalOptions(frames=FrameRange(3, 150), every=2), calibration="K.txt")
    changed.sfm.seed, changed.sfm.retrieval.num_neighbors = 7, 3
    changed.keyframes.max_gap, changed.landmarks.cluster_eps = 5, 2.5
    assert options_from_dict(BuildOptions, json.loads(json.dumps(options_dict(changed)))) == changed


def test_walk_specs_come_back_unchanged():
    spec = WalkSpec(label="A", path="/data/A", traversal=TraversalOptions(frames=FrameRange(None, 40), max_frames=9),
                    calibration="K.txt", align_to="poses.txt")
    assert options_from_dict(WalkSpec, json.loads(json.dumps(spec.to_dict()))) == spec


def test_unknown_options_are_refused():
    data = options_dict(BuildOptions())
    data["sfm"]["warp_drive"] = True
    with pytest.raises(ValueError, match="warp_drive"):
        options_from_dict(BuildOptions, data)


def test_a_folder_that_is_not_a_build_cannot_be_extended(tmp_path):
    with pytest.raises(InputError, match="not a finished lmap build"):
        load_earlier(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"tool": "landmark-mapper", "status": "ok",
                                                        "options": {}}))
    with pytest.raises(InputError, match="before builds kept their steps"):
        load_earlier(tmp_path)


def fake_build(folder, walks: list[dict]):
    """A folder that looks like a finished build up to its walks (a real map file, a manifest), for load_earlier."""
    from export.topomap import write_map
    from tests.mapdata import make_landmark_map

    (folder / "sparse").mkdir(parents=True)
    write_map(make_landmark_map(seed=3), folder / "map.lmap")
    manifest = {"tool": "landmark-mapper", "status": "ok", "build_id": "b1", "steps": [], "units": "unscaled",
                "options": options_dict(BuildOptions()), "walks": walks}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_a_manifest_label_that_leaves_the_build_is_refused(tmp_path):
    spec = WalkSpec(label="../../evil", path=str(tmp_path / "A")).to_dict()
    fake_build(tmp_path / "out", [{"label": "../../evil", "component": 0, "input": spec}])
    with pytest.raises(InputError, match="cannot be extended.*label"):
        load_earlier(tmp_path / "out")


def test_a_damaged_option_in_the_manifest_is_refused_before_any_work(tmp_path):
    folder = fake_build(tmp_path / "out", [])
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["options"]["sfm"]["seed"] = "abc"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="seed must be int"):
        load_earlier(folder)


def test_change_options_out_of_range_in_the_manifest_are_the_earlier_builds_fault(tmp_path):
    folder = fake_build(tmp_path / "out", [])
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["options"]["changes"]["min_expected"] = 0
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="cannot be extended: its manifest's change options are out of range "
                                         ".*min_expected"):
        load_earlier(folder)


def test_extend_into_out_through_a_symlinked_parent_is_refused(tmp_path):
    from click.testing import CliRunner

    from mapper.cli import main

    (tmp_path / "site" / "out").mkdir(parents=True)
    (tmp_path / "walk").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "site", target_is_directory=True)
    result = CliRunner().invoke(main, ["extend", str(tmp_path / "site" / "out"), str(tmp_path / "walk"),
                                       "-o", str(tmp_path / "alias" / "out")])
    assert result.exit_code == 2 and "OUT itself" in result.output
