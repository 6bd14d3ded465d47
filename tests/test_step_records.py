"""Step records are trusted only for paths inside their step's folder: a damaged or hostile record that names the
folder itself, a parent or an absolute path is not a record (mapper.steps.read_record), so nothing it lists is
removed or kept."""

import json

from mapper.steps import read_record
from tests.test_resume import run_pair


def test_a_record_naming_its_folder_a_parent_or_an_absolute_path_removes_nothing_outside_its_outputs(tmp_path):
    staging, source, outside = tmp_path / "staging", tmp_path / "input.txt", tmp_path / "outside.txt"
    staging.mkdir()
    source.write_text("abc")
    outside.write_text("the user's")
    (staging / ".lmap-out").write_text("marker")
    calls: list = []
    run_pair(staging, source, False, calls)
    record_path = staging / "steps" / "sum.json"
    for k, hostile in enumerate((".", "./", "../outside.txt", str(outside), "a\0b")):
        stored = json.loads(record_path.read_text())
        stored["outputs"] = ["sum.txt", hostile]
        record_path.write_text(json.dumps(stored))
        assert read_record(record_path) is None, hostile
        run_pair(staging, source, k % 2 == 0, calls)  # another option: both steps run again
        assert outside.read_text() == "the user's"
        assert (staging / ".lmap-out").read_text() == "marker"  # "." would have removed the whole folder
        assert (staging / "walks" / "w" / "out.txt").is_file() and (staging / "sum.txt").is_file()
        assert read_record(record_path) is not None
