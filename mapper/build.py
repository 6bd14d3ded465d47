"""``lmap build``: one recorded walk in, one map folder out.

The pipeline reads as a list of steps (:func:`build_into`), run by one runner (``mapper.steps``) that
fingerprints each step's inputs and options, reuses what an earlier run of the same OUT already made (a
failed or killed run's ``OUT.partial``, or the published OUT; ``--fresh``: nothing), times it and records it.
What depends on one walk alone lives in ``OUT.partial/walks/LABEL/`` (features.db, database.db, model/,
detections.jsonl, tracks.npz, decoded frames); the site's outputs (map.lmap, sparse/, keyframes.txt, ...) at
the top. Everything is written into that staging folder beside OUT (marked as lmap's) and swapped in as OUT
only when every output exists, with ``manifest.json`` written last: an interrupted or failed run never leaves
an OUT that looks complete (its logs stay in ``OUT.partial``). Ownership, the lock and the publish are
``mapper.outdir``'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from export.buildfiles import MANIFEST_FILE, TOOL
from export.glb import export_glb
from export.occupancy import occupancy_grid, write_occupancy
from export.pcd import write_pcd
from export.report import write_report
from export.schema import SCHEMA_VERSION
from export.topomap import write_map
from landmarks.changes import ChangeOptions
from landmarks.landmark_options import LandmarkOptions
from landmarks.options import DetectorOptions
from mapper import __version__, outdir, sfm
from mapper.camera import CameraModel, resolve_camera
from mapper.cluster import ClusterOptions, open_executor
from mapper.console import info, warn
from mapper.detect import read_detections, read_tracks, run_detection
from mapper.keyframes import KeyframeOptions, select_keyframes
from mapper.sfm import RegistrationOptions, SiteOptions
from mapper.landmark_step import build_landmarks
from mapper.errors import InputError, LmapError
from export.files import write_text_atomic
from export.style import format_bytes
from mapper.poses import common_centres, format_pose_lines, match_priors, read_pose_file, robust_umeyama
from mapper.steps import Content, Produced, Step, StepRunner, canonical_json, clone_or_copy, remove_path
from mapper.traversal import LIST_EXTENSIONS, Traversal, TraversalOptions, longest_missing_run, open_traversal

if TYPE_CHECKING:
    from mapper.site_steps import EarlierSite

DEPENDENCIES = ("pycolmap", "opencv-contrib-python-headless", "open3d", "scikit-learn", "numpy", "scipy",
                "trimesh", "click", "matplotlib", "pyyaml")


@dataclass(kw_only=True)
class BuildOptions:
    """Everything ``lmap build`` can be told."""

    traversal: TraversalOptions = field(default_factory=TraversalOptions)
    sfm: sfm.SfmOptions = field(default_factory=sfm.SfmOptions)
    calibration: str | None = None  # calibration file (K text, OpenCV YAML/XML, ROS camera_info)
    camera: str | None = None  # "MODEL W H p1,p2,..." in COLMAP's convention
    detector: DetectorOptions = field(default_factory=DetectorOptions)  # the live detector (paper 3.1)
    landmarks: LandmarkOptions = field(default_factory=LandmarkOptions)  # views -> landmarks (paper 3, 3.2)
    changes: ChangeOptions = field(default_factory=ChangeOptions)  # what changed between walks (issue 15)
    keyframes: KeyframeOptions = field(default_factory=KeyframeOptions)  # which frames SfM maps (the tracker's rule)
    registration: RegistrationOptions = field(default_factory=RegistrationOptions)  # the other frames, by PnP
    site: SiteOptions = field(default_factory=SiteOptions)  # two or more walks: how they are joined
    align_to: str | None = None  # pose priors (NAME + 16 numbers, world_from_cam, metres) to Sim3-align to
    align_to_topic: str | None = None  # a bag's Odometry/PoseStamped topic, interpolated per frame, as the priors
    camera_mount: str | None = None  # "X,Y,Z,QX,QY,QZ,QW" base_from_camera for align_to_topic (None: /tf_static)
    progress: bool = True  # progress bars on stderr
    fresh: bool = False  # reuse no step of an earlier run (--fresh); default: reuse every step whose fingerprint matches
    cluster: ClusterOptions = field(default_factory=ClusterOptions)  # where the walks' steps run (embedded Dask cluster)


@dataclass
class Alignment:
    """How the map was moved onto the pose priors."""

    source: str
    frames_used: int
    frames_rejected: int
    scale: float
    residual_rmse: float  # metres, camera centres after alignment (inliers)
    residual_max: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class BuildResult:
    out_dir: Path
    manifest: dict


@dataclass
class BuildProgress:
    """What a build has done so far, stage by stage: what a failed build's manifest and report show."""

    stages: list[dict] = field(default_factory=list)  # {"stage", "seconds", "figures"}, in the order they ran
    current: str | None = None  # the stage running now (the one a failure stopped)
    context: dict = field(default_factory=dict)  # "input", "camera" once known
    record: Callable[["BuildProgress"], None] | None = None  # called at each start and finish (None: nothing)
    _started: float = 0.0
    _running: list = field(default_factory=list)  # (stage, started) of each stage running now (walks run at once)

    def start(self, stage: str) -> None:
        self._running.append((stage, time.perf_counter()))
        self.current, self._started = self._running[-1]
        if self.record:
            self.record(self)

    def finish(self, stage: str, seconds: float, status: str = "ran", **figures) -> None:
        self.stages.append({"stage": stage, "seconds": round(seconds, 3), "figures": figures, "status": status})
        at = next((k for k, (name, _) in enumerate(self._running) if name == stage), None)
        if at is not None:
            del self._running[at]
        self.current, self._started = self._running[-1] if self._running else (None, 0.0)
        if self.record:
            self.record(self)

    def elapsed(self) -> float:
        return time.perf_counter() - self._started if self.current else 0.0


@dataclass(kw_only=True)
class WalkSpec:
    """One walk of a build: its traversal and what is said about it alone (a site file's entry, or the command line's
    options for every walk). Options of the whole build (SfM, detector, landmarks) are ``BuildOptions``'."""

    label: str  # its folder under OUT/walks/ and, in a build of two or more walks, the LABEL/ of its frames' names
    path: str  # the traversal: image folder, video, list file or bag, as given
    traversal: TraversalOptions = field(default_factory=TraversalOptions)  # which frames of it
    calibration: str | None = None  # calibration file (None: BuildOptions.calibration)
    camera: str | None = None  # "MODEL W H p1,p2,..." (None: BuildOptions.camera)
    align_to: str | None = None  # pose priors of this walk alone, bare or LABEL/ names (None: none of its own)

    def to_dict(self) -> dict:
        return {**asdict(self), "traversal": traversal_dict(self.traversal)}


def single_walk(traversal_path: str | Path, options: BuildOptions) -> WalkSpec:
    """The one walk of ``lmap build TRAVERSAL``: every input option is the command line's."""
    return WalkSpec(label=walk_label(traversal_path), path=os.path.abspath(traversal_path), traversal=options.traversal,
                    calibration=options.calibration and os.path.abspath(options.calibration), camera=options.camera,
                    align_to=options.align_to and os.path.abspath(options.align_to))


