"""A step's CPU seconds in the manifest's "steps" entries (issue 13's cost growth on a loaded machine): this
process's own and those of the child processes it waited for (the segment workers)."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

from mapper.steps import Step, StepRunner


def burn(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_cpu_seconds_count_the_step_and_its_child_processes(tmp_path):
    def run(options, _inputs, out: Path) -> dict:
        if options["child"]:
            child = multiprocessing.get_context("spawn").Process(target=burn, args=(0.3,))
            child.start()
            child.join()
        (out / "done.txt").write_text("x")
        return {}

    def sleeping(_options, _inputs, out: Path) -> dict:
        time.sleep(0.3)
        (out / "slept.txt").write_text("x")
        return {}

    runner = StepRunner(tmp_path / "staging", versions={"lmap": "test"})
    (tmp_path / "staging").mkdir()
    runner.begin()
    runner.run(Step(name="child", out_dir=tmp_path / "staging", run=run, options={"child": True},
                    outputs=("done.txt",)))
    runner.run(Step(name="sleep", out_dir=tmp_path / "staging", run=sleeping, outputs=("slept.txt",)))
    runner.call("read", lambda: (burn(0.2), {}))
    child, sleep, read = runner.entries
    assert child["cpu_seconds"] >= 0.25  # the child's burn, counted once it was waited for
    assert sleep["cpu_seconds"] < 0.1 < sleep["seconds"]  # waiting is not CPU
    assert read["cpu_seconds"] >= 0.15
