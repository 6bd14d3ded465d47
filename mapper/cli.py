"""The ``lmap`` command line. It parses and calls; the work is in the step modules.

Exit codes: 0 success, 1 a problem with the input or the data (a one-line ``error:`` message, no
traceback), 2 a usage error (click's own message). Every failure is one line: an OS error names the path and
the cause; an unexpected exception (a bug) names the crash log that holds its traceback (``lmap --debug``
prints it on the console too).
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import os
import sys
import traceback
from pathlib import Path

import click

from export.errors import MapFileError
from mapper import __version__
from mapper.errors import LmapError
from mapper.inputs import MAX_IMAGE_PIXELS

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


# What to do about an OS error, by errno (the path and the system's own words come first).
OS_ERROR_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or write somewhere else",
    errno.EDQUOT: "the disk quota is used up: free some space or write somewhere else",
    errno.EACCES: "check the permissions, or choose another path",
    errno.EPERM: "the system does not allow it there: choose another path",
    errno.EROFS: "that file system is read-only: choose another path",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "that is a folder; give a file path",
    errno.ENOENT: "a folder on the way does not exist (or the system does not let files be created there)",
    errno.ENAMETOOLONG: "shorten the path",
    errno.EBUSY: "it is in use (a mount point or the current folder?): choose another path",
    errno.EINVAL: "the system refuses that path (-o . or a path ending in '..'?): choose a named folder",
    errno.EXDEV: "the output and its staging folder must be on one file system",
    errno.EMFILE: "too many open files: raise the limit (ulimit -n)",
    errno.EIO: "the disk reported an I/O error: check the device",
    errno.EFBIG: "the file grew past the size limit (ulimit -f) or the file system's largest file",
    errno.EEXIST: "something of that name is in the way (a file where a folder is needed?)",
}


def one_line(text: str) -> str:
    """A message on one line (multi-line messages from libraries are joined)."""
    return " ".join(str(text).split())


def describe_os_error(error: OSError, context: str | None = None) -> str:
    """``PATH: cause; what to do``; when the error carries no path, ``context`` says what was being written."""
    cause = error.strerror or type(error).__name__
    hint = OS_ERROR_HINTS.get(error.errno or -1)
    if error.filename is not None:
        where = _user_path(str(error.filename), context)
        if error.filename2 is not None:
            where += f" -> {_user_path(str(error.filename2), context)}"
    else:
        where = f"while working on {context}" if context else "(no path given by the system)"
        return one_line(f"{cause} {where}" + (f"; {hint}" if hint else ""))
    return one_line(f"{where}: {cause}" + (f"; {hint}" if hint else ""))


def _user_path(path: str, output: str | None) -> str:
    """The output's own name instead of the hidden temporary file written beside it (``.NAME.XXXX.tmp``)."""
    name = Path(path).name
    if output and name.startswith(f".{Path(output).name}.") and name.endswith(".tmp"):
        return f"{output} (its temporary file {path})"
    return path


def _output_context(kwargs: dict) -> str | None:
    """The command's output path, to name when an OS error carries none (a full disk during a write)."""
    for key in ("out_dir", "results_path", "out_path"):
        if kwargs.get(key):
            return str(kwargs[key])
    return None


def _debug_requested() -> bool:
    context = click.get_current_context(silent=True)
    return bool(context and (context.find_root().params or {}).get("debug"))


def report_unexpected(error: BaseException) -> str:
    """The one line for an exception lmap did not expect; its traceback goes to a crash log (and the console
    with --debug)."""
    from mapper.console import write_crash_log

    text = "".join(traceback.format_exception(type(error), error, error.__traceback__))
    if _debug_requested():
        click.echo(text.rstrip("\n"), err=True)
    log = write_crash_log(f"lmap {__version__}\nargv: {sys.argv!r}\n\n{text}")
    where = f"the traceback is in {log}" if log else "no crash log could be written; rerun with --debug to see it"
    return one_line(f"unexpected {type(error).__name__}: {error} (a bug in lmap; {where}; "
                    "please report it with that file)")


PUBLISHING_COMMANDS = ("build", "extend", "detect")  # the commands that stage their output in OUT.partial
LMAP_PACKAGES = ("mapper", "export", "landmarks")