def build(traversal_path: str | Path | None, out_dir: str | Path, options: BuildOptions,
          claimed: outdir.Claim | None = None, walks: list[WalkSpec] | None = None,
          earlier: "EarlierSite | None" = None) -> BuildResult:
    """Build into OUT's staging folder under OUT's lock and publish it (``mapper.outdir``: OUT is replaced
    only when it is provably an earlier lmap build, and only once this one has finished). ``claimed``: OUT
    already claimed by the caller (the CLI claims it before its slow imports, so a busy OUT refuses at once).
    Steps whose fingerprint matches are reused from the staging folder an earlier run left or from the
    published OUT (``mapper.steps``), unless ``options.fresh``. ``walks``: the walks of a site build (two or
    more, or one with ``earlier``); None: the one walk ``traversal_path`` with the options' inputs.
    ``earlier``: ``lmap extend``'s earlier build (``mapper.site_steps.EarlierSite``), joined as the anchor."""
    try:
        options.changes.validate()  # out of range: one error line before any work, not a failed landmark step
    except ValueError as error:
        raise InputError(str(error)) from None
    walks = walks if walks is not None else [single_walk(traversal_path, options)]
    described = walks[0].path if len(walks) == 1 else [w.path for w in walks]
    with (contextlib.nullcontext(claimed) if claimed
          else outdir.claim(out_dir, outdir.KIND_BUILD, resume=not options.fresh)) as claim:
        # The staging folder's manifest.json says how far the build got at every stage (status "running"), so
        # that even a killed build leaves its progress for `lmap report OUT.partial`; the last one replaces it.
        progress = BuildProgress(record=lambda p: write_text_atomic(
            claim.staging / MANIFEST_FILE, json.dumps(progress_manifest(claim.staging, claim.build_id, described,
                                                                   options, p, walks=walks), indent=2) + "\n"))
        sources = [] if options.fresh or claim.previous_build() is None else [claim.out]
        if earlier is not None:
            sources.append(earlier.out)  # the earlier build's walks: their steps are reused from there
        try:
            manifest = build_into(claim.staging, claim.build_id, described, options, progress, sources, walks=walks,
                                  earlier=earlier)
            if earlier is not None:
                check_earlier_unchanged(earlier)
        except (Exception, KeyboardInterrupt) as error:  # the staging folder explains it (its report), under the lock
            report_failed_build(claim.staging, claim.build_id, described, options, progress, error, walks=walks)
            raise
        claim.publish()
    print_summary(claim.out, manifest)
    return BuildResult(claim.out, manifest)


def check_earlier_unchanged(earlier: "EarlierSite") -> None:
    """An extend read OUT without holding OUT's lock (a build of OUT may run meanwhile): OUT must still be the build
    it read, else the new map mixes two builds and is not published."""
    manifest = outdir.read_manifest_tool(earlier.out)
    if manifest is None or manifest.get("build_id") != earlier.build_id:
        raise InputError(f"{earlier.out} changed while this extend read it (another build replaced it); nothing was "
                         "published: run the extend again")


@dataclass
class WalkBuilt:
    """What a walk's own steps gave: what the site steps (or the one-walk map) go on from."""

    spec: WalkSpec
    folder: Path  # OUT.partial/walks/LABEL
    traversal: Traversal
    camera: CameraModel
    priors: dict[str, np.ndarray] | None  # its own pose priors by its bare names (None: none)
    priors_source: str | None
    frames: Content  # the traversal with its digest
    keyframes: dict  # the keyframes step's record
    features: dict
    registration: dict
    detection: dict


def walk_input(runner: StepRunner, spec: WalkSpec, options: BuildOptions, staging: Path, progress: BuildProgress,
               site: bool = False) -> tuple:
    """A walk's input read and checked (:func:`read_input`), and its frames' digest: every walk's before any walk's
    work; a task of the executor (a video's or a bag's frames decoded on a worker, into the walk's folder).
    (traversal, camera, priors, priors' source, digest)"""
    walk = staging / WALKS_DIR / spec.label
    *read, context = runner.call("read_input", read_walk, walk=spec.label, args=(spec, options, walk, site),
                                 task=decodes_frames(spec.path))
    progress.context.update(context)
    return tuple(read)


def decodes_frames(path: str | Path) -> bool:
    """Whether reading the walk decodes its frames (a video, a bag: a task of its own) rather than reading an image
    folder's or a list's headers (quicker here than a task)."""
    from mapper.bags import is_bag

    path = Path(path)
    return is_bag(path) or (path.is_file() and path.suffix.lower() not in LIST_EXTENSIONS)


def read_walk(spec: WalkSpec, options: BuildOptions, walk: Path, site: bool) -> tuple:
    """:func:`read_input` and the frames' digest (every frame, hashed once), with what the build's progress is told
    (the input, the camera): ((traversal, camera, priors, priors' source, digest, context), figures)."""
    (traversal, camera, priors, priors_source), figures, context = read_input(spec, options, walk, site)
    return (traversal, camera, priors, priors_source, traversal.fingerprint(), context), figures


WALK_STAGES = ("read_input", "detect_landmarks", "keyframes", "features", "matching", "mapping", "registration")


@contextlib.contextmanager
def small_in_process(executor, cluster: ClusterOptions, frames: int):
    """The executor of the walks' steps: in this process when the walks to build hold fewer than
    ``cluster.min_frames`` frames together and the embedded cluster has not started (nor been asked for by a worker
    count): its start would cost more than running the walks at once saves."""
    from mapper.cluster import SerialExecutor, using

    if (executor.distributed and not executor.started and cluster.scheduler is None and cluster.workers is None
            and frames < cluster.min_frames):
        with using(SerialExecutor(processes=True)) as serial:
            yield serial
    else:
        yield executor


def for_each_walk(executor, walks: list[WalkSpec], work: Callable[[WalkSpec], object]) -> list:
    """``work(walk)`` for every walk, the results in the walks' order: one after the other here (serial), or each
    walk's chain from a thread of its own, every thread blocking on its own tasks (a cluster: the walks' steps run
    at once). The first failure stops the others (their running tasks are cancelled) and is raised."""
    if not executor.distributed or len(walks) < 2:
        return [work(spec) for spec in walks]
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    with ThreadPoolExecutor(len(walks), thread_name_prefix="lmap-walk") as pool:
        futures = [pool.submit(work, spec) for spec in walks]
        try:
            done, _ = wait(futures, return_when=FIRST_EXCEPTION)
            failed = next((f for f in futures if f in done and f.exception() is not None), None)
            if failed is not None:
                executor.abort.set()
                raise failed.exception()
            return [f.result() for f in futures]
        except BaseException:
            executor.abort.set()  # Ctrl-C or a failure: every walk's thread gives up its wait
            raise


