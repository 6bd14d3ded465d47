"""A build's per-walk steps as Dask tasks (mapper/cluster.py): an embedded LocalCluster, a real `dask scheduler`
with two `dask worker` processes on the loopback address, a worker killed in the middle of a build; each compared
with the serial build of the same two walks (the same registered frames, poses within 1 cm after Sim3).

The walks are two overlapping stretches of one small rendered walk (tests/scenes.py), so every build is seconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mapper.poses import read_pose_file, robust_umeyama
from tests.scenes import write_room_walk

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def walks(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("cluster-walks")
    K, truth = write_room_walk(root / "room", num_frames=18, size=(256, 192), focal=205.0)
    names = sorted(truth)
    for label, frames in (("A", range(0, 11)), ("B", range(7, 18))):  # four frames in common
        (root / label).mkdir()
        for i in frames:
            shutil.copy(root / "room" / names[i], root / label / names[i])
    np.savetxt(root / "K.txt", K)
    return {"root": root, "truth": truth, "K": root / "K.txt"}


def build_args(walks: dict, out: Path, *more: str) -> list[str]:
    root = walks["root"]
    return [sys.executable, "-m", "mapper.cli", "build", str(root / "A"), str(root / "B"), "--calibration",
            str(walks["K"]), "-o", str(out), *more]


def lmap_build(walks: dict, out: Path, *more: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(build_args(walks, out, *more), capture_output=True, text=True, env=ENV, timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(f"lmap build {' '.join(more)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return result


@pytest.fixture(scope="module")
def serial(walks, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "out"
    lmap_build(walks, out, "--serial", "--quiet")
    return out


def assert_same_map(out: Path, reference: Path, truth: dict) -> None:
    """The same registered frames; camera centres within 1 cm of the reference's after a Sim3 (metres: the
    reference is first put onto the rendered truth)."""
    mine, theirs = read_pose_file(out / "keyframes.txt"), read_pose_file(reference / "keyframes.txt")
    assert sorted(mine) == sorted(theirs)
    names = sorted(theirs)
    reference_centres = np.array([theirs[n][:3, 3] for n in names])
    to_truth, _ = robust_umeyama(reference_centres, np.array([truth[n.split("/", 1)[1]][:3, 3] for n in names]))
    metric = to_truth.apply(reference_centres)
    centres = np.array([mine[n][:3, 3] for n in names])
    onto, _ = robust_umeyama(centres, metric)
    error = np.linalg.norm(onto.apply(centres) - metric, axis=1)
    assert error.max() < 0.01, f"max {error.max():.4f} m (frame {names[int(error.argmax())]})"


def steps_of(out: Path) -> list[tuple]:
    manifest = json.loads((out / "manifest.json").read_text())
    return [(s["walk"], s["step"], s["status"]) for s in manifest["steps"]]


@pytest.mark.slow  # the default suite's multi-walk builds (test_site_build, test_walks) run on the embedded cluster
def test_embedded_cluster_gives_the_serial_map(walks, serial, tmp_path):
    result = lmap_build(walks, tmp_path / "out", "--workers", "2")
    assert "tasks: embedded Dask cluster, 2 workers x 1 thread" in result.stderr
    assert "features: 2/2 tasks" in result.stderr and "mapping: 2/2 tasks" in result.stderr
    assert_same_map(tmp_path / "out", serial, walks["truth"])
    # the manifest's steps in the serial build's order (walk by walk, in label order), whatever finished first
    assert steps_of(tmp_path / "out") == steps_of(serial)
    # every walk step's record was written by the client after its task; a rebuild reuses them all
    again = lmap_build(walks, tmp_path / "out", "--workers", "2")
    assert "tasks: embedded" not in again.stderr  # nothing to run: no cluster started
    assert all(status == "reused" for walk, step, status in steps_of(tmp_path / "out") if walk and step != "read_input")


def test_tasks_never_hold_more_cores_than_the_machine_has(tmp_path):
    import threading

    from mapper.cluster import CoreLease, for_worker, machine_cores
    from mapper.sfm import SfmOptions

    cores = machine_cores()
    wide = CoreLease(cores + 4, tmp_path)
    assert wide.acquire() == cores  # alone: every core, never more
    narrow, got = CoreLease(1, tmp_path), []
    waiter = threading.Thread(target=lambda: got.append(narrow.acquire()))
    waiter.start()
    waiter.join(0.3)
    assert waiter.is_alive() and not got  # every core is held: it waits
    wide.release()
    waiter.join(10)
    assert got == [1]
    if cores > 1:
        rest = CoreLease(cores, tmp_path)
        assert rest.acquire() == cores - 1  # what is free beside the narrow one
        rest.release()
    narrow.release()
    # a task's options: pycolmap's threads are its share; that never enters a fingerprint (SFM_NOT_OUTPUTS)
    options = for_worker((SfmOptions(num_threads=-1), 3), 2)
    assert options[0].num_threads == 2 and options[1] == 3
    from mapper.build import sfm_fields

    assert sfm_fields(options[0]) == sfm_fields(SfmOptions())


def test_a_worker_that_cannot_see_the_staging_folder_is_named(tmp_path):
    from mapper.cluster import check_worker

    token = tmp_path / "token"
    token.write_text("abc", encoding="utf-8")
    assert check_worker(str(token), "abc", [str(tmp_path)]) is None
    assert check_worker(str(tmp_path / "elsewhere" / "token"), "abc", []) == str(tmp_path / "elsewhere" / "token")
    assert check_worker(str(token), "abc", [str(tmp_path / "walk")]) == str(tmp_path / "walk")
    assert "another build" in check_worker(str(token), "xyz", [])


def test_cluster_options_that_contradict_each_other_are_usage_errors(walks, tmp_path):
    for flags, says in ((("--serial", "--workers", "2"), "--serial runs no Dask"),
                        (("--scheduler", "tcp://127.0.0.1:1", "--workers", "2"), "--workers sizes the embedded")):
        result = lmap_build(walks, tmp_path / "out", *flags, check=False)
        assert result.returncode == 2 and says in result.stderr, result.stderr
    assert not (tmp_path / "out.partial").exists()  # refused before OUT was claimed


def test_a_bad_scheduler_address_is_one_error_line(walks, tmp_path):
    port = free_port()  # nothing listens there
    started = time.monotonic()
    result = lmap_build(walks, tmp_path / "out", "--scheduler", f"tcp://127.0.0.1:{port}", "--quiet", check=False)
    assert result.returncode == 1, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines[-1].startswith(f"error: --scheduler tcp://127.0.0.1:{port}: no Dask scheduler answered"), lines
    assert "Traceback" not in result.stderr
    assert time.monotonic() - started < 60


@pytest.mark.slow  # a build subprocess each: the default suite keeps the cheaper cluster tests
@pytest.mark.parametrize("address, says", [("garbage", "missing port number"), ("http://127.0.0.1:8786", "unknown "
                                           "address scheme 'http'"), ("tls://127.0.0.1:8786", "needs Dask's TLS")])
def test_a_malformed_scheduler_address_is_one_error_line_at_once(walks, tmp_path, address, says):
    """Refused before a client is made: a client that failed on the address waited 20 s at exit, then printed a
    traceback ("Exception ignored in Client.__del__"); tls:// with no TLS settings was "a bug in lmap"."""
    started = time.monotonic()
    result = lmap_build(walks, tmp_path / "out", "--scheduler", address, "--quiet", check=False)
    assert result.returncode == 1, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: --scheduler {address}: ") and says in lines[0], lines
    assert time.monotonic() - started < 15


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start(*args: str, log: Path) -> subprocess.Popen:
    """A process in a group of its own (killed as a group), its output into ``log``."""
    with open(log, "wb") as handle:
        return subprocess.Popen(args, stdout=handle, stderr=subprocess.STDOUT, env=ENV, cwd=REPO,
                                start_new_session=True)


