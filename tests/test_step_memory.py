"""A step's peak memory in the manifest's "steps" entries (issue 13's bounded memory): the RSS high-water mark of
the process the step ran in, reset at every step's start, and the sampled peak of its child processes."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import numpy as np
import pytest

from mapper.cluster import SerialExecutor
from mapper.steps import Step, StepRunner, measure_memory

MB = 2**20


def allocate(megabytes: int, hold_seconds: float = 0.0) -> int:
    block = np.ones(megabytes * MB // 8)  # np.ones writes every page: resident, not just reserved
    time.sleep(hold_seconds)
    return int(block[-1])


def big_step(options, _inputs, out: Path) -> dict:
    allocate(options["megabytes"])
    (out / "big.txt").write_text("x")
    return {}


def small_step(_options, _inputs, out: Path) -> dict:
    (out / "small.txt").write_text("x")
    return {}


def child_step(options, _inputs, out: Path) -> dict:
    child = multiprocessing.get_context("spawn").Process(target=allocate, args=(options["megabytes"], 1.5))
    child.start()
    child.join()
    (out / "child.txt").write_text("x")
    return {}


def _runner(tmp_path: Path, executor=None) -> StepRunner:
    (tmp_path / "staging").mkdir()
    runner = StepRunner(tmp_path / "staging", versions={"lmap": "test"}, executor=executor)
    runner.begin()
    return runner


def test_each_step_has_its_own_peak_not_the_process_peak_so_far(tmp_path):
    runner = _runner(tmp_path)
    staging = tmp_path / "staging"
    runner.run(Step(name="big", out_dir=staging, run=big_step, options={"megabytes": 220}, outputs=("big.txt",)))
    runner.run(Step(name="small", out_dir=staging, run=small_step, outputs=("small.txt",)))
    runner.call("read", lambda: (allocate(130), {}))
    big, small, read = runner.entries
    # ru_maxrss (the process's peak for its whole life) would give the small step the big one's 200 MB
    assert big["peak_rss_mb"] >= small["peak_rss_mb"] + 200
    assert read["peak_rss_mb"] >= small["peak_rss_mb"] + 120
    assert big["peak_rss_mb"] < small["peak_rss_mb"] + 280
    assert not any("peak_rss_shared" in e or "peak_rss_since_start" in e for e in runner.entries)


def test_a_reused_step_has_no_peak(tmp_path):
    staging = tmp_path / "staging"
    runner = _runner(tmp_path)
    step = Step(name="big", out_dir=staging, run=big_step, options={"megabytes": 10}, outputs=("big.txt",))
    runner.run(step)
    again = StepRunner(staging, versions={"lmap": "test"})
    again.begin()
    again.run(step)
    (entry,) = again.entries
    assert entry["status"] == "reused" and "peak_rss_mb" not in entry


def test_a_walks_step_through_the_executor_is_measured_where_it_runs(tmp_path):
    runner = _runner(tmp_path, SerialExecutor())
    staging = tmp_path / "staging"
    runner.run(Step(name="small", walk="w", out_dir=staging, run=small_step, outputs=("small.txt",)))
    runner.run(Step(name="big", walk="w", out_dir=staging, run=big_step, options={"megabytes": 220},
                    outputs=("big.txt",)))
    small, big = runner.entries
    assert big["peak_rss_mb"] >= small["peak_rss_mb"] + 200


def test_child_processes_are_sampled(tmp_path):
    runner = _runner(tmp_path)
    staging = tmp_path / "staging"
    runner.run(Step(name="child", out_dir=staging, run=child_step, options={"megabytes": 200},
                    outputs=("child.txt",)))
    (entry,) = runner.entries
    assert entry["peak_children_rss_mb"] >= 200
    assert entry["peak_rss_mb"] - entry["rss_at_start_mb"] < 100  # the parent itself did not hold it


def test_overlapping_calls_say_their_peak_is_shared():
    import threading

    results = {}
    gate = threading.Barrier(2)

    def hold(name: str) -> None:
        def work():
            gate.wait()
            return allocate(20, 0.3)

        results[name] = measure_memory(work)[1]

    threads = [threading.Thread(target=hold, args=(n,)) for n in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results["a"]["peak_rss_shared"] and results["b"]["peak_rss_shared"]


def fragmenting_step(_options, _inputs, out: Path) -> dict:
    """300 MB in blocks below glibc's mmap threshold, each followed by a small block that outlives the step: freeing
    the big ones leaves holes in the heap that glibc does not give back on its own."""
    big = [np.ones(100_000 // 8) for _ in range(3000)]
    KEPT.extend(np.ones(64) for _ in range(len(big)))
    (out / "frag.txt").write_text("x")
    return {"blocks": len(big)}


KEPT: list = []


def test_the_next_step_starts_from_what_is_still_in_use(tmp_path):
    runner = _runner(tmp_path)
    staging = tmp_path / "staging"
    runner.run(Step(name="small", out_dir=staging, run=small_step, outputs=("small.txt",)))
    runner.run(Step(name="frag", out_dir=staging, run=fragmenting_step, outputs=("frag.txt",)))
    runner.call("after", lambda: (None, {}))
    small, frag, after = runner.entries
    assert frag["peak_rss_mb"] >= frag["rss_at_start_mb"] + 250
    # the heap's holes given back before the next step: without malloc_trim its start would be ~300 MB higher
    assert after["rss_at_start_mb"] < small["rss_at_start_mb"] + 60
    KEPT.clear()


@pytest.mark.slow  # an embedded Dask cluster: ~10 s to start on a loaded machine
def test_a_task_on_a_dask_worker_is_measured_on_that_worker(tmp_path):
    from mapper import cluster

    staging = tmp_path / "staging"
    staging.mkdir()
    with cluster.open_executor(cluster.ClusterOptions(workers=1), staging, [tmp_path], quiet=True,
                               walks=2) as executor:
        runner = StepRunner(staging, versions={"lmap": "test"}, executor=executor)
        runner.begin()
        runner.run(Step(name="big", walk="w", out_dir=staging / "w", run=big_step, options={"megabytes": 220},
                        outputs=("big.txt",)))
        runner.run(Step(name="small", walk="w", out_dir=staging / "w", run=small_step, outputs=("small.txt",)))
    big, small = runner.entries
    assert big["worker"].startswith("tcp://") and small["worker"] == big["worker"]
    assert big["peak_rss_mb"] >= small["peak_rss_mb"] + 200