def walk_steps(runner: StepRunner, spec: WalkSpec, options: BuildOptions, staging: Path,
               progress: BuildProgress, read: tuple) -> WalkBuilt:
    """A walk's own steps, into ``OUT.partial/walks/LABEL/``: the live detector, the keyframes, SIFT, matching,
    mapping the keyframes, registering the other frames, from ``read`` (:func:`walk_input`). Nothing here looks at
    another walk (GUIDE.md section 9), so each walk's steps are reused alone."""
    label = spec.label
    walk = staging / WALKS_DIR / label
    run = StepContext(log=staging / "logs" / "pycolmap.log", progress=options.progress, walk=walk)

    traversal, camera, priors, priors_source, digest = read
    frames = Content(traversal, digest)  # every frame's name and bytes
    camera_input = Content(camera, canonical_json(camera.to_dict()))

    # The live detector first: its tracker's points choose the keyframes that SfM maps (mapper.keyframes).
    detection = runner.run(Step(
        name="detect_landmarks", walk=label, out_dir=walk, run=detection_step, options=(options.detector, run),  # 1 core
        key=options.detector, inputs={"frames": frames}, outputs=DETECTION_OUTPUTS))
    keyframes = runner.run(Step(
        name="keyframes", walk=label, out_dir=walk, run=keyframes_step, options=options.keyframes,
        inputs={"frames": frames, "tracks": Produced(walk / DETECTION_OUTPUTS[1])}, after=("detect_landmarks",)))
    keyframe_names = keyframes["selection"]["names"]
    # Every frame's SIFT. Only when the frames between keyframes get cheaper SIFT, or are tracked from the
    # keyframes instead (frame_matching "tracks"), does the choice of keyframes decide the features; otherwise a
    # change of keyframe options reuses them.
    tracked = options.sfm.tracked_frames()
    by_keyframes = options.sfm.cheaper_frame_sift() or tracked
    features = runner.run(Step(
        name="features", walk=label, out_dir=walk, run=features_step, options=(options.sfm, run), cores=None,
        key=sfm_fields(options.sfm, SFM_FEATURE_FIELDS),
        inputs={"frames": frames, "camera": camera_input, **({"keyframes": keyframe_names} if by_keyframes else {})},
        after=("keyframes",) if by_keyframes else (), outputs=(FEATURES_DB,) + ((FRAME_TRACKS,) if tracked else ())))
    matching = runner.run(Step(
        name="matching", walk=label, out_dir=walk, run=matching_step, options=(options.sfm, run), cores=None,
        key=sfm_fields(options.sfm, SFM_MATCHING_FIELDS), inputs={"frames": frames, "keyframes": keyframe_names},
        after=("features", "keyframes"), outputs=(DATABASE,)))
    mapping = runner.run(Step(
        name="mapping", walk=label, out_dir=walk, run=mapping_step, options=(options.sfm, run),
        key=sfm_fields(options.sfm), inputs={"frames": frames, "camera": camera_input, "keyframes": keyframe_names,
                                             "match_counts": matching["counts"]},
        after=("features", "matching", "keyframes"), outputs=(WALK_MODEL,)))
    if mapping["sfm"].get("fallback") and runner.status[f"{label}/mapping"] == "reused":
        warn(mapping["sfm"]["fallback"]["message"])  # the weak start is said on every build that uses it
    registration = runner.run(Step(
        name="registration", walk=label, out_dir=walk, run=registration_step, cores=None,
        options=(options.sfm, options.registration, run), key=(sfm_fields(options.sfm), options.registration),
        inputs={"frames": frames, "camera": camera_input, "keyframes": keyframe_names,
                "model": Produced(walk / WALK_MODEL), "database": Produced(walk / DATABASE), "sfm": mapping["sfm"],
                **({"tracks": Produced(walk / FRAME_TRACKS)} if tracked else {})},
        after=("features", "keyframes", "matching", "mapping"), outputs=(REGISTERED_MODEL,)))
    return WalkBuilt(spec=spec, folder=walk, traversal=traversal, camera=camera, priors=priors,
                     priors_source=priors_source, frames=frames, keyframes=keyframes, features=features,
                     registration=registration, detection=detection)


def build_into(staging: Path, build_id: str, traversal_path: str | Path | list, options: BuildOptions,
               progress: BuildProgress | None = None, sources: list[Path] | None = None,
               walks: list[WalkSpec] | None = None, earlier: "EarlierSite | None" = None) -> dict:
    """Every output of a build, written into ``staging`` (marked by lmap; new, or what an earlier run of this
    OUT left), the manifest last; returns it. The build is the list of steps below, run by one
    :class:`mapper.steps.StepRunner`; ``progress`` records each stage's seconds and figures as it finishes (for
    a failed build's report); ``sources``: finished builds to reuse step outputs from (the published OUT).
    ``walks`` / ``earlier``: as :func:`build`; two or more walks (or an earlier build) go on to the site steps
    (``mapper.site_steps``)."""
    progress = progress if progress is not None else BuildProgress()
    walks = walks if walks is not None else [single_walk(traversal_path, options)]
    # --fresh reuses nothing of this OUT (its sources were left out for it); an extend's earlier build is still a
    # source: its walks are what an extend adds to, never run again.
    runner = StepRunner(staging, sources=sources or [], fresh=options.fresh and earlier is None, progress=progress,
                        versions=dependency_versions())
    runner.begin()  # what an earlier run left: reusable step outputs stay, everything else goes
    runner.say_tasks = options.progress
    started = time.perf_counter()
    (staging / "logs").mkdir(exist_ok=True)
    # In label order: the same walks given in another order run the same steps in the same order.
    site = len(walks) > 1 or earlier is not None
    walks = sorted(walks, key=lambda w: w.label)
    seen = [Path(w.path) for w in walks] + [Path(p) for w in walks for p in (w.calibration, w.align_to) if p]
    own = sum(1 for w in walks if earlier is None or w.label not in earlier.frame_digests)  # an extend's: reused
    with open_executor(options.cluster, staging, seen, quiet=not options.progress, walks=own) as executor:
        runner.executor = executor
        for stage in WALK_STAGES:  # the console's "stage: done/total tasks"
            runner.expect_tasks(stage, sum(1 for w in walks if decodes_frames(w.path)) if stage == "read_input"
                                else len(walks))
        inputs = for_each_walk(executor, walks, lambda spec: walk_input(runner, spec, options, staging, progress,
                                                                         site))
        if site:  # the site's pose priors (and an extend's earlier walks) are checked before any walk's work
            from mapper.site_steps import check_earlier_frames, site_priors_of

            if earlier is not None:
                check_earlier_frames(earlier, walks, [read[4] for read in inputs])
            priors = site_priors_of(walks, [read[0] for read in inputs], [read[2] for read in inputs], options,
                                    earlier)
        frames = sum(len(read[0].frames) for spec, read in zip(walks, inputs)
                     if earlier is None or spec.label not in earlier.frame_digests)
        with small_in_process(executor, options.cluster, frames) as executor:
            runner.executor = executor
            built = for_each_walk(executor, walks, lambda spec, reads=dict(zip((w.label for w in walks), inputs)):
                                  walk_steps(runner, spec, options, staging, progress, reads[spec.label]))
    if site:
        from mapper.site_steps import site_into

        return site_into(runner, staging, build_id, built, options, progress, started, earlier, priors)
    (one,) = built
    traversal, camera, priors, priors_source, frames = one.traversal, one.camera, one.priors, one.priors_source, one.frames
    label, walk = one.spec.label, one.folder
    run = StepContext(log=staging / "logs" / "pycolmap.log", progress=options.progress, walk=walk)
    keyframes, registration, detection = one.keyframes, one.registration, one.detection

    model_step = "registration"
    alignment = None
    if priors is not None:
        alignment = runner.run(Step(
            name="alignment", out_dir=staging, run=alignment_step, options=priors_source,
            inputs={"model": Produced(walk / REGISTERED_MODEL), "priors": Content(priors, priors_digest(priors))},
            after=("registration",), outputs=("sparse",)))["alignment"]
        model_step = "alignment"
    map_model = staging / "sparse" if priors is not None else walk / REGISTERED_MODEL
    units = "metres" if priors is not None else "unscaled"
    landmark_options = LandmarksStep(landmarks=options.landmarks, units=units, source=str(traversal.source),
                                     source_sha256=frames.digest, detector=options.detector,
                                     sift={"max_num_features": options.sfm.max_num_features,
                                           "sift_peak_threshold": options.sfm.sift_peak_threshold},
                                     # every field, as a site build's: one walk compares nothing, so a changed
                                     # judging option reruns this step for the same map (seconds; one rule)
                                     changes=options.changes)
    landmarks = runner.run(Step(
        name="landmarks_and_map", out_dir=staging, run=landmarks_step, options=(landmark_options, run),
        key=landmark_options, inputs={"frames": frames, "model": Produced(map_model), "database": Produced(walk / DATABASE),
                "detections": Produced(walk),
                # the map's keyframe times (a list file's first column): not in the frames' digest (names, bytes)
                "timestamps": [f.timestamp for f in traversal.frames],
                # the map's one walk, labelled as the build labels it (walks/LABEL/, localize's "walk")
                "walks": [{"label": label, "source": str(traversal.source), "frames": len(traversal.frames),
                           "component": 0}]},
        after=(model_step, "matching", "detect_landmarks"), outputs=LANDMARK_OUTPUTS))
    written = runner.run(Step(
        name="write_outputs", out_dir=staging, run=write_outputs_step, options=units,
        inputs={"frames": frames, "model": Produced(map_model)}, after=(model_step,),
        outputs=("keyframes.txt", "points.ply") + (() if priors is not None else ("sparse",))))
    runner.finish()  # records of steps this build no longer has go, with their outputs

    seconds = {s["stage"]: s["seconds"] for s in progress.stages}
    seconds["total"] = time.perf_counter() - started
    manifest = make_manifest(traversal, camera, options, frames.digest, registration["sfm"], alignment, seconds,
                             written["registered_names"])
    manifest["sfm"]["keyframes"] = keyframes["selection"]  # which registered frames SfM mapped, why, how far apart
    manifest["sfm"]["registration"] = registration["registration"]  # the other frames, registered by PnP
    manifest["build_id"] = build_id  # the same id as the folder's marker: proof that lmap wrote both
    manifest["steps"] = runner.entries  # per step: "ran" or "reused", its fingerprint, seconds
    manifest["walks"] = [walk_entry(one, len(written["registered_names"]), component=0, joined=False,
                                    reason="only walk")]
    manifest["landmarks"] = landmarks["summary"]
    manifest["map_file"] = {"path": "map.lmap", **landmarks["map_file"]}
    manifest["detection"] = detection["summary"]
    manifest["outputs"].update({k: v for k, v in walk_outputs(label).items() if k != "frames"})
    if traversal.image_dir.is_relative_to(staging):  # a video's or a bag's frames, decoded into the walk's folder
        manifest["outputs"]["frames"] = traversal.image_dir.relative_to(staging).as_posix() + "/"
    return finish_manifest(staging, manifest, landmarks["navigation_outputs"])