def user_errors(command):
    """Every failure as one ``error: ...`` line: LmapError (and a bad map file's MapFileError) and OS errors
    exit 1; anything else exits 1 with a crash log; Ctrl-C exits 130; never a traceback on the console
    (unless ``lmap --debug``)."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (LmapError, MapFileError) as error:
            click.echo(f"error: {one_line(error)}", err=True)
            sys.exit(1)
        except KeyboardInterrupt:
            click.echo("interrupted: nothing was published (partial work stays in OUT.partial)"
                       if command.__name__ in PUBLISHING_COMMANDS else "interrupted", err=True)
            sys.exit(130)
        except ModuleNotFoundError as error:
            if (error.name or "").split(".")[0] in LMAP_PACKAGES:
                click.echo(f"error: {report_unexpected(error)}", err=True)  # lmap's own module: a bug
            else:  # a broken install, not a bug in lmap
                click.echo(f"error: {one_line(error)}: a dependency of lmap is missing; reinstall it (make setup, "
                           "or pip install -e . in the checkout)", err=True)
            sys.exit(1)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except OSError as error:
            if _debug_requested():
                traceback.print_exc()
            click.echo(f"error: {describe_os_error(error, _output_context(kwargs))}", err=True)
            sys.exit(1)
        except Exception as error:  # noqa: BLE001 - the last resort; specific errors are raised at their source
            try:
                line = report_unexpected(error)
            except BaseException:  # noqa: BLE001 - e.g. out of memory while formatting: still one line
                line = f"unexpected {type(error).__name__} (a bug in lmap; rerun with --debug to see where)"
            click.echo(f"error: {line}", err=True)
            sys.exit(1)

    return wrapper


def traversal_options(command):
    """--frames / --every / --max-frames / --max-pixels, shared by every command that reads a traversal."""
    command = click.option("--max-pixels", type=click.IntRange(min=1), default=MAX_IMAGE_PIXELS, show_default=True,
                           help="Skip (in a folder) or refuse (in a list) a frame whose header declares more pixels "
                                "(width x height) than this, before decoding it.")(command)
    command = click.option("--max-frames", type=click.IntRange(min=1), default=None,
                           help="Stop after this many frames.")(command)
    command = click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
                           help="Keep every N-th frame.")(command)
    command = click.option("--frames", "frame_range", default=None, metavar="START:END",
                           help="Recording positions to keep, 0-based, END excluded (e.g. 0:100, 50:).")(command)
    return command


def bag_options(command):
    """--topic / --time: which images of a ROS bag make the walk (build, detect)."""
    command = click.option("--time", "time_range", default=None, metavar="START:END",
                           help="A bag's seconds from its first message to keep, END excluded (e.g. 10:70, 5:); "
                                "applied before --frames and --every.")(command)
    command = click.option("--topic", default=None, metavar="NAME",
                           help="A bag's image topic (sensor_msgs/Image or CompressedImage); needed only when the "
                                "bag holds several.")(command)
    return command


def camera_options(command):
    command = click.option("--camera", default=None, metavar='"MODEL W H p1,p2,..."',
                           help="Camera in COLMAP's model names, parameter order and pixel convention "
                                '(top-left pixel centre at 0.5,0.5), e.g. "PINHOLE 640 480 535.4,539.2,320.1,247.6".')(command)
    command = click.option("--calibration", type=click.Path(dir_okay=False), default=None,
                           help="Calibration file: 3x3 K text, OpenCV YAML/XML (camera_matrix, "
                                "distortion_coefficients) or ROS camera_info YAML (OpenCV pixel convention).")(command)
    return command


def cluster_options(command):
    """--scheduler / --workers / --serial: where a build's per-walk and per-segment steps run (build, extend)."""
    command = click.option("--serial", is_flag=True,
                           help="No Dask, no worker processes: every step (and a long walk's every segment) in "
                                "this process, one after the other. The same map; for debugging, or a machine where "
                                "a local cluster cannot start.")(command)
    command = click.option("--workers", type=click.IntRange(min=1), default=None, metavar="N",
                           help="Worker processes of the embedded Dask cluster (default: one per core, started "
                                "for two or more walks of 100 frames or more together; given, always started). "
                                "Tasks share the cores whatever N is: a step that runs pycolmap's threads takes the "
                                "cores that are free, so N above the walks (or segments) run at once only adds idle "
                                "processes.")(command)
    command = click.option("--scheduler", default=None, metavar="ADDRESS",
                           help="Run the walks' steps on an existing Dask cluster: its scheduler's address "
                                "(tcp://HOST:8786, as `dask scheduler` prints it; workers join with `dask worker "
                                "ADDRESS`). Every worker must see the inputs and OUT at the same paths as this "
                                "machine (a shared file system, mounted at the same place): checked before any work. "
                                "Default: an embedded cluster on this machine.")(command)
    return command


def make_cluster_options(scheduler, workers, serial):
    from mapper.cluster import ClusterOptions

    if serial and (scheduler or workers):
        raise click.UsageError("--serial runs no Dask: give it without --scheduler and --workers")
    if scheduler and workers:
        raise click.UsageError("--workers sizes the embedded cluster; with --scheduler the cluster's own workers run")
    return ClusterOptions(scheduler=scheduler, workers=workers, serial=serial)


def make_traversal_options(frame_range, every, max_frames, max_pixels=MAX_IMAGE_PIXELS, topic=None, time_range=None):
    from mapper.bags import TimeRange
    from mapper.traversal import FrameRange, TraversalOptions

    frames = FrameRange.parse(frame_range) if frame_range else FrameRange()
    return TraversalOptions(frames=frames, every=every, max_frames=max_frames, max_pixels=max_pixels, topic=topic,
                            time=TimeRange.parse(time_range) if time_range else None)


@click.group(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap build samples/hololens-000/images --calibration samples/hololens-000/K.txt -o out/demo
  lmap evaluate-map out/demo --gt samples/hololens-000/poses.txt
  lmap info out/demo/map.lmap
  lmap localize out/demo/map.lmap queries/ -o results.jsonl
  lmap build walkA/ walkB/ --calibration K.txt -o out/site     (two walks, one site map)
  lmap extend out/site walkC/ -o out/site2
  lmap changes out/site2  (landmarks gone, new or moved in walkC against the earlier walks)
  lmap COMMAND --help     (every command has its own examples)
""")
@click.version_option(__version__, prog_name="lmap")
@click.option("--debug", is_flag=True, help="Also print the traceback of an unexpected error on the console "
                                            "(it always goes to a crash log under ~/.cache/lmap/).")
def main(debug):
    """landmark-mapper: build a landmark map from recorded walks, offline.

    A walk (image folder, video, TUM-style list or ROS bag) is reconstructed with pycolmap into ONE point
    map (several walks of a site: each alone, then joined where they overlap; `lmap extend` adds more),
    the paper's live detector runs on every frame, its views are grouped into physical landmarks, and a
    portable map file (map.lmap, SQLite) is written; robots localize against it with `lmap localize`.
    """


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap build samples/hololens-000/images --calibration samples/hololens-000/K.txt -o out/demo
  lmap build walk.mp4 --every 3 --camera "PINHOLE 640 480 535.4,539.2,320.6,248.1" -o out/walk
  lmap build frames/ --calibration cam.yaml --align-to odometry.txt --frames 0:500 -o out/site
  lmap build run.bag --topic /cam/image_raw/compressed --align-to-topic /odom -o out/run
  lmap build rosbag2_run/ --time 10:70 --every 2 -o out/run2   (a ROS 2 bag folder, or its .db3/.mcap)
\b
Writes OUT/map.lmap (the landmark map), OUT/report.html, OUT/map.glb, OUT/sparse/ (COLMAP
binary model), OUT/keyframes.txt (NAME + 16 numbers, row-major world_from_cam), OUT/points.ply,
landmark PNGs, OUT/manifest.json, OUT/logs/ and, per walk, OUT/walks/LABEL/ (database.db,
features.db, model/, detections.jsonl, tracks.npz).
Work happens in OUT.partial (kept with its logs when a build fails); OUT is swapped in only when
the build has finished. OUT.lock refuses a second build into the same OUT while one runs.
A build into the same OUT reuses every step whose inputs and options are unchanged, from the
OUT.partial a failed or killed build left or from the finished OUT (it says what it reused);
--fresh reuses nothing.

Each walk's steps (reading, detector, keyframes, features, matching, mapping, registration; a long
walk's segments) are tasks of a Dask cluster, the walks at once: an embedded one on this machine by
default (--workers N), an existing one with --scheduler ADDRESS, none with --serial. A task that
fails or whose worker dies runs again (twice); after that the build stops naming the walk and the
step, and the same command resumes from the steps that finished. The map does not depend on where
the steps ran.
  dask scheduler &                       (prints tcp://HOST:8786)
  dask worker tcp://HOST:8786 &          (on each machine that sees the inputs and OUT)
  lmap build walkA/ walkB/ --calibration K.txt --scheduler tcp://HOST:8786 -o /shared/out/site
""")
@click.argument("traversal", nargs=-1, type=click.Path(exists=True))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: new, empty, or an earlier lmap build holding only its own files (replaced "
                   "once this build has finished). Anything else is refused, never deleted.")
