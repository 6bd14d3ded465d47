"""A long walk's segments as Dask tasks started from the mapping step's own task (mapper.sfm.segments.run_tasks
through mapper.cluster's worker client): the same map, bit for bit, as the segments mapped in this process."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapper import cluster, sfm
from mapper.camera import parse_camera_string
from mapper.traversal import open_traversal
from tests.test_sfm import CAMERA, synthetic_scene

OPTIONS = dict(seed=0, init_min_inliers=50, segment_frames=7, segment_overlap=3, segment_workers=1)


def map_walk(options: dict, inputs: dict, out_dir: Path) -> dict:
    """The mapping of a step (on a worker, as a task): world_from_cam by name, how many segments, and whether its
    segments went to the cluster."""
    traversal = open_traversal(inputs["images"])
    model, report = sfm.reconstruct_walk(Path(inputs["database"]), traversal, parse_camera_string(CAMERA), out_dir,
                                         sfm.SfmOptions(**options), None, progress=False)
    return {"poses": {n: p.tolist() for n, p in sfm.world_from_cam_poses(model).items()},
            "segments": report.counts["segments"],
            "on_cluster": isinstance(cluster.current(), cluster.WorkerExecutor)}


def test_segments_of_a_task_run_as_tasks_and_map_the_same(tmp_path):
    _truth, images, database_path = synthetic_scene(tmp_path, frames=15, points=250, with_database=True)
    inputs = {"images": str(images), "database": str(database_path)}
    here = map_walk(OPTIONS, inputs, tmp_path / "here")
    assert here["segments"] == 3 and not here["on_cluster"]
    options = cluster.ClusterOptions(workers=2)
    with cluster.open_executor(options, tmp_path, [images], quiet=True, walks=2) as executor:
        record, task = executor.run_step(map_walk, OPTIONS, inputs, tmp_path / "task", key="mapping-test",
                                         label="walk test, mapping")
    assert record["on_cluster"] and record["segments"] == 3
    assert task["worker"].startswith("tcp://127.0.0.1:") and 1 <= task["cores"] <= cluster.machine_cores()
    assert task["cpu_seconds"] > 0
    assert record["poses"].keys() == here["poses"].keys() and len(here["poses"]) == 15
    for name, pose in here["poses"].items():
        np.testing.assert_array_equal(np.array(record["poses"][name]), np.array(pose))


def test_serial_runs_segments_in_this_process():
    import os

    from mapper.sfm import run_tasks

    with cluster.using(cluster.SerialExecutor(processes=False)):  # --serial
        assert run_tasks(os.getpid, [(), (), ()], workers=2) == [os.getpid()] * 3


def write_segment(folder: Path, text: str, wait: float) -> str:
    """A segment's task: replaces its folder (as map_segment does), then writes into it after ``wait`` seconds."""
    import shutil
    import time

    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    time.sleep(wait)
    (folder / "model.txt").write_text(text, encoding="utf-8")
    return text


def segments_step(_options, inputs: dict, _out_dir: Path) -> dict:
    """A mapping step (a task) whose one segment is the cluster's task."""
    from mapper.sfm import run_tasks

    folder = Path(inputs["folder"])
    return {"texts": run_tasks(write_segment, [(folder, "new", 0.0)], workers=1, folders=[folder]),
            "on_cluster": isinstance(cluster.current(), cluster.WorkerExecutor)}


def test_a_segment_waits_for_an_earlier_attempts_segment_still_writing(tmp_path):
    """A segment task of an earlier attempt of its mapping (its mapping's worker died; a stopped build) runs on to
    its end: the segment of the attempt that counts waits for it, so the model it returns is its own. Before, the
    earlier one's late write replaced it."""
    import threading
    import time

    folder = tmp_path / "work" / "segment-000"
    label = "walk test, mapping, segment 1 of 1"  # as the mapping task labels it
    orphan = threading.Thread(target=cluster.run_task, args=(write_segment, (folder, "orphan", 2.0), {}, 1, label, 0,
                                                             (), str(folder.parent)))
    orphan.start()
    deadline = time.monotonic() + 30
    while not list(folder.parent.glob(f"*{cluster.STEP_LOCK_SUFFIX}")) and time.monotonic() < deadline:
        time.sleep(0.01)
    with cluster.open_executor(cluster.ClusterOptions(workers=1), tmp_path, [tmp_path], quiet=True,
                               walks=2) as executor:
        record, _task = executor.run_step(segments_step, None, {"folder": str(folder)}, tmp_path / "walk",
                                          key="mapping-test", label="walk test, mapping")
    assert record == {"texts": ["new"], "on_cluster": True}
    orphan.join()
    assert (folder / "model.txt").read_text(encoding="utf-8") == "new"


def test_tasks_started_in_the_client_run_on_the_cluster(tmp_path):
    """run_tasks in the build's process with the Dask executor current (not from within a task): the cluster's
    tasks, results in task order. as_completed asked for a default client, which the build's client is not."""
    import os

    from mapper.sfm import run_tasks

    with cluster.open_executor(cluster.ClusterOptions(workers=1), tmp_path, [tmp_path], quiet=True,
                               walks=2) as executor, cluster.using(executor):
        pids = run_tasks(os.getpid, [(), ()], workers=2)
    assert len(set(pids)) == 1 and pids[0] != os.getpid()