def finish_manifest(staging: Path, manifest: dict, navigation_outputs: dict) -> dict:
    """The last of a build: the navigation outputs and the report in the manifest, the report, then the manifest
    itself (last: its presence says the build finished)."""
    manifest["outputs"].update(navigation_outputs)
    manifest["outputs"]["report"] = "report.html"
    t0 = time.perf_counter()
    write_report(staging, manifest)
    manifest["seconds"]["report"] = round(time.perf_counter() - t0, 3)
    write_text_atomic(staging / MANIFEST_FILE, json.dumps(manifest, indent=2) + "\n")
    return manifest


# ------------------------------------------------------------------------------------------------- steps
# Each step: (options, inputs, its output folder) -> a small JSON-able record (mapper.steps). "figures" are what
# the stages table of the report shows.

WALKS_DIR = Path("walks")  # OUT/walks/LABEL/: everything that depends on one walk alone (GUIDE.md section 9)
FEATURES_DB = "features.db"  # COLMAP database after feature extraction (cameras, images, keypoints, descriptors)
FRAME_TRACKS = "frame_tracks.npz"  # frame_matching "tracks": the tracked frames' matches (mapper.frame_tracks)
DATABASE = "database.db"  # the same plus matches and verified geometries: matching works on its own copy
WALK_MODEL = "model"  # the walk's COLMAP model as mapping made it from the keyframes (SfM frame)
REGISTERED_MODEL = "registered_model"  # the same with every other frame registered into it (OUT/sparse: map frame)
DETECTION_OUTPUTS = ("detections.jsonl", "tracks.npz", "detections_contact_sheet.png")
LANDMARK_OUTPUTS = ("map.lmap", "map.glb", "landmarks_gallery.png", "landmarks_topdown.png", "landmarks_summary.json",
                    "points.pcd")
# Which SfmOptions decide which step's outputs. A field in none of these sets (a new one) enters every step's
# fingerprint: a stale cache is wrong, a missed reuse is only slower. num_threads is how many cores, not what
# comes out (every frame and every pair is computed alone).
SFM_FEATURE_FIELDS = {"max_num_features", "sift_peak_threshold", "frame_first_octave", "frame_max_num_features",
                      "frame_min_features", "frame_matching", "frame_tracks"}
SFM_MATCHING_FIELDS = {"seed", "pairs_per_frame", "sequential_overlap", "long_links", "retrieval", "min_pair_inliers",
                       "match_block_size"}
SFM_NOT_OUTPUTS = {"num_threads", "segment_workers"}  # segments map the same in one process or several (a test)
SFM_MAPPING_FIELDS = {"mapping_threads", "refine_intrinsics", "init_min_inliers", "init_good_angle_deg",
                      "init_min_angle_deg", "init_max_forward_motion", "init_calibrated_only", "init_fallback",
                      "fallback_min_inliers", "fallback_min_angle_deg", "fallback_max_forward_motion",
                      "abs_pose_min_inliers",
                      "min_fragment_frames", "bridge_margin", "max_fragments", "bridge_min_inliers",
                      "global_ba_rounds", "max_reprojection_error", "segment_frames", "segment_overlap",
                      "segment_ba_rounds", "segment_ba_max_iterations"}
# Fields added after builds were cached, with the value those builds ran with (sfm_fields leaves them out then)
SFM_BEFORE_FIELDS = {"frame_matching": "sift", "init_calibrated_only": False}
GENERIC_FOLDER_NAMES = {"images", "image", "frames", "rgb", "color", "colour", "imgs", "img", "cam0", "data"}


def walk_label(traversal_path: str | Path) -> str:
    """The walk's folder name under OUT/walks/: the input's name without its extension (a generic folder name
    such as ``images`` or ``frames`` takes its parent's: samples/hololens-000/images -> hololens-000), every
    character but letters, digits, '.', '_' and '-' as '_', at most 64 characters; "walk" when nothing is left."""
    path = Path(os.path.abspath(traversal_path))
    name = path.stem if path.is_file() else path.name
    if name.lower() in GENERIC_FOLDER_NAMES and path.parent.name:
        name = path.parent.name
    label = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-")[:64]
    return label or "walk"


def walk_outputs(label: str) -> dict[str, str]:
    """The manifest's ``outputs`` entries of one walk's files (relative to OUT)."""
    folder = (WALKS_DIR / label).as_posix()
    return {"database": f"{folder}/{DATABASE}", "features": f"{folder}/{FEATURES_DB}",
            "walk_model": f"{folder}/{WALK_MODEL}/", "detections": f"{folder}/{DETECTION_OUTPUTS[0]}",
            "tracks": f"{folder}/{DETECTION_OUTPUTS[1]}", "frames": f"{folder}/frames/", "logs": "logs/"}


def walk_entry(walk: "WalkBuilt", registered: int, *, component: int, joined: bool, reason: str) -> dict:
    """The manifest's ``walks`` item of one walk: what it is, where its files are, how much of it the map holds, and
    what ``lmap extend`` needs to take it up again (``input``)."""
    return {"label": walk.spec.label, "folder": (WALKS_DIR / walk.spec.label).as_posix(),
            "source": str(walk.traversal.source), "kind": walk.traversal.kind, "frames": len(walk.traversal.frames),
            "keyframes": len(walk.keyframes["selection"]["names"]), "registered": registered, "component": component,
            "joined": joined, "reason": reason, "features": walk.features["figures"]["features"],
            "camera": walk.camera.to_dict(), "sha256": walk.frames.digest, "input": walk.spec.to_dict()}