@click.option("--site", "site_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="A site file (YAML, docs/site-file.md): the walks with each one's traversal, calibration, priors "
                   "and label, for walks recorded with different cameras. Instead of TRAVERSAL arguments.")
@camera_options
@traversal_options
@bag_options
@click.option("--align-to", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Pose priors (NAME + 16 numbers, row-major world_from_cam, metres): Sim3-align the map "
                   "to them so it is metric and in their frame.")
@click.option("--align-to-topic", default=None, metavar="TOPIC",
              help="A bag's nav_msgs/Odometry or geometry_msgs/PoseStamped topic, or /tf:FRAME (FRAME's pose in "
                   "the root of its tf tree), interpolated at each frame's stamp, as --align-to priors (the camera's "
                   "mounting from /tf_static or --camera-mount; with neither, the poses are the camera's own).")
@click.option("--camera-mount", default=None, metavar="X,Y,Z,QX,QY,QZ,QW",
              help="The camera's pose in the odometry's child frame (metres, quaternion), instead of /tf_static.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same input + seed = the same map: the same frames, poses within millimetres; COLMAP's "
                   "multi-threaded verification draws RANSAC samples per thread, so not bit for bit).")
@click.option("--init-min-inliers", type=click.IntRange(min=15), default=100, show_default=True,
              help="Verified inlier matches a pair of frames needs to start the map.")
@click.option("--init-min-angle", type=click.FloatRange(min=0.0, max=60.0), default=3.0, show_default=True,
              metavar="DEG", help="Triangulation angle (degrees) under which a pair never starts the map.")
@click.option("--init-fallback/--no-init-fallback", default=True, show_default=True,
              help="When no pair passes these limits, run plain pycolmap's incremental mapping instead (its own "
                   "initial-pair search, its limits relaxed down to 25 inliers and 4 deg): the map is then built "
                   "on weak geometry, with a warning. Off: stop with the figures of the closest pairs.")
@click.option("--keyframes/--no-keyframes", "keyframes", default=True, show_default=True,
              help="SfM on the keyframes the live tracker picks (docs/sfm.md, Keyframes), every other frame registered "
                   "into their model afterwards. Off: SfM on every frame.")
@click.option("--max-keyframe-gap", type=click.IntRange(min=1), default=3, show_default=True, metavar="N",
              help="At most N frames from one keyframe to the next.")
@click.option("--frame-matching", type=click.Choice(["sift", "tracks"]), default="sift", show_default=True,
              help="How the frames between keyframes are matched to them: SIFT of their own, or the keyframes' "
                   "SIFT keypoints tracked into them by LK (no SIFT on them; docs/sfm.md, Keyframes).")
@click.option("--fresh", is_flag=True,
              help="Reuse nothing of an earlier build of OUT (its OUT.partial is deleted, OUT is replaced at the end).")
@cluster_options
@click.option("--quiet", is_flag=True, help="No progress bars (nor the tasks' done/total lines).")
@user_errors
def build(traversal, out_dir, site_file, calibration, camera, frame_range, every, max_frames, max_pixels, topic,
          time_range, align_to, align_to_topic, camera_mount, seed, init_min_inliers, init_min_angle, init_fallback,
          keyframes, max_keyframe_gap, frame_matching, fresh, scheduler, workers, serial, quiet):
    """Reconstruct one or more recorded walks into one map.

    TRAVERSAL is an image folder (frames in natural name order: 2.png before 10.png), a video file, a TUM-style list file
    ("timestamp path" per line), or a ROS bag (ROS 1 .bag, a ROS 2 bag folder or its .db3/.mcap file; its
    CameraInfo is the calibration when none is given). Two or more (or --site): walks of one site, each
    built on its own, then joined where they share verified matches; frames are named LABEL/IMAGE, the
    label being the walk's folder or file name (made unique), and the manifest's "walks" says which walks
    joined and why the others did not.
    """
    from mapper import outdir

    if align_to and align_to_topic:
        raise click.UsageError("give --align-to or --align-to-topic, not both")
    if camera_mount and not align_to_topic:
        raise click.UsageError("--camera-mount applies to --align-to-topic")
    if not traversal and not site_file:
        raise click.UsageError("give a TRAVERSAL (or several), or --site FILE")
    if traversal and site_file:
        raise click.UsageError("give TRAVERSAL arguments or --site FILE, not both (the site file lists the walks)")

    # Options are parsed before OUT is claimed: a typo must not cost the last run's OUT.partial and its report.
    selection = make_traversal_options(frame_range, every, max_frames, max_pixels, topic, time_range)
    cluster = make_cluster_options(scheduler, workers, serial)
    if camera_mount:
        from mapper.bags import parse_mount

        parse_mount(camera_mount)
    walks = None
    if len(traversal) > 1 or site_file:
        walks = site_walks(traversal, site_file, selection, calibration, camera)
        check_out_outside(out_dir, walks)
    # before the slow imports: a busy OUT refuses at once
    with outdir.claim(out_dir, outdir.KIND_BUILD, resume=not fresh) as claim:
        from mapper.build import BuildOptions, build as run_build
        from mapper.sfm import SfmOptions

        options = BuildOptions(traversal=selection,
                               sfm=SfmOptions(seed=seed, init_min_inliers=init_min_inliers,
                                              init_min_angle_deg=init_min_angle, init_fallback=init_fallback,
                                              frame_matching=frame_matching),
                               calibration=calibration, camera=camera,
                               align_to=align_to, align_to_topic=align_to_topic, camera_mount=camera_mount,
                               progress=not quiet, fresh=fresh, cluster=cluster)
        options.sfm.retrieval.seed = seed
        options.keyframes.enabled, options.keyframes.max_gap = keyframes, max_keyframe_gap
        run_build(traversal[0] if walks is None else None, Path(out_dir), options, claimed=claim, walks=walks)


