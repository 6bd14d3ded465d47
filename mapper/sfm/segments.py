"""Segments of a long walk: which frames each segment maps (a pure plan), and running independent segment tasks
one process each. The mapping of one segment is :func:`mapper.sfm.mapping.map_segment`; the join is
:func:`mapper.sfm.bridging.merge_fragments`."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from mapper.errors import InputError


def plan_segments(num_frames: int, segment_frames: int, overlap: int) -> list[tuple[int, int]]:
    """Overlapping segments ``(start, end)`` (positions, end excluded) covering ``num_frames`` frames.

    One segment when the frames fit in ``segment_frames``. Otherwise the fewest segments k of at most
    ``segment_frames`` frames such that each neighbouring pair shares exactly ``overlap`` frames: segment i
    starts at round(i (n - overlap) / k) and ends ``overlap`` frames after the next one starts, so the sizes
    differ by at most one frame (no short last segment) and the last one ends at the walk's end."""
    if segment_frames < 2:
        raise InputError(f"segment_frames must be at least 2, got {segment_frames}")
    if not 0 <= overlap < segment_frames:
        raise InputError(f"segment_overlap must be at least 0 and under segment_frames ({segment_frames}), "
                         f"got {overlap}")
    if num_frames <= segment_frames:
        return [(0, num_frames)]
    count = -(-(num_frames - overlap) // (segment_frames - overlap))  # ceil
    starts = [round(i * (num_frames - overlap) / count) for i in range(count + 1)]
    return [(starts[i], starts[i + 1] + overlap) for i in range(count)]


def run_tasks(function: Callable[..., Any], tasks: Sequence[tuple], workers: int,
              on_done: Callable[[int, Any], None] = lambda index, result: None,
              folders: Sequence[Path] | None = None) -> list[Any]:
    """``function(*task)`` for every task, the results in task order whatever order they finish in.

    ``workers`` > 1: that many processes (at most one per task and per core), started with ``spawn`` (a fork of a
    process whose native thread pools are running can deadlock); ``function`` must be importable by name and
    take and return picklable values (paths and small records). 1: in this process, one after the other.
    ``on_done(index, result)`` runs here as each task finishes (progress). Inside a build on a Dask cluster
    (``mapper.cluster.current()``: a step running as a task), the tasks are the cluster's, all at once, each holding
    one core, ``workers`` not used, each holding the lock of its folder in ``folders`` (where it writes: a task of an
    earlier attempt still running there finishes first); with ``--serial`` (a serial executor without processes),
    one after the other here."""
    from mapper import cluster

    executor = cluster.current()
    if executor is not None and executor.distributed and tasks:
        return executor.map_tasks(function, tasks, on_done, key=function.__name__.replace("_", "-"),
                                  labels=[f"segment {k + 1} of {len(tasks)}" for k in range(len(tasks))],
                                  workers=workers, folders=folders)
    if executor is not None and not getattr(executor, "processes", True):
        workers = 1  # --serial: one process
    workers = max(1, min(workers, len(tasks), os.cpu_count() or 1))
    results: list[Any] = [None] * len(tasks)
    if workers == 1:
        for index, task in enumerate(tasks):
            results[index] = function(*task)
            on_done(index, results[index])
        return results
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        running = {pool.submit(function, *task): index for index, task in enumerate(tasks)}
        try:
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in sorted(done, key=running.get):
                    index = running.pop(future)
                    results[index] = future.result()
                    on_done(index, results[index])
        except BaseException:
            for future in running:  # a failed task (or Ctrl-C): the queued ones never start
                future.cancel()
            raise
    return results