def sfm_fields(options: sfm.SfmOptions, fields: set[str] | None = None) -> dict:
    """The SfmOptions that decide a step's outputs: ``fields`` plus every unclassified field (None: all that
    decide outputs)."""
    data = asdict(options)
    # A field at the value every build had before the field existed is left out, so that those builds' steps
    # are still reused; the tracking options only count when frames are tracked.
    data = {k: v for k, v in data.items() if k not in SFM_BEFORE_FIELDS or v != SFM_BEFORE_FIELDS[k]}
    if not options.tracked_frames():
        data.pop("frame_tracks", None)
    classified = SFM_FEATURE_FIELDS | SFM_MATCHING_FIELDS | SFM_MAPPING_FIELDS | SFM_NOT_OUTPUTS
    return {k: v for k, v in data.items()
            if k not in SFM_NOT_OUTPUTS and (fields is None or k in fields or k not in classified)}


@dataclass(kw_only=True)
class StepContext:
    """Where a build's steps log and whether they draw progress bars (never fingerprinted: not results)."""

    log: Path  # pycolmap's log
    progress: bool  # progress bars on stderr
    walk: Path  # the walk's folder


@dataclass(kw_only=True)
class LandmarksStep:
    landmarks: LandmarkOptions  # views -> landmarks
    units: str  # "metres" (aligned to metric priors) or "unscaled"
    source: str  # the input, as the map file's meta says
    source_sha256: str  # the frames' fingerprint, as the map file's meta says
    detector: DetectorOptions = field(default_factory=DetectorOptions)  # recorded in the map for the localizer
    sift: dict = field(default_factory=dict)  # the SIFT options the map's descriptors had, recorded in the map
    changes: ChangeOptions = field(default_factory=ChangeOptions)  # the evidence and judgement of what changed
    # The map file's format: a newer one runs the step again (reused, a rebuild into the same OUT kept the older file,
    # e.g. a 1.4 map without the change evidence of 1.5)
    map_schema: str = SCHEMA_VERSION


def read_input(spec: WalkSpec, options: BuildOptions, walk: Path, site: bool = False):
    """The walk's traversal (a video's or a bag's frames decoded into the walk's folder), camera and priors (its
    own, by its bare names; in a ``site`` build only a bag topic's); every check that must hold before any work.
    ((traversal, camera, priors, priors' source), figures, what the build's progress context is told)"""
    traversal = open_traversal(spec.path, spec.traversal, frames_dir=walk / "frames")
    camera = resolve_camera(spec.calibration or options.calibration, spec.camera or options.camera,
                            traversal.width, traversal.height, traversal.carried_camera)
    # A site's pose files are read by the site steps (mapper.site_steps.site_priors_of: names in either form).
    priors = read_pose_file(spec.align_to) if spec.align_to and not site else None
    priors_source = spec.align_to
    if options.align_to_topic:
        priors, priors_source = topic_priors(traversal, options)
    if priors is not None:
        match_priors(priors, traversal.names(), priors_source)  # a naming mismatch stops here, before any work
    if not camera.calibrated:
        warn("no calibration given: the focal length is guessed from the image size and refined by SfM; "
             "give --calibration or --camera for a reliable map")
    if len(traversal.frames) < 3:
        raise InputError(f"a walk needs at least 3 frames, {traversal.source} gives {len(traversal.frames)}"
                         + (f" (walk {spec.label})" if spec.label != walk_label(spec.path) else ""))
    context = {"input": {"source": str(traversal.source), "kind": traversal.kind, "frames": len(traversal.frames),
                         "width": traversal.width, "height": traversal.height, "frame_names": traversal.names()},
               "camera": camera.to_dict()}
    info(f"{len(traversal.frames)} frames {traversal.width}x{traversal.height} from {traversal.source}; "
         f"camera {camera.describe()} ({camera.source})")
    figures = {"frames": len(traversal.frames), "size": f"{traversal.width}x{traversal.height}",
               "camera": camera.describe()}
    return (traversal, camera, priors, priors_source), figures, context


def features_step(options: tuple[sfm.SfmOptions, StepContext], inputs: dict, out: Path) -> dict:
    """SIFT of every frame into ``features.db``; with ``SfmOptions.cheaper_frame_sift()`` (the keyframes among the
    inputs), the frames only registered by PnP get the cheaper options (``frame_first_octave``); with
    ``frame_matching`` "tracks", SIFT of the keyframes only, the other frames tracked from them (:func:`track_frames`),
    their matches in ``frame_tracks.npz``."""
    sfm_options, run = options
    database = out / FEATURES_DB
    keyframes = set(inputs["keyframes"]) if "keyframes" in inputs else None  # None: every frame the same SIFT
    names = inputs["frames"].names()
    tracked = sfm_options.tracked_frames() and keyframes is not None
    sfm.extract_features(database, inputs["frames"], inputs["camera"], sfm_options, run.log, run.progress,
                         keyframes=keyframes, without_sift=[n for n in names if n not in keyframes] if tracked else ())
    tracking = track_frames(database, inputs["frames"], inputs["camera"], inputs["keyframes"], sfm_options, run,
                            out / FRAME_TRACKS) if tracked else None
    counts = sfm.feature_counts(database, names)
    figures = {"frames": len(counts), "features": int(sum(counts)),
               "median_per_frame": int(np.median(counts)) if counts else 0}
    if keyframes is not None:
        keyframe_counts = [c for n, c in zip(names, counts) if n in keyframes]
        figures["median_per_keyframe"] = int(np.median(keyframe_counts)) if keyframe_counts else 0
    if tracking is not None:
        figures.update(tracking)
    return {"figures": figures}


def track_frames(database: Path, traversal: Traversal, camera: CameraModel, keyframes: list[str],
                 options: sfm.SfmOptions, run: StepContext, tracks_path: Path) -> dict:
    """``frame_matching`` "tracks": the frames between keyframes tracked from the keyframes' SIFT keypoints
    (mapper.frame_tracks), their keypoints and copied descriptors into ``database``, their matches into
    ``tracks_path`` (the registration step writes them into its database); a frame the tracking lost gets SIFT of
    its own (and is SIFT-matched by the registration). The tracking's figures."""
    from mapper.console import Stage
    from mapper.frame_tracks import track_between_keyframes

    names = traversal.names()
    frame_of = {f.name: f for f in traversal.frames}
    chosen = set(keyframes)
    with Stage("features (tracking)", sum(1 for n in names if n not in chosen), quiet=not run.progress) as stage:
        tracks = track_between_keyframes(
            names, [n for n in names if n in chosen], lambda name: traversal.read(frame_of[name], grayscale=True),
            lambda name: sfm.read_keypoints(database, [name])[0] - 0.5, options.frame_tracks, advance=stage.advance)
    untracked = [n for n in names if n in tracks.untracked]
    sfm.sift_frames(database, traversal, camera, options, untracked, run.log)
    sfm.write_tracked_features(database, tracks)
    counts = np.array([len(m) for _, _, m in tracks.matches], np.int64)
    np.savez(tracks_path, tracked=np.array(list(tracks.frames), dtype=str),
             first=np.array([a for a, _, _ in tracks.matches], dtype=str),
             second=np.array([b for _, b, _ in tracks.matches], dtype=str), counts=counts,
             matches=np.concatenate([m for _, _, m in tracks.matches]).astype(np.int32) if len(counts)
             else np.zeros((0, 2), np.int32))
    if untracked:
        warn(f"{len(untracked)} frames between keyframes could not be tracked from them (first: {untracked[0]}, "
             f"{tracks.untracked[untracked[0]]} points left); they got SIFT of their own")
    return {**tracks.figures(), "untracked": untracked[:20]}