def site_walks(traversal, site_file, selection, calibration, camera, taken=()):
    """The walks of a site build (or the new walks of an extend): labels unique across them and ``taken``, in an
    order that does not depend on the order they were given."""
    from mapper.build import WalkSpec
    from mapper.walks import walk_inputs, walk_labels

    inputs = walk_inputs(list(traversal), calibration, camera, None, site_file)
    specs = []
    for walk, label in zip(inputs, walk_labels(inputs, taken)):
        chosen = selection
        if walk.topic:
            chosen = dataclasses.replace(selection, topic=walk.topic)
        # Absolute paths: the manifest keeps them for a later `lmap extend`, which may run from another folder.
        specs.append(WalkSpec(label=label, path=os.path.abspath(walk.path), traversal=chosen,
                              calibration=None if walk.calibration is None else os.path.abspath(walk.calibration),
                              camera=walk.camera,
                              align_to=None if walk.align_to is None else os.path.abspath(walk.align_to)))
    return sorted(specs, key=lambda w: w.label)


def check_out_outside(out_dir, walks) -> None:
    """OUT must not be one of the walks' folders or inside one (its frames would become outputs)."""
    out = Path(os.path.realpath(out_dir))  # real paths: a symlinked parent must not hide that they are one
    for walk in walks:
        source = Path(os.path.realpath(walk.path))
        if out == source or source in out.parents:
            raise click.UsageError(f"-o {out_dir} is inside walk {walk.label}'s input {walk.path}: give an OUT "
                                   "outside every input")


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap build walkA/ --calibration K.txt -o out/site
  lmap extend out/site walkB/ walkC/ -o out/site2
  lmap extend out/site2 --site new-wing.yaml -o out/site3
\b
OUT is read, never written. NEW_OUT gets OUT's walks (their own steps reused from OUT, not run again) and
the new ones, joined to OUT's model where they share verified matches: OUT's model is re-adjusted
with them, never rebuilt, and its frame (and a metric OUT's scale) is kept, unless --align-to moves
the whole site onto new priors. OUT's component stays the map even when a new walk is larger. The new walks get OUT's SfM, detector and landmark
options; only their inputs (--calibration, --camera, --site, --align-to, frame selection) are new.
Landmarks of OUT keep their ids in NEW_OUT. OUT's walks must still be readable where OUT's build read
them (their frames are cut again for the landmark patches).
""")
@click.argument("earlier", metavar="OUT", type=click.Path(exists=True, file_okay=False))
@click.argument("traversal", nargs=-1, type=click.Path(exists=True))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="The extended build's folder (not OUT): new, empty, or an earlier lmap build of its own.")
@click.option("--site", "site_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="A site file (docs/site-file.md) listing the new walks, instead of TRAVERSAL arguments.")
@camera_options
@traversal_options
@bag_options
@click.option("--align-to", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Pose priors (NAME or LABEL/NAME + 16 numbers, world_from_cam, metres): LABEL/NAME is that walk's "
                   "frame, a bare NAME every walk's frame of that name (OUT's walks too). The whole site is then "
                   "aligned to them (with OUT's own metric poses when OUT is metric).")
@click.option("--fresh", is_flag=True,
              help="Reuse nothing of an earlier run of NEW_OUT (OUT's walks are still reused from OUT).")
@cluster_options
@click.option("--quiet", is_flag=True, help="No progress bars (nor the tasks' done/total lines).")
@user_errors
def extend(earlier, traversal, out_dir, site_file, calibration, camera, frame_range, every, max_frames, max_pixels,
           topic, time_range, align_to, fresh, scheduler, workers, serial, quiet):
    """Add walks to an earlier build, into a new folder.

    OUT is a finished `lmap build` (of this lmap); TRAVERSAL as for `lmap build`. New walks' labels are made
    unique against OUT's.
    """
    from mapper import outdir

    if not traversal and not site_file:
        raise click.UsageError("give the new walks: TRAVERSAL arguments or --site FILE")
    if traversal and site_file:
        raise click.UsageError("give TRAVERSAL arguments or --site FILE, not both")
    # Real paths: OUT reached through a symlinked folder is still OUT (abspath would let -o replace it).
    old, new = Path(os.path.realpath(earlier)), Path(os.path.realpath(out_dir))
    if old == new or old in new.parents:
        raise click.UsageError(f"-o {out_dir} is {'OUT itself' if old == new else 'inside OUT'}: extend never writes "
                               "into the earlier build; give a new folder")
    selection = make_traversal_options(frame_range, every, max_frames, max_pixels, topic, time_range)
    cluster = make_cluster_options(scheduler, workers, serial)
    from mapper.extend import load_earlier

    earlier_site, options, old_walks = load_earlier(old)
    walks = site_walks(traversal, site_file, selection, calibration, camera, taken=[w.label for w in old_walks])
    from mapper.errors import InputError
    from mapper.walks import refuse_repeats

    try:  # a walk OUT already holds, given again: a usage error (exit 2)
        refuse_repeats([(w.path, w.traversal.topic) for w in walks], "the new walks",
                       held=[(w.path, w.traversal.topic, w.label) for w in old_walks])
    except InputError as error:
        raise click.UsageError(str(error)) from None
    check_out_outside(out_dir, walks + old_walks)
    with outdir.claim(out_dir, outdir.KIND_BUILD, resume=not fresh) as claim:
        from mapper.build import build as run_build

        options.align_to, options.progress, options.fresh = align_to, not quiet, fresh
        options.cluster = cluster  # where this run's steps run, not the earlier build's
        run_build(None, Path(out_dir), options, claimed=claim, walks=old_walks + walks, earlier=earlier_site)


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap report out/demo
  lmap report out/site && chromium out/site/report.html
\b
Writes OUT/report.html: one self-contained page (figures embedded, no network, no script) with the
trajectory and landmarks from above, the landmark gallery, seconds per stage, detector statistics,
SfM diagnostics (registered frames, gaps and why, reprojection error) and the map file's figures;
for a map of several walks, what changed (as `lmap changes OUT` lists it): each changed landmark's
patches from the earlier walks beside the latest walk's frame at its place (read from the walk's
recording, where the build read it), and the changes from above.
""")
@click.argument("out_dir", metavar="OUT", type=click.Path(file_okay=False))  # may be missing: a cut publish
@user_errors
def report(out_dir):
    """(Re)write the HTML report of a build folder from its files."""
    from export.report import write_report
    from mapper.outdir import recover_if_needed

    recover_if_needed(out_dir)
    written = write_report(Path(out_dir))
    click.echo(f"wrote {written} ({written.stat().st_size} bytes)")


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap detect samples/hololens-000/images -o out/detect --overlays
  lmap detect walk.mp4 --every 2 --max-frames 300 -o out/walk-detect
  lmap detect run.bag --topic /cam/image_raw --time 0:30 -o out/run-detect