def kill(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait(timeout=30)


def dask_command(name: str) -> list[str]:
    script = BIN / "dask"
    return [str(script), name] if script.exists() else [sys.executable, "-m", f"distributed.cli.dask_{name}"]


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """`dask scheduler` and two `dask worker` processes (one thread each, no nanny: a killed worker stays dead) on
    127.0.0.1; (address, {worker address: process}). The test that kills one comes last."""
    tmp_path = tmp_path_factory.mktemp("dask")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    processes = [start(*dask_command("scheduler"), "--host", "127.0.0.1", "--port", str(port),
                       "--dashboard-address", ":0", log=tmp_path / "scheduler.log")]
    workers = {}
    try:
        for k in range(2):
            worker_port = free_port()
            workers[f"tcp://127.0.0.1:{worker_port}"] = start(
                *dask_command("worker"), address, "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1",
                "--worker-port", str(worker_port), "--dashboard-address", ":0", "--name", f"w{k}",
                log=tmp_path / f"worker-{k}.log")
        processes += workers.values()
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address, workers
    finally:
        for process in reversed(processes):
            kill(process)


def can_hide_folders() -> bool:
    """A private mount namespace for a worker (root, util-linux's unshare): the way to give it another view."""
    try:
        return subprocess.run(["unshare", "--mount", "--propagation", "private", "true"], capture_output=True,
                              timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not can_hide_folders(), reason="needs root and unshare --mount to hide a folder from a worker")
def test_a_worker_that_does_not_see_out_is_named_before_any_work(walks, tmp_path):
    site = tmp_path / "site"  # OUT's parent: an empty tmpfs in the worker's own mount namespace
    site.mkdir()
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    worker_port = free_port()
    hidden = " ".join([*dask_command("worker"), address, "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1",
                       "--worker-port", str(worker_port), "--dashboard-address", ":0"])
    processes = [start(*dask_command("scheduler"), "--host", "127.0.0.1", "--port", str(port),
                       "--dashboard-address", ":0", log=tmp_path / "scheduler.log")]
    try:
        processes.append(start("unshare", "--mount", "--propagation", "private", "sh", "-c",
                               f"mount -t tmpfs none {site} && exec {hidden}", log=tmp_path / "worker.log"))
        result = lmap_build(walks, site / "out", "--scheduler", address, "--quiet", check=False)
    finally:
        for process in reversed(processes):
            kill(process)
    assert result.returncode == 1, result.stderr
    line = [line for line in result.stderr.splitlines() if line.startswith("error:")][-1]
    assert f"Dask worker tcp://127.0.0.1:{worker_port} cannot see {site}/out.partial/" in line, line
    assert "same paths" in line
    assert not (site / "out.partial" / "walks").exists()  # before any work


def test_scheduler_and_two_worker_processes_give_the_serial_map(walks, serial, scheduler, tmp_path):
    address, _workers = scheduler
    result = lmap_build(walks, tmp_path / "out", "--scheduler", address)
    assert f"tasks: Dask scheduler {address}, 2 workers" in result.stderr
    assert_same_map(tmp_path / "out", serial, walks["truth"])


def test_a_worker_killed_mid_build_the_build_still_finishes(walks, serial, scheduler, tmp_path):
    address, workers = scheduler
    build = subprocess.Popen(build_args(walks, tmp_path / "out", "--scheduler", address, "--quiet"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                             start_new_session=True)
    from distributed import Client

    killed = None
    try:
        with Client(address, timeout=30) as client:  # the test's own client: who runs what
            deadline = time.monotonic() + 300
            while killed is None and build.poll() is None and time.monotonic() < deadline:
                for worker, keys in client.processing().items():
                    if any(str(key).startswith(("features-", "matching-")) for key in keys):
                        kill(workers[worker])
                        killed = worker
                        break
                time.sleep(0.05)
        _out, err = build.communicate(timeout=600)
    finally:
        if build.poll() is None:
            os.killpg(build.pid, signal.SIGKILL)
            build.wait()
    assert killed is not None, "no worker was seen running features or matching"
    assert build.returncode == 0, err[-3000:]
    assert_same_map(tmp_path / "out", serial, walks["truth"])
    assert steps_of(tmp_path / "out") == steps_of(serial)
    # the fingerprints do not depend on where the steps ran: the same build, serial, reuses every step
    lmap_build(walks, tmp_path / "out", "--serial", "--quiet")
    assert all(status == "reused" for walk, step, status in steps_of(tmp_path / "out") if step != "read_input")


def sleep_step(seconds, _inputs, _out_dir) -> dict:
    """A step that only takes time (run on a worker)."""
    time.sleep(seconds)
    return {}


def test_a_task_whose_last_worker_died_stops_the_build(tmp_path):
    """The cluster's only worker killed while it runs a task: one error line once ``no_worker_timeout`` has passed
    with no worker (the build waited for ever before, saying nothing)."""
    import threading

    from mapper import cluster
    from mapper.errors import LmapError

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    processes = [start(*dask_command("scheduler"), "--host", "127.0.0.1", "--port", str(port),
                       "--dashboard-address", ":0", log=tmp_path / "scheduler.log")]
    try:
        processes.append(start(*dask_command("worker"), address, "--nthreads", "1", "--no-nanny", "--host",
                               "127.0.0.1", "--dashboard-address", ":0", log=tmp_path / "worker.log"))
        options = cluster.ClusterOptions(scheduler=address, connect_timeout=60, no_worker_timeout=2)
        with cluster.open_executor(options, tmp_path, [], quiet=True, walks=2) as executor:
            def kill_when_running():
                deadline = time.monotonic() + 60
                while not any(executor.client.processing().values()) and time.monotonic() < deadline:
                    time.sleep(0.05)
                kill(processes[1])

            killer = threading.Thread(target=kill_when_running)
            killer.start()
            started = time.monotonic()
            with pytest.raises(LmapError, match="walk T, sleep: the Dask cluster has had no worker for"):
                executor.run_step(sleep_step, 300, {}, None, key="sleep", label="walk T, sleep")
            killer.join()
            assert time.monotonic() - started < 60
    finally:
        for process in reversed(processes):
            kill(process)


@pytest.mark.slow  # a build subprocess each: the default suite keeps the cheaper cluster tests
def test_a_scheduler_gone_mid_build_is_one_error_line(walks, tmp_path):
    """The scheduler killed while the walks' steps run: the build stops with one error line and no traceback
    (dask's distributed.client logger, with a level of its own, printed its reconnection tracebacks)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = start(*dask_command("scheduler"), "--host", "127.0.0.1", "--port", str(port), "--dashboard-address",
                      ":0", log=tmp_path / "scheduler.log")
    processes = [scheduler]
    build = None
    try:
        processes.append(start(*dask_command("worker"), address, "--nthreads", "1", "--no-nanny", "--host",
                               "127.0.0.1", "--dashboard-address", ":0", log=tmp_path / "worker.log"))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(1, timeout=60)
            build = subprocess.Popen(build_args(walks, tmp_path / "out", "--scheduler", address),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                                     start_new_session=True)
            deadline = time.monotonic() + 120
            while build.poll() is None and time.monotonic() < deadline and not any(
                    str(key).startswith(("features-", "matching-"))
                    for keys in client.processing().values() for key in keys):
                time.sleep(0.05)
        kill(scheduler)
        _out, err = build.communicate(timeout=120)
    finally:
        if build is not None and build.poll() is None:
            os.killpg(build.pid, signal.SIGKILL)
            build.wait()
        for process in reversed(processes):
            kill(process)
    assert build.returncode == 1, err[-3000:]
    assert "Traceback" not in err and " - ERROR - " not in err, err[-3000:]
    assert err.splitlines()[-1].startswith("error: walk "), err[-3000:]


def write_step(options, _inputs, out_dir) -> dict:
    """A step that writes its output after ``options["wait"]`` seconds."""
    time.sleep(options["wait"])
    (out_dir / "out.txt").write_text(options["text"], encoding="utf-8")
    return {"text": options["text"]}


@pytest.mark.parametrize("where", ["task", "serial"])
def test_a_step_waits_for_an_earlier_attempt_still_writing_its_outputs(tmp_path, where):
    """A task of a stopped build runs on to its end on its worker (a cancelled future is not stopped): the same
    step run again meanwhile, as a task or in this process, waits for it, then clears what it wrote, so the
    outputs its record lists are its own. Before, the earlier attempt's late write replaced them."""
    import threading

    from mapper import cluster

    out_dir = tmp_path / "walks" / "A"
    label = "walk A, features"
    orphan = threading.Thread(target=cluster.run_task, args=(
        cluster._step_call, (write_step,), {"options": {"wait": 1.0, "text": "orphan"}, "inputs": {},
                                            "out_dir": str(out_dir)}, 1, label, 0, ("out.txt",), str(out_dir)))
    orphan.start()
    deadline = time.monotonic() + 30
    while not list(out_dir.glob(f"*{cluster.STEP_LOCK_SUFFIX}")) and time.monotonic() < deadline:
        time.sleep(0.01)  # until the orphan holds its step
    options = {"wait": 0.0, "text": "new"}
    if where == "task":
        result = cluster.run_task(cluster._step_call, (write_step,), {"options": options, "inputs": {},
                                                                    "out_dir": str(out_dir)}, 1, label, 0,
                                  ("out.txt",), str(out_dir))
        assert result.value == {"text": "new"}
    else:
        record, _ = cluster.SerialExecutor().run_step(write_step, options, {}, out_dir, key="features-A",
                                                      label=label, outputs=("out.txt",))
        assert record == {"text": "new"}
    orphan.join()
    assert (out_dir / "out.txt").read_text(encoding="utf-8") == "new"
    assert sorted(p.name for p in out_dir.iterdir()) == ["out.txt"]  # no lock file left


def test_the_next_build_removes_a_dead_tasks_lock_and_keeps_a_held_one(tmp_path):
    from mapper import cluster
    from mapper.steps import StepRunner

    walk = tmp_path / "walks" / "A"
    held, dead = cluster.StepLock(walk, "walk A, mapping"), cluster.StepLock(walk, "walk A, features")
    held.acquire()
    dead.acquire()
    os.close(dead.handle)  # its worker killed: the kernel dropped the lock, the file stayed
    StepRunner(tmp_path).begin()
    assert held.path.exists() and not dead.path.exists()
    held.release()
    assert not held.path.exists()


@pytest.mark.slow  # a build subprocess each: the default suite keeps the cheaper cluster tests
def test_ctrl_c_stops_an_embedded_cluster_build_quietly(walks, tmp_path):
    """Ctrl-C reaches the whole process group (the build and its embedded cluster's workers): one "interrupted"
    line, exit 130, no worker left behind; the workers' KeyboardInterrupt tracebacks filled the console before."""
    log = tmp_path / "build.log"
    with open(log, "wb") as handle:
        build = subprocess.Popen(build_args(walks, tmp_path / "out", "--workers", "2"), stdout=handle,
                                 stderr=subprocess.STDOUT, env=ENV, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while build.poll() is None and time.monotonic() < deadline and "features" not in log.read_text():
            time.sleep(0.05)
        os.killpg(build.pid, signal.SIGINT)
        build.wait(timeout=60)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and subprocess.run(["pgrep", "-s", str(build.pid)]).returncode == 0:
            time.sleep(0.2)
        left = subprocess.run(["pgrep", "-s", str(build.pid)], capture_output=True, text=True).stdout.split()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(build.pid, signal.SIGKILL)
        build.wait()
    text = log.read_text()
    assert build.returncode == 130, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    assert text.splitlines()[-1].startswith("interrupted: nothing was published"), text[-3000:]
    assert not left, f"processes of the build left running: {left}"
    assert not (tmp_path / "out").exists()


def test_an_embedded_cluster_that_cannot_start_is_one_error_line(walks, tmp_path):
    """Its workers cannot start (here: a preload module that does not exist): one line naming --serial, not "a bug
    in lmap" with a crash log."""
    env = {**ENV, "DASK_DISTRIBUTED__WORKER__PRELOAD": '["lmap_no_such_module"]'}
    result = subprocess.run(build_args(walks, tmp_path / "out", "--workers", "2", "--quiet"), capture_output=True,
                            text=True, env=env, timeout=300)
    assert result.returncode == 1, result.stderr
    line = result.stderr.splitlines()[-1]
    assert line.startswith("error: the embedded Dask cluster did not start (") and "--serial" in line, line
    assert "a bug in lmap" not in result.stderr and "Traceback" not in result.stderr


def large_step(size, _inputs, _out_dir) -> dict:
    return {"bytes": b"x" * size}


def test_a_task_whose_result_takes_long_to_fetch_is_waited_for(tmp_path):
    """A result that takes longer to fetch than one look at the build's abort flag (here: 20 MB, looks every
    millisecond; on a real cluster a large result or a slow link): the executor waited with future.result(timeout),
    which then raised UnboundLocalError from inside distributed."""
    from mapper import cluster

    with cluster.open_executor(cluster.ClusterOptions(workers=1), tmp_path, [tmp_path], quiet=True,
                               walks=2) as executor:
        executor.poll = 0.001
        record, task = executor.run_step(large_step, 20 << 20, {}, tmp_path / "walk", key="large",
                                         label="walk T, large")
    assert len(record["bytes"]) == 20 << 20 and task["worker"].startswith("tcp://127.0.0.1:")