def read_frame_tracks(path: Path) -> tuple[list[str], list[tuple[str, str, np.ndarray]]]:
    """What :func:`track_frames` wrote: (the tracked frames, their matches (a, b, (m, 2) keypoint indices))."""
    with np.load(path, allow_pickle=False) as data:
        bounds = np.concatenate([[0], np.cumsum(data["counts"])])
        matches = data["matches"]
        pairs = [(str(a), str(b), matches[bounds[i]:bounds[i + 1]].astype(np.int64))
                 for i, (a, b) in enumerate(zip(data["first"], data["second"]))]
        return [str(n) for n in data["tracked"]], pairs


def matching_step(options: tuple[sfm.SfmOptions, StepContext], inputs: dict, out: Path) -> dict:
    """The keyframes' pairs matched and verified into ``database.db``, a copy of ``features.db`` (COLMAP writes its matches
    into the database it reads the features from; the copy keeps features.db as the features step left it)."""
    sfm_options, run = options
    clone_or_copy(out / FEATURES_DB, out / DATABASE)
    _stage, counts = sfm.match_walk(out / DATABASE, inputs["keyframes"], sfm_options, out / "work", run.log,
                                    run.progress)
    shutil.rmtree(out / "work", ignore_errors=True)
    return {"counts": counts, "figures": counts}


def mapping_step(options: tuple[sfm.SfmOptions, StepContext], inputs: dict, out: Path) -> dict:
    """ONE model of the walk's keyframes into ``model/`` (sfm.reconstruct_walk); the SfM report as the record."""
    sfm_options, run = options
    reconstruction, report = sfm.reconstruct_walk(out / DATABASE, inputs["frames"], inputs["camera"], out,
                                                  sfm_options, run.log, run.progress, names=inputs["keyframes"])
    report.counts.update(inputs["match_counts"])
    sfm.write_model(reconstruction, out / WALK_MODEL)
    figures = {"registered_frames": report.registered, "fragments": len(report.fragments),
               "points": report.num_points}
    if report.fallback:
        figures["weak_start"] = "pycolmap's relaxed initialisation"
    return {"sfm": report.to_dict(), "figures": figures}


def detection_step(options: tuple[DetectorOptions, StepContext], inputs: dict, out: Path) -> dict:
    """The live detector on every frame: detections.jsonl, tracks.npz, the contact sheet."""
    detector, run = options
    detection = run_detection(inputs["frames"], out, detector, progress=run.progress)
    summary = {k: v for k, v in detection.to_dict().items() if k != "options"}
    staging = out.parent.parent
    summary.update({k: Path(v).relative_to(staging).as_posix() for k, v in summary.items()
                    if k in ("detections", "tracks", "contact_sheet") and v})
    # wall time with decoding in the stage's seconds; the detector alone: detector_seconds
    return {"summary": summary, "figures": {"frames": detection.frames, "boxes": detection.boxes}}


def keyframes_step(options: KeyframeOptions, inputs: dict, out: Path) -> dict:
    """The keyframes SfM maps, chosen from the tracker's points (mapper.keyframes); the selection as the record."""
    selection = select_keyframes(inputs["frames"].names(), read_tracks(out), options)
    info(f"keyframes: {selection.describe()}")
    gaps = selection.gap_distribution()
    return {"selection": selection.to_dict(),
            "figures": {"keyframes": len(selection.names), "gaps_min_median_max": f"{gaps['min']}/{gaps['median']:g}/"
                        f"{gaps['max']}", **{k: v for k, v in selection.reason_counts().items() if v}}}


def registration_step(options: tuple[sfm.SfmOptions, RegistrationOptions, StepContext], inputs: dict,
                      out: Path) -> dict:
    """Every frame the keyframes' model lacks (the others, and keyframes SfM left out) registered into it and its
    matches triangulated (sfm.register_frames), written as ``registered_model/``; its matches go into a scratch copy
    of ``database.db`` (the keyframes' own matches extend the new tracks; outputs of earlier steps never change),
    removed afterwards. The record: the SfM report over the whole walk and the registration's own."""
    sfm_options, registration, run = options
    reconstruction = sfm.read_model(inputs["model"])
    keyframe_report = inputs["sfm"]
    report = sfm.SfmReport(**{**keyframe_report, "unregistered": [sfm.UnregisteredFrame(**u)
                                                                  for u in keyframe_report["unregistered"]]})
    scratch = out / "registration.db"
    remove_path(scratch)  # an attempt cut short (a worker killed mid-step) left its copy
    clone_or_copy(inputs["database"], scratch)
    tracked, tracked_pairs = [], 0
    try:
        if "tracks" in inputs:  # frame_matching "tracks": the tracked frames' matches, verified already
            tracked, matches = read_frame_tracks(inputs["tracks"])
            tracked_pairs = sfm.write_tracked_matches(scratch, matches, sfm_options.min_pair_inliers)
        result = sfm.register_frames(scratch, reconstruction, inputs["frames"], inputs["camera"], inputs["keyframes"],
                                     sfm_options, registration, out / "work", run.log, run.progress, report=report,
                                     matched_frames=tracked)
    finally:
        remove_path(scratch)  # with SQLite's side files
        shutil.rmtree(out / "work", ignore_errors=True)
    sfm.write_model(reconstruction, out / REGISTERED_MODEL)
    if result.unregistered:
        warn(f"{len(result.unregistered)} of the {result.frames} frames between keyframes could not be registered "
             f"(first: {result.unregistered[0].name}, {result.unregistered[0].reason}); see the manifest")
    record = result.to_dict()
    if "tracks" in inputs:
        record.update(tracked_frames=len(tracked), tracked_pairs=tracked_pairs)
    return {"sfm": report.to_dict(), "registration": record,
            "figures": {"frames": result.frames, "registered": result.registered,
                        "pairs_matched": result.pairs_matched, "median_inliers": result.median_inliers,
                        "points": report.num_points,
                        **({"tracked_pairs": tracked_pairs} if "tracks" in inputs else {})}}


def alignment_step(source: str, inputs: dict, out: Path) -> dict:
    """The walk's model Sim3-aligned onto the priors, as the map-frame model ``sparse/``; a site's priors (input
    ``exact``) by their site names only."""
    reconstruction = sfm.read_model(inputs["model"])
    alignment = align_to_priors(reconstruction, inputs["priors"], source, exact=bool(inputs.get("exact")))
    sfm.write_model(reconstruction, out / "sparse")
    return {"alignment": alignment.to_dict(),
            "figures": {"frames_used": alignment.frames_used, "residual_rmse_m": round(alignment.residual_rmse, 4)}}


def priors_digest(priors: dict[str, np.ndarray]) -> str:
    """The priors' content (names and every number), whichever file or topic they came from."""
    digest = hashlib.sha256()
    for name in sorted(priors):
        digest.update(name.encode() + b"\0" + np.asarray(priors[name], dtype=np.float64).tobytes())
    return digest.hexdigest()