\b
Writes OUT/detections.jsonl (one line per frame: frame, index, detected, points, boxes in frame
pixels), OUT/tracks.npz (points with track ids), OUT/detections_contact_sheet.png and, with
--overlays, OUT/overlays/ (every frame with its points and boxes drawn).
""")
@click.argument("traversal", type=click.Path(exists=True))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: new, empty, or an earlier `lmap detect` output holding only its own files "
                   "(replaced once this run has finished; staged in OUT.partial, locked by OUT.lock).")
@camera_options
@traversal_options
@bag_options
@click.option("--overlays", is_flag=True, help="Also draw every frame's points and boxes into OUT/overlays/.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@user_errors
def detect(traversal, out_dir, calibration, camera, frame_range, every, max_frames, max_pixels, topic, time_range,
           overlays, quiet):
    """Run the paper's live landmark detector on every frame of a traversal.

    FAST on an image pyramid on the first and every 5th frame, pyramidal Lucas-Kanade tracking in
    between, saliency map, clustering and landmark boxes on every frame, exactly as a robot runs it
    live. The detector works in pixels: a calibration, when given, is only checked against the frames.
    """
    from mapper import outdir
    from mapper.camera import resolve_camera
    from mapper.detect import run_detection
    from mapper.traversal import open_traversal

    selection = make_traversal_options(frame_range, every, max_frames, max_pixels, topic, time_range)
    with outdir.claim(out_dir, outdir.KIND_DETECT) as claim:  # staged and published like a build
        source = open_traversal(traversal, selection, frames_dir=claim.staging / "frames")
        if calibration or camera or source.carried_camera:
            resolve_camera(calibration, camera, source.width, source.height, source.carried_camera)
        summary = run_detection(source, claim.staging, overlays=overlays, progress=not quiet)
        claim.publish()
    click.echo(summary.moved_to(claim.out).format_summary())


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap info out/demo/map.lmap
  lmap info out/demo/map.lmap --json
\b
JSON keys: path, bytes, format, schema_version, tool_version, units, n_cameras, n_keyframes,
n_landmarks, n_views, n_points, n_patches, n_edges, landmarks_by_kind, edges_by_kind, bytes_by_table.
""")
@click.argument("map_path", metavar="MAP", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
@user_errors
def info(map_path, as_json):
    """What a map file holds: format version, units, counts and bytes.

    Checks the whole file first, like every command that opens a map (docs/map-format.md, "Rules").
    """
    from export.topomap import open_map

    with open_map(map_path) as reader:
        summary = reader.summary()
    click.echo(json.dumps(summary.to_dict(), indent=2) if as_json else summary.format_text())


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap validate out/demo/map.lmap
  lmap validate robot/maps/*.lmap     (stops at the first bad one)
""")
@click.argument("map_paths", metavar="MAP...", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False))
@user_errors
def validate(map_paths):
    """Check map files against every rule of docs/map-format.md: SQLite integrity, version, tables,
    meta, types, value ranges, finite numbers, rigid poses, unit vectors, histograms, patch PNGs
    (header before decoding), unique names, references, one ground.

    Prints "ok ..." per valid map; exits 1 with the first problem found and the rule it breaks.
    """
    from export.topomap import validate_map

    for map_path in map_paths:
        summary = validate_map(map_path)
        click.echo(f"ok {summary.path}: {summary.format} {summary.schema_version}, {summary.n_landmarks} "
                   f"landmarks, {summary.n_keyframes} keyframes, {summary.n_points} points, "
                   f"{summary.n_edges} edges")


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap changes out/site                  (the latest walk against the earlier ones)
  lmap changes out/site/map.lmap --json > changes.json
  lmap changes out/site --since 2026-03-02   (every walk after it against it and those before)
\b
Which walk is judged: the latest walk added (the highest walk id: in one `lmap build` of
several walks, the last by label, as plain text sorts: name walks so that this order is the
order of the surveys, e.g. by date 2026-03-02, 2026-03-09; after an `lmap extend`, the last
walk it added), against every earlier walk, as the build judged it. --since LABEL judges again, from the evidence the map stores, the walks
added after LABEL against LABEL and the walks before it (after an extend that added several
walks: --since the earlier map's last walk judges them all).
\b
Statuses (one line per landmark that is not stable, then a count of each):
  stable   found again where the judged walk expected it
  gone     the judged walk looked at its place as its earlier views did (distance, angle,
           not blocked by the map's points) and did not find it
  new      found only by the judged walk, at a place the earlier walks looked at
  moved    a gone and a new landmark that look alike (patches, descriptors); the line gives
           the displacement and the other landmark's id
  unknown  the judged walk did not look at its place (passed behind it, too far, or not at
           all): never called gone for that
expected: frames of the judged walk that looked at the place as the landmark's own views did;
found: those of them that found it (its points matched, or its box and patch test passed).
\b
JSON keys: map, units, walks, judged, against, since, comparable, landmarks (id, status,
walks: labels that found it, center, expected, found, earlier_expected, earlier_found,
displacement [dx, dy, dz] towards the partner's centre, distance, partner, place: old or new,
the last four null unless moved), summary (status -> count). A map of one walk has nothing to
compare (exit 0); a map file before 1.5 holds no evidence (exit 1: rebuild it).
""")
@click.argument("map_path", metavar="MAP", type=click.Path(exists=True))
@click.option("--since", "since", default=None, metavar="LABEL",
              help="Judge the walks added after LABEL (walk order) against LABEL and the walks before it "
                   "(default: the latest walk against all earlier ones, as stored by the build).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document instead of text.")
@user_errors
def changes(map_path, since, as_json):
    """What changed between the walks of a map: landmarks gone, new, moved, or not looked at.

    MAP is a map file or a build folder (OUT, holding map.lmap). The map is checked first, like every
    command that opens one.
    """
    from export.changes_view import UnknownWalkLabel, read_changes

    if Path(map_path).is_dir():
        from mapper.outdir import recover_if_needed

        recover_if_needed(map_path)  # a publish cut between its renames is finished (or rolled back) first
    try:
        view = read_changes(map_path, since)
    except UnknownWalkLabel as error:
        raise click.BadParameter(str(error), param_hint="'--since'") from None
    click.echo(json.dumps(view.to_dict(), indent=2) if as_json else view.format_text())


@main.command("export", context_settings=CONTEXT, epilog="""\b
Examples:
  lmap export out/demo/map.lmap --format glb -o demo.glb
  lmap export out/demo/map.lmap --format json -o demo.json --with-patches
  lmap export out/demo/map.lmap --format ply --colour-by landmark -o demo-points.ply
  lmap export out/demo/map.lmap --format pcd -o demo.pcd
  lmap export out/demo/map.lmap --format occupancy -o demo-grid.yaml --resolution 0.1 --max-height 0.8
  lmap export out/demo/map.lmap --format graph -o demo.graphml
\b
json:      meta, cameras, keyframes, landmarks (with views, points, patches), edges; SIFT
           descriptors are omitted, patch PNGs too unless --with-patches (base64).
glb:       landmark boxes coloured by kind (glTF extras: landmark_id, kind, size, num_views),
           camera path and frusta, points.
ply:       the landmark points (x y z double, red green blue, landmark_id).
pcd:       the landmark points as binary PCD (x y z float, packed rgb), for PCL / ROS tools.
occupancy: NAME.pgm + NAME.yaml (-o NAME.yaml names both), the grid ROS map_server and Nav2
           load, on the ground landmark's plane (free 254, occupied 0, unknown 205); the YAML
           adds map_from_grid (the grid frame in the map frame). Metric defaults: resolution
           0.05 m, obstacles 0.05..1.5 m above the floor, rays up to 5 m; an unscaled map
           needs all four options in map units. A map without a ground landmark is refused.
graph:     landmarks and keyframes as nodes; covisibility, route, observation and walk edges
           with weights; GraphML (.graphml) or node-link JSON (.json), or --graph-format.
""")
@click.argument("map_path", metavar="MAP", type=click.Path(exists=True, dir_okay=False))
@click.option("--format", "export_format", required=True,
              type=click.Choice(["json", "glb", "ply", "pcd", "occupancy", "graph"]), help="Output format.")
@click.option("-o", "--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output file (written to a temporary file, then renamed); an existing file is replaced only when it "
                   "is an lmap export of the same format. occupancy: NAME.yaml, with NAME.pgm beside it.")
@click.option("--with-patches", is_flag=True, help="json: include the patch images as base64 PNG.")
@click.option("--colour-by", type=click.Choice(["rgb", "landmark"]), default="rgb", show_default=True,
              help="ply: the points' own colours, or one colour per landmark.")
@click.option("--resolution", type=float, default=None,
              help="occupancy: cell side in map units [default: 0.05 on a metric map].")
@click.option("--min-height", type=float, default=None,
              help="occupancy: lowest obstacle point above the floor, map units [default: 0.05 on a metric map].")
@click.option("--max-height", type=float, default=None,
              help="occupancy: the robot's height: highest obstacle point above the floor, map units "
                   "[default: 1.5 on a metric map].")
@click.option("--max-range", type=float, default=None,
              help="occupancy: longest free ray from a keyframe to a floor point, map units [default: 5 on a metric "
                   "map].")
@click.option("--graph-format", type=click.Choice(["graphml", "json"]), default=None,
              help="graph: file format [default: from the suffix of -o, .graphml or .json].")
@user_errors
def export_command(map_path, export_format, out_path, with_patches, colour_by, resolution, min_height, max_height,
                   max_range, graph_format):
    """Export a map file as JSON, GLB (3-D scene), PLY or PCD (points), an occupancy grid or a graph."""
    from export.convert import export_map_file
    from export.graph import graph_format_of
    from export.occupancy import OccupancyOptions

    if export_format == "graph":
        try:
            graph_format_of(out_path, graph_format)
        except ValueError as error:
            raise click.BadParameter(str(error), param_hint="'-o' / '--out'") from None
    options = OccupancyOptions(resolution=resolution, min_height=min_height, max_height=max_height,
                               max_range=max_range)
    written = export_map_file(map_path, out_path, export_format, include_patches=with_patches,
                              colour_by=colour_by, occupancy_options=options, graph_format=graph_format)
    for file in written:
        click.echo(f"wrote {file} ({file.stat().st_size} bytes)")


@main.command("evaluate-map", context_settings=CONTEXT, epilog="""\b
Examples:
  lmap evaluate-map out/demo --gt samples/hololens-000/poses.txt
  lmap evaluate-map out/demo --gt poses.txt --json > eval.json
""")
@click.argument("out_dir", type=click.Path(file_okay=False))  # may be missing: a publish cut between renames
@click.option("--gt", "ground_truth", required=True, type=click.Path(exists=True, dir_okay=False),
              help="Ground-truth poses: NAME + 16 numbers (row-major world_from_cam) per line.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
@user_errors
def evaluate_map(out_dir, ground_truth, as_json):
    """Registered frames, longest unregistered run and ATE of a built map against ground truth.

    ATE is the RMSE of the camera centres after a Sim3 alignment of the map onto the ground truth.
    """
    from mapper.evaluate import evaluate_map as run_evaluate

    from mapper.outdir import recover_if_needed

    recover_if_needed(out_dir)
    result = run_evaluate(Path(out_dir), Path(ground_truth))
    click.echo(json.dumps(result.to_dict(), indent=2) if as_json else result.format())


LOCALIZE_LOG_SIGNATURE = b"# lmap localize: pycolmap's log"  # first bytes of RESULTS.pycolmap.log


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap localize out/site/map.lmap queries/ -o results.jsonl
  lmap localize out/site/map.lmap q1.jpg q2.jpg --calibration robot_cam.yaml -o results.jsonl
  lmap localize out/site/map.lmap walk.mp4 -o results-full.jsonl --against full
  lmap localize out/site/map.lmap queries/ -o results-full-guided.jsonl --against full --guided
  lmap localize out/site/map.lmap robot/ --calibration robot_cam.yaml --height-offset -1.1 -o results.jsonl
  lmap localize out/site/map.lmap run.bag --topic /cam/image_raw/compressed -o results.jsonl
  lmap localize out/site/map.lmap walk/ --sequence -o results.jsonl
\b
One JSON line per query: image, localized, world_from_cam (16 numbers, row-major, map frame) or
null, landmarks (ids recognised), nearest_keyframe, walk (the label of that keyframe's walk), inliers, time_ms, reason (when not localized);
with --sequence also method (global, tracked), tracking_lost (why tracking was dropped) and
tracked_points. A query that cannot be localized says why; it never gets a guessed pose. pycolmap's own log lines
go to RESULTS.pycolmap.log beside the results file (results.jsonl: results.pycolmap.log), not the
console.
""")
@click.argument("map_path", metavar="MAP", type=click.Path(exists=True, dir_okay=False))
@click.argument("queries", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("-o", "--out", "results_path", required=True, type=click.Path(dir_okay=False),
              help="Results file (JSON lines), written when every query is done; an existing file is replaced "
                   "only when it is an lmap results file.")
@camera_options
@click.option("--against", type=click.Choice(["landmarks", "full"]), default="landmarks", show_default=True,
              help="landmarks: the map file's landmark points, checked by landmark consistency; full: every "
                   "point of the SfM model beside the map with all its descriptors (the plain baseline).")
@click.option("--guided/--no-guided", default=None,
              help="When the first pass cannot localize a query, project the map's points with its first pose "
                   "and match them to nearby query features, then judge the pose again with the same checks. "
                   "[default: on for the landmark map; off for --against full, the plain baseline]")
@click.option("--height-offset", type=float, default=0.0, show_default=True, metavar="METRES",
              help="The query camera's height minus the survey camera's (a robot's camera at 0.5 m on a map walked "
                   "with the camera at 1.6 m: -1.1): the height check expects the map's heights moved by it. Metric "
                   "maps only (built with --align-to).")
@click.option("--no-height-check", "no_height_check", is_flag=True,
              help="Accept a pose at any camera height above the map's ground (the check refuses heights the "
                   "survey never had; it catches mirrored poses).")
@click.option("--max-pixels", type=click.IntRange(min=1), default=MAX_IMAGE_PIXELS, show_default=True,
              help="Refuse a query image whose header declares more pixels (width x height) than this, before "
                   "decoding it (a small file can declare a huge image).")
@click.option("--topic", default=None, metavar="NAME",
              help="The image topic of the ROS bags among QUERIES; needed only when a bag holds several.")
@click.option("--sequence", is_flag=True,
              help="QUERIES are one stream in recording order: after a localized frame the next is tracked (LK, "
                   "the pose predicted, the map's points matched near their projections, every inlier verified in "
                   "its frame, the same checks); the single-image path runs only at the start, when tracking is "
                   "lost and every --recheck frames. Each result says its method (global, tracked; lost with "
                   "--global-retry-every) and why "
                   "tracking was dropped (tracking_lost).")
@click.option("--recheck", type=click.IntRange(min=0), default=None, metavar="N",
              help="With --sequence: localize with the single-image path every N frames even while tracking "
                   "holds (0: only when tracking is lost). [default: 30]")
@click.option("--global-retry-every", "global_retry_every", type=click.IntRange(min=1), default=None, metavar="N",
              help="With --sequence, while lost: try the single-image path on every N-th frame only; the frames "
                   "between come back not localized (method lost) at almost no cost. Cuts a robot's CPU on long "
                   "lost stretches, and gives those frames up. [default: 1, every frame]")
@click.option("--query-scales", "query_scales", default=None, metavar="S1,S2,...",
              help="SIFT passes, coarse to fine: the query resized by each factor in turn until one localizes it "
                   "(0.6,1.0,2.0 adds the map's upsampled octave: more queries localized, ~400 ms for one that "
                   "fails every pass). [default: 0.6,1.0]")
@click.option("--keep-gone", "keep_gone", is_flag=True,
              help="Also match the landmarks the map's last walk judged gone, and the old places of moved ones "
                   "(lmap changes); by default they are left out, their points describing what is no longer there.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@user_errors
def localize(map_path, queries, results_path, calibration, camera, against, guided, height_offset, no_height_check,
             max_pixels, topic, sequence, recheck, global_retry_every, query_scales, keep_gone, quiet):
    """Localize query images against a prebuilt map.

    QUERIES are image files, image folders, videos or ROS bags (frames named SEC.NANOSEC). The camera defaults to the map's; give
    --calibration or --camera when the robot's camera differs.
    """
    import tempfile

    from export.files import check_overwritable, write_text_atomic
    from mapper.console import console, native_log_to
    from mapper.localize import (RESULTS_SIGNATURE, Localizer, LocalizeOptions, format_results_summary,
                                 localize_queries, query_images)

    if recheck is not None and not sequence:
        raise click.UsageError("--recheck applies to --sequence only (single images are all localized globally)")
    if global_retry_every is not None and not sequence:
        raise click.UsageError("--global-retry-every applies to --sequence only (single images are all localized "
                               "globally)")
    check_overwritable(results_path, RESULTS_SIGNATURE, "a results file")  # before the work, not after it
    log_path = Path(results_path).with_suffix(".pycolmap.log")
    check_overwritable(log_path, LOCALIZE_LOG_SIGNATURE, "a localize log")
    map_file = Path(map_path)
    if guided is None:
        guided = against == "landmarks"
    if against == "full" and (height_offset or no_height_check):
        raise click.UsageError("--height-offset and --no-height-check apply to the landmark map's height check; "
                               "--against full has none (its point map holds no ground)")
    options = LocalizeOptions(height_offset=height_offset, height_check=not no_height_check, keep_gone=keep_gone)
    if query_scales is not None:
        try:
            options.query_scales = tuple(float(v) for v in query_scales.split(","))
        except ValueError:
            raise click.BadParameter(f"{query_scales!r}: give factors separated by commas, e.g. 0.6,1.0",
                                     param_hint="--query-scales") from None
    if not guided:
        options.guided_radius_px = 0.0
    # Native code's stderr (pycolmap's glog, Ceres) goes to the log from here on; lmap's own lines (progress,
    # warnings) keep the terminal through mapper.console's descriptor, taken before fd 2 moves.
    console()
    log_path.parent.mkdir(parents=True, exist_ok=True)  # as the results file's writer does
    log_path.write_bytes(LOCALIZE_LOG_SIGNATURE + f" ({map_file} -> {results_path})\n".encode(errors="replace"))
    with native_log_to(log_path):
        if against == "full":
            from export.topomap import validate_map

            validate_map(map_file)  # the baseline reads the build's model beside the map, but only beside a valid map
            localizer = Localizer.from_full_model(map_file.parent, options)
        else:
            localizer = Localizer.from_map(map_file, options)
        if calibration or camera:
            from mapper.camera import query_camera

            localizer.set_camera(query_camera(calibration, camera, localizer.camera.width, localizer.camera.height))
        if sequence:
            from mapper.sequence import SequenceOptions

            chosen = {"recheck": recheck, "global_retry_every": global_retry_every}
            localizer.start_sequence(SequenceOptions(**{k: v for k, v in chosen.items() if v is not None}))
        with tempfile.TemporaryDirectory(prefix="lmap-queries-") as frames_dir:
            results = localize_queries(localizer, query_images(list(queries), Path(frames_dir), max_pixels, topic),
                                       progress=not quiet, max_pixels=max_pixels, sequence=sequence)
    write_text_atomic(Path(results_path), "".join(json.dumps(r.to_record()) + "\n" for r in results))
    click.echo(format_results_summary(results))


@main.command(context_settings=CONTEXT, epilog="""\b
Examples:
  lmap evaluate results.jsonl --gt poses.txt
  lmap evaluate results.jsonl --gt poses.txt --map out/site/map.lmap --json
""")
@click.argument("results_path", metavar="RESULTS", type=click.Path(exists=True, dir_okay=False))
@click.option("--gt", "ground_truth", required=True, type=click.Path(exists=True, dir_okay=False),
              help="Ground-truth poses of the queries: NAME + 16 numbers (row-major world_from_cam).")
@click.option("--map", "map_path", type=click.Path(exists=True), default=None,
              help="The map (map.lmap or its build folder): Sim3-align its keyframes onto the ground truth "
                   "first (needed when the map was not built with --align-to on the same frame).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
@user_errors
def evaluate(results_path, ground_truth, map_path, as_json):
    """Localization errors against ground truth: medians, recall at (0.05 m, 5 deg), (0.10 m, 5 deg),
    (0.25 m, 5 deg), (0.5 m, 10 deg), gross errors and failures (counted as failures), then each gross error
    by query with its error (m, deg) and each failure with its reason (--json: gross_error_queries,
    failed_queries)."""
    from mapper.evaluate import evaluate_localization, map_keyframe_poses

    keyframes = map_keyframe_poses(Path(map_path)) if map_path else None
    result = evaluate_localization(Path(results_path), Path(ground_truth), keyframes)
    click.echo(json.dumps(result.to_dict(), indent=2) if as_json else result.format())


if __name__ == "__main__":
    main()
