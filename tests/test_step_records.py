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


def test_an_output_that_moved_to_an_earlier_step_is_not_removed_by_the_later_steps_stale_record(tmp_path):
    """A build without priors writes sparse/ in its last step; a re-run with priors writes it in the alignment step
    before: the last step's earlier record (listing sparse/) must not remove the alignment's fresh sparse/."""
    from mapper.steps import Step, StepRunner

    staging = tmp_path / "staging"
    staging.mkdir()

    def align(_options, _inputs, out):
        (out / "sparse").mkdir()
        (out / "sparse" / "model.txt").write_text("aligned")
        return {}

    def write(aligned, inputs, out):
        (out / "keyframes.txt").write_text("k")
        if not aligned:
            (out / "sparse").mkdir()
            (out / "sparse" / "model.txt").write_text("unscaled")
        return {"model": (out / "sparse" / "model.txt").read_text()}

    for aligned in (False, True):
        runner = StepRunner(staging, versions={"lmap": "test"})
        runner.begin()
        after: tuple[str, ...] = ()
        if aligned:
            runner.run(Step(name="alignment", out_dir=staging, run=align, outputs=("sparse",)))
            after = ("alignment",)
        record = runner.run(Step(name="write_outputs", out_dir=staging, run=write, options=aligned, after=after,
                                 outputs=("keyframes.txt",) + (() if aligned else ("sparse",))))
        runner.finish()
        assert record["model"] == ("aligned" if aligned else "unscaled")
    assert (staging / "sparse" / "model.txt").read_text() == "aligned"