def landmarks_step(options: tuple[LandmarksStep, StepContext], inputs: dict, out: Path) -> dict:
    """Landmarks from the map-frame model and the detections; the map file and what is drawn from it."""
    options, run = options
    traversal = inputs["frames"]
    reconstruction = sfm.read_model(inputs["model"])
    point_map = sfm.point_map(reconstruction, inputs["database"], traversal.names(),
                              {f.name: f.timestamp for f in traversal.frames},
                              extra_descriptors_per_point=options.landmarks.extra_descriptors,
                              extra_min_distance=options.landmarks.extra_descriptor_min_distance)
    detections = inputs["detections"]  # a walk's folder, or a site's records (frames by site name)
    detections = detections if isinstance(detections, list) else read_detections(detections)
    walks = {"walks": inputs["walks"]} if inputs.get("walks") else {}  # a site's walks table (None: the one walk)
    if inputs.get("earlier_map"):  # lmap extend: the earlier map's landmarks keep their ids
        from export.topomap import read_map

        earlier = read_map(inputs["earlier_map"])
        if len(earlier.walks) == 1 and len(inputs.get("earlier_labels") or []) == 1:  # a map before 1.4: one implicit
            earlier.walks = [dataclasses.replace(earlier.walks[0], label=inputs["earlier_labels"][0])]  # walk
        walks["carry_from"] = earlier
    landmark_map, summary = build_landmarks(point_map, traversal, detections, options.landmarks, out, options.units,
                                            run.progress, detector_options=options.detector, sift_options=options.sift,
                                            change_options=options.changes, **walks)
    landmark_map.meta.update({"tool_version": __version__, "source": options.source,
                              "source_sha256": options.source_sha256, "built_unix": f"{time.time():.0f}"})
    map_summary = write_map(landmark_map, out / "map.lmap", tool_version=__version__)
    export_glb(landmark_map, out / "map.glb")
    write_pcd(out / "points.pcd", point_map.xyz, point_map.rgb, options.units)  # the model's points, as points.ply
    navigation = {"points_pcd": "points.pcd"}
    extra = []
    if landmark_map.ground is not None and options.units == "metres":  # an unscaled map has no default resolution
        write_occupancy(occupancy_grid(landmark_map), out / "occupancy.yaml")
        navigation.update(occupancy="occupancy.yaml", occupancy_image="occupancy.pgm")
        extra = ["occupancy.yaml", "occupancy.pgm"]
    return {"summary": summary.to_dict(), "navigation_outputs": navigation, "outputs": extra,
            "map_file": {k: v for k, v in map_summary.to_dict().items() if k != "path"},
            "figures": {"landmarks": summary.landmarks, "map_bytes": map_summary.bytes}}


def write_outputs_step(units: str, inputs: dict, out: Path) -> dict:
    """keyframes.txt and points.ply from the map-frame model (and that model as sparse/ when no alignment
    wrote it)."""
    reconstruction = sfm.read_model(inputs["model"])
    if not (out / "sparse").is_dir():
        sfm.write_model(reconstruction, out / "sparse")
    world_from_cam = sfm.world_from_cam_poses(reconstruction)
    registered_names = [n for n in inputs["frames"].names() if n in world_from_cam]
    write_text_atomic(out / "keyframes.txt",
                      "# NAME + row-major 4x4 world_from_cam, map frame"
                      f" ({'metres' if units == 'metres' else 'SfM units, unscaled'})\n"
                      + format_pose_lines(world_from_cam, registered_names))
    sfm.export_ply(reconstruction, out / "points.ply")
    return {"registered_names": registered_names, "figures": {"registered_frames": len(registered_names)}}


def topic_priors(traversal: Traversal, options: BuildOptions) -> tuple[dict[str, np.ndarray], str]:
    """``--align-to-topic``: the bag's pose topic at each frame's stamp, and what to call them."""
    from mapper.bags import parse_mount, pose_priors

    if traversal.bag is None:
        raise InputError(f"--align-to-topic reads a pose topic of a ROS bag; {traversal.source} is not a bag "
                         "(give a pose file with --align-to)")
    mount = parse_mount(options.camera_mount) if options.camera_mount else None
    priors = pose_priors(traversal.bag, options.align_to_topic, mount)
    if priors.mounting == "none":
        warn(f"--align-to-topic {options.align_to_topic}: no camera mounting (no /tf_static path from the "
             "odometry's child frame to the images' frame, no --camera-mount): the topic is taken as the camera's "
             "own pose")
    else:
        info(f"priors from {options.align_to_topic}, camera mounting from {priors.mounting}")
    return priors.poses, priors.source


def align_to_priors(reconstruction, priors: dict[str, np.ndarray], source: str, exact: bool = False) -> Alignment:
    """Sim3-align the model's camera centres onto the priors' (robust to a few bad priors); ``exact``: priors by
    the model's names only (a site: no frame takes another walk's prior through a shared file name)."""
    world_from_cam = sfm.world_from_cam_poses(reconstruction)
    common, src, tgt = common_centres(world_from_cam, priors, exact=exact)
    if len(common) < 3:
        raise InputError(f"--align-to {source}: only {len(common)} of the {len(world_from_cam)} mapped frames "
                         "have a pose there; the pose file must name the frames (e.g. 00003.jpg)")
    if np.linalg.matrix_rank(tgt - tgt.mean(0), tol=1e-6) < 2:
        raise InputError(f"--align-to {source}: the prior camera centres lie on a line or a point; "
                         "a similarity needs a trajectory that spans at least a plane")
    sim, inliers = robust_umeyama(src, tgt)
    residuals = np.linalg.norm(sim.apply(src) - tgt, axis=1)[inliers]
    if (~inliers).sum() * 4 > len(inliers):  # a few bad priors are a handful; a quarter is the map, or the file
        warn(f"--align-to {source}: {int((~inliers).sum())} of the {len(inliers)} mapped frames are off their "
             "priors by more than the rest; the map may be broken there (lmap evaluate-map, the report) or the "
             "pose file may not be this walk's")
    sfm.apply_sim3(reconstruction, sim.matrix())
    return Alignment(source=str(source), frames_used=int(inliers.sum()), frames_rejected=int((~inliers).sum()),
                     scale=sim.scale, residual_rmse=float(np.sqrt(np.mean(residuals ** 2))),
                     residual_max=float(residuals.max()))


PIPELINE = ("read_input", "detect_landmarks", "keyframes", "features", "matching", "mapping", "registration",
            "alignment", "landmarks_and_map", "write_outputs")  # the stages of build_into, in order ("alignment" only with --align-to)


def report_failed_build(staging: Path, build_id: str, traversal_path: str | Path | list, options: BuildOptions,
                        progress: BuildProgress, error: BaseException, walks: list[WalkSpec] | None = None) -> None:
    """A failed build's ``manifest.json`` (``"status": "failed"``) and ``report.html`` in its staging folder: the
    stages that ran with their figures, the one that stopped and why. Never publishes; the error's message gains
    the report's path. A failure to write them is a warning: the build's own error is what the user must see."""
    manifest = progress_manifest(staging, build_id, traversal_path, options, progress, error, walks=walks)
    try:
        write_text_atomic(staging / MANIFEST_FILE, json.dumps(manifest, indent=2) + "\n")
        path = write_report(staging, manifest)
    except Exception as problem:  # never hide the build's own error behind the report's
        warn(f"could not write the failed build's report into {staging}: {problem}")
        return
    if isinstance(error, LmapError):  # its one line names the page; other errors keep theirs (crash log, Ctrl-C)
        error.args = (f"{error} (what ran and why it stopped: {path})",)


def progress_manifest(staging: Path, build_id: str, traversal_path: str | Path | list, options: BuildOptions,
                      progress: BuildProgress, error: BaseException | None = None,
                      walks: list[WalkSpec] | None = None) -> dict:
    """The manifest of a build that has not finished: ``"status": "running"`` (its progress so far) or, with
    ``error``, ``"failed"`` (the stage that stopped and why)."""
    stopped = progress.current or ("report" if progress.stages else "read_input")  # after write_outputs: the report
    stages = list(progress.stages)
    if error is not None or progress.current:
        stages.append({"stage": stopped, "seconds": round(progress.elapsed(), 3), "figures": {},
                       "failed" if error is not None else "running": True})
    if "versions" not in progress.context:
        progress.context["versions"] = dependency_versions()  # once: it asks importlib for every dependency
    manifest = {
        "tool": TOOL, "version": __version__, "build_id": build_id,
        "status": "running" if error is None else "failed", "created_unix": time.time(),
        "versions": progress.context["versions"], "input": progress.context.get("input") or {"source": str(traversal_path)},
        "camera": progress.context.get("camera") or {}, "options": options_dict(options),
        "units": "none (not finished)", "stages": stages,
        "planned_stages": [s for s in PIPELINE if s != "alignment" or options.align_to or options.align_to_topic],
        "seconds": {s["stage"]: s["seconds"] for s in stages} | {"total": round(sum(s["seconds"] for s in stages), 3)},
        "sfm": {}, "failure": None,
        "outputs": walk_outputs(walks[0].label if walks else walk_label(traversal_path)),
    }
    if walks and len(walks) > 1:
        from mapper.site_steps import SITE_STAGES

        planned = manifest["planned_stages"]
        at = planned.index("registration") + 1  # every walk's own stages, then the site's
        manifest["planned_stages"] = planned[:at] + list(SITE_STAGES) + planned[at:]
        manifest["input"] = progress.context.get("site_input") or {"source": "; ".join(str(w.path) for w in walks)}
        manifest["walks"] = [{"label": w.label, "folder": (WALKS_DIR / w.label).as_posix(), "source": str(w.path)}
                             for w in sorted(walks, key=lambda w: w.label)]
    if error is not None:
        diagnosis = getattr(error, "diagnosis", None)
        manifest["failure"] = {
            "stage": stopped, "error": type(error).__name__,
            "message": str(error) or ("interrupted (Ctrl-C)" if isinstance(error, KeyboardInterrupt) else "no message"),
            "log": "logs/pycolmap.log" if (staging / "logs" / "pycolmap.log").is_file() else None}
        manifest["sfm"] = {"initialisation": diagnosis} if diagnosis else {}
    return manifest


def options_dict(options: BuildOptions) -> dict:
    return {**asdict(options), "traversal": traversal_dict(options.traversal)}


def traversal_dict(traversal: TraversalOptions) -> dict:
    """Frame selection as a manifest holds it: the frame range as its START:END text."""
    return {**asdict(traversal), "frames": str(traversal.frames)}


def dependency_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "landmark-mapper": __version__}
    for name in DEPENDENCIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    versions.update(sfm.versions())
    return versions


def make_manifest(traversal: Traversal, camera: CameraModel, options: BuildOptions, fingerprint: str,
                  report: dict, alignment: dict | None, seconds: dict[str, float],
                  registered_names: list[str]) -> dict:
    """``report``: the SfM report (``SfmReport.to_dict()``), ``alignment``: ``Alignment.to_dict()`` or None."""
    unregistered = {u["name"] for u in report["unregistered"]}
    return {
        "tool": TOOL,
        "version": __version__,
        "created_unix": time.time(),
        "versions": dependency_versions(),
        "input": {"source": str(traversal.source), "kind": traversal.kind, "frames": len(traversal.frames),
                  "width": traversal.width, "height": traversal.height, "sha256": fingerprint,
                  "frame_names": traversal.names()},
        "options": options_dict(options),
        "camera": camera.to_dict(),
        "units": "metres" if alignment else "unscaled SfM units",
        "alignment": alignment,
        "sfm": report,
        "counts": {"frames": len(traversal.frames), "registered_frames": len(registered_names),
                   "unregistered_frames": len(traversal.frames) - len(registered_names),
                   "longest_unregistered_run": longest_missing_run(traversal.names(), unregistered),
                   "points": report["num_points"], "fragments": len(report["fragments"])},
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "outputs": {"map": "map.lmap", "map_glb": "map.glb", "model": "sparse/", "keyframes": "keyframes.txt",
                    "points": "points.ply", "landmark_gallery": "landmarks_gallery.png",
                    "landmark_topdown": "landmarks_topdown.png", "logs": "logs/"},
    }


def print_summary(out_dir: Path, manifest: dict) -> None:
    counts = manifest["counts"]
    sfm_report = manifest["sfm"]
    walks = manifest.get("walks")
    site = isinstance(walks, list) and len(walks) > 1
    lines = [f"map written to {out_dir}/",
             f"  frames registered   {counts['registered_frames']}/{counts['frames']}"
             f" (longest unregistered run {counts['longest_unregistered_run']})"]
    if not site:  # a site's walks say it below, walk by walk
        lines.append(f"  fragments           {counts['fragments']} mapped, "
                     f"{sum(1 for b in sfm_report['bridges'] if b['joined_to'])} bridged into one model")
    lines += [f"  points              {counts['points']}  (mean track length {sfm_report['mean_track_length']:.1f}, "
              f"reprojection error {sfm_report['mean_reprojection_error_px']:.2f} px)",
              f"  units               {manifest['units']}"]
    if sfm_report.get("keyframes"):
        chosen, registration = sfm_report["keyframes"], sfm_report.get("registration") or {}
        gaps = chosen["gaps"]
        lines.append(f"  keyframes           {chosen['keyframes']} mapped by SfM (gaps {gaps['min']}/{gaps['median']:g}/"
                     f"{gaps['max']} frames min/median/max), {registration.get('registered', 0)}/"
                     f"{registration.get('frames', 0)} others registered by PnP")
    if manifest["alignment"]:
        a = manifest["alignment"]
        lines.append(f"  alignment residual  {a['residual_rmse']:.3f} m RMSE over {a['frames_used']} frames "
                     f"(max {a['residual_max']:.3f} m), priors {a['source']}")
    for frame in sfm_report["unregistered"][:10]:
        lines.append(f"  unregistered {frame['name']}: {frame['reason']} (features {frame['features']}, "
                     f"verified pairs {frame['verified_pairs']}, best inliers {frame['best_inliers']})")
    if len(sfm_report["unregistered"]) > 10:
        lines.append(f"  ... and {len(sfm_report['unregistered']) - 10} more unregistered (see manifest.json)")
    landmarks = manifest.get("landmarks")
    if landmarks:
        ground = landmarks.get("ground_points", 0)  # manifests before the ground landmark have none
        lines.append(f"  landmarks           {landmarks['landmarks']} ({landmarks['planar']} planar)"
                     + (" + the ground" if ground else "") + f", {landmarks['landmark_points']} points"
                     + (f" ({ground} on the ground)" if ground else "")
                     + f", in map.lmap ({format_bytes(manifest['map_file']['bytes'])})")
    detection = manifest.get("detection")
    if detection:
        lines.append(f"  landmark boxes      {detection['mean_boxes_per_frame']:.2f} per frame, detector "
                     f"{detection['frames_per_second']:.0f} frames/s")
    if site:
        components = len({w["component"] for w in walks})
        lines.append(f"  walks               {len(walks)} in {components} component{'s' if components > 1 else ''} "
                     f"(component 0 is the map)")
        for walk in walks:
            lines.append(f"    {walk['label']:<18}{walk['registered']}/{walk['frames']} frames, component "
                         f"{walk['component']}: {walk['reason']}")
    if landmarks and landmarks.get("changes"):  # issue 15: the last walk judged against the others (lmap changes)
        lines.append(f"  changes             walk {landmarks['changes_judged']}: "
                     + ", ".join(f"{n} {status}" for status, n in landmarks["changes"].items()) + " (lmap changes)")
    lines.append("  seconds             " + ", ".join(f"{k} {v:.1f}" for k, v in manifest["seconds"].items()))
    reused = [s for s in manifest.get("steps", []) if s.get("status") == "reused"]
    if reused:
        saved = sum(s.get("seconds_when_run") or 0 for s in reused)
        steps = ", ".join(f"{s['walk']}/{s['step']}" if site and s.get("walk") else s["step"] for s in reused)
        lines.append(f"  reused              {steps} (their inputs and options unchanged; "
                     f"{saved:.1f} s when they ran; --fresh runs every step)")
    for line in lines:
        info(line)
