"""``lmap build``: one recorded walk in, one map folder out.

The pipeline reads as a list of steps. Everything is written into a staging folder beside OUT
(``OUT.partial``, marked as lmap's) and swapped in as OUT only when every output exists, with
``manifest.json`` written last: an interrupted or failed run never leaves an OUT that looks complete (its
logs stay in ``OUT.partial``). Ownership, the lock and the publish are ``mapper.outdir``'s.
"""

from __future__ import annotations

import contextlib
import json
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from export.buildfiles import MANIFEST_FILE, TOOL
from export.glb import export_glb
from export.occupancy import occupancy_grid, write_occupancy
from export.pcd import write_pcd
from export.report import write_report
from export.topomap import write_map
from landmarks.landmark_options import LandmarkOptions
from landmarks.options import DetectorOptions
from mapper import __version__, outdir, sfm
from mapper.camera import CameraModel, resolve_camera
from mapper.console import info, warn
from mapper.detect import read_detections, run_detection
from mapper.landmark_step import build_landmarks
from mapper.errors import InputError, LmapError
from export.files import write_text_atomic
from export.style import format_bytes
from mapper.poses import common_centres, format_pose_lines, match_priors, read_pose_file, robust_umeyama
from mapper.traversal import Traversal, TraversalOptions, open_traversal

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
    align_to: str | None = None  # pose priors (NAME + 16 numbers, world_from_cam, metres) to Sim3-align to
    align_to_topic: str | None = None  # a bag's Odometry/PoseStamped topic, interpolated per frame, as the priors
    camera_mount: str | None = None  # "X,Y,Z,QX,QY,QZ,QW" base_from_camera for align_to_topic (None: /tf_static)
    progress: bool = True  # progress bars on stderr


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

    def start(self, stage: str) -> None:
        self.current, self._started = stage, time.perf_counter()
        if self.record:
            self.record(self)

    def finish(self, stage: str, seconds: float, **figures) -> None:
        self.stages.append({"stage": stage, "seconds": round(seconds, 3), "figures": figures})
        self.current = None
        if self.record:
            self.record(self)

    def elapsed(self) -> float:
        return time.perf_counter() - self._started if self.current else 0.0


def build(traversal_path: str | Path, out_dir: str | Path, options: BuildOptions,
          claimed: outdir.Claim | None = None) -> BuildResult:
    """Build into OUT's staging folder under OUT's lock and publish it (``mapper.outdir``: OUT is replaced
    only when it is provably an earlier lmap build, and only once this one has finished). ``claimed``: OUT
    already claimed by the caller (the CLI claims it before its slow imports, so a busy OUT refuses at once)."""
    with (contextlib.nullcontext(claimed) if claimed else outdir.claim(out_dir, outdir.KIND_BUILD)) as claim:
        # The staging folder's manifest.json says how far the build got at every stage (status "running"), so
        # that even a killed build leaves its progress for `lmap report OUT.partial`; the last one replaces it.
        progress = BuildProgress(record=lambda p: write_text_atomic(
            claim.staging / MANIFEST_FILE, json.dumps(progress_manifest(claim.staging, claim.build_id, traversal_path,
                                                                   options, p), indent=2) + "\n"))
        try:
            manifest = build_into(claim.staging, claim.build_id, traversal_path, options, progress)
        except (Exception, KeyboardInterrupt) as error:  # the staging folder explains it (its report), under the lock
            report_failed_build(claim.staging, claim.build_id, traversal_path, options, progress, error)
            raise
        claim.publish()
    print_summary(claim.out, manifest)
    return BuildResult(claim.out, manifest)


def build_into(staging: Path, build_id: str, traversal_path: str | Path, options: BuildOptions,
               progress: BuildProgress | None = None) -> dict:
    """Every output of a build, written into ``staging`` (new, marked by lmap), the manifest last; returns it.
    ``progress`` records each stage's seconds and figures as it finishes (for a failed build's report)."""
    progress = progress if progress is not None else BuildProgress()
    (staging / "logs").mkdir()
    log = staging / "logs" / "pycolmap.log"
    seconds: dict[str, float] = {}
    started = time.perf_counter()

    t0 = time.perf_counter()
    progress.start("read_input")
    traversal = open_traversal(traversal_path, options.traversal, frames_dir=staging / "frames")
    camera = resolve_camera(options.calibration, options.camera, traversal.width, traversal.height,
                            traversal.carried_camera)
    priors = read_pose_file(options.align_to) if options.align_to else None
    priors_source = options.align_to
    if options.align_to_topic:
        priors, priors_source = topic_priors(traversal, options)
    if priors is not None:
        match_priors(priors, traversal.names(), priors_source)  # a naming mismatch stops here, before any work
    if not camera.calibrated:
        warn("no calibration given: the focal length is guessed from the image size and refined by SfM; "
             "give --calibration or --camera for a reliable map")
    if len(traversal.frames) < 3:
        raise InputError(f"a walk needs at least 3 frames, {traversal.source} gives {len(traversal.frames)}")
    fingerprint = traversal.fingerprint()
    seconds["read_input"] = time.perf_counter() - t0
    progress.context.update(input={"source": str(traversal.source), "kind": traversal.kind,
                                   "frames": len(traversal.frames), "width": traversal.width,
                                   "height": traversal.height, "frame_names": traversal.names()},
                            camera=camera.to_dict())
    progress.finish("read_input", seconds["read_input"], frames=len(traversal.frames),
                    size=f"{traversal.width}x{traversal.height}", camera=camera.describe())
    info(f"{len(traversal.frames)} frames {traversal.width}x{traversal.height} from {traversal.source}; "
         f"camera {camera.describe()} ({camera.source})")

    database = staging / "database.db"
    progress.start("features")
    stage = sfm.extract_features(database, traversal, camera, options.sfm, log, options.progress)
    seconds["features"] = stage.seconds
    features = sfm.feature_counts(database, traversal.names())
    progress.finish("features", stage.seconds, frames=len(features), features=int(sum(features)),
                    median_per_frame=int(np.median(features)) if features else 0)
    progress.start("matching")
    stage, match_counts = sfm.match_walk(database, traversal.names(), options.sfm, staging / "work", log,
                                         options.progress)
    seconds["matching"] = stage.seconds
    progress.finish("matching", stage.seconds, **match_counts)
    t0 = time.perf_counter()
    progress.start("mapping")
    reconstruction, sfm_report = sfm.reconstruct_walk(database, traversal, camera, staging, options.sfm, log,
                                                      options.progress)
    sfm_report.counts.update(match_counts)
    seconds["mapping"] = time.perf_counter() - t0
    progress.finish("mapping", seconds["mapping"], registered_frames=sfm_report.registered,
                    fragments=len(sfm_report.fragments), points=sfm_report.num_points,
                    **({"weak_start": "pycolmap's relaxed initialisation"} if sfm_report.fallback else {}))

    t0 = time.perf_counter()
    progress.start("detect_landmarks")
    detection = run_detection(traversal, staging, options.detector, progress=options.progress)
    seconds["detect_landmarks"] = time.perf_counter() - t0  # wall time with decoding; detector alone: manifest "detection"
    progress.finish("detect_landmarks", seconds["detect_landmarks"], frames=detection.frames, boxes=detection.boxes)

    alignment = None
    if priors is not None:
        t0 = time.perf_counter()
        progress.start("alignment")
        alignment = align_to_priors(reconstruction, priors, priors_source)
        seconds["alignment"] = time.perf_counter() - t0
        progress.finish("alignment", seconds["alignment"], frames_used=alignment.frames_used,
                        residual_rmse_m=round(alignment.residual_rmse, 4))

    t0 = time.perf_counter()
    progress.start("landmarks_and_map")
    units = "metres" if alignment else "unscaled"
    point_map = sfm.point_map(reconstruction, database, traversal.names(),
                              {f.name: f.timestamp for f in traversal.frames},
                              extra_descriptors_per_point=options.landmarks.extra_descriptors,
                              extra_min_distance=options.landmarks.extra_descriptor_min_distance)
    landmark_map, landmark_summary = build_landmarks(point_map, traversal, read_detections(staging),
                                                     options.landmarks, staging, units, options.progress)
    landmark_map.meta.update({"tool_version": __version__, "source": str(traversal.source),
                              "source_sha256": fingerprint, "built_unix": f"{time.time():.0f}"})
    map_summary = write_map(landmark_map, staging / "map.lmap", tool_version=__version__)
    export_glb(landmark_map, staging / "map.glb")
    seconds["landmarks_and_map"] = time.perf_counter() - t0
    progress.finish("landmarks_and_map", seconds["landmarks_and_map"], landmarks=landmark_summary.landmarks,
                    map_bytes=map_summary.bytes)

    t0 = time.perf_counter()
    progress.start("write_outputs")
    world_from_cam = sfm.world_from_cam_poses(reconstruction)
    registered_names = [n for n in traversal.names() if n in world_from_cam]
    sfm.write_model(reconstruction, staging / "sparse")
    write_text_atomic(staging / "keyframes.txt",
                      "# NAME + row-major 4x4 world_from_cam, map frame"
                      f" ({'metres' if alignment else 'SfM units, unscaled'})\n"
                      + format_pose_lines(world_from_cam, registered_names))
    sfm.export_ply(reconstruction, staging / "points.ply")
    write_pcd(staging / "points.pcd", point_map.xyz, point_map.rgb, units)  # the model's points, as points.ply
    navigation_outputs = {"points_pcd": "points.pcd"}
    if landmark_map.ground is not None and units == "metres":  # an unscaled map has no default resolution
        write_occupancy(occupancy_grid(landmark_map), staging / "occupancy.yaml")
        navigation_outputs.update(occupancy="occupancy.yaml", occupancy_image="occupancy.pgm")
    shutil.rmtree(staging / "work", ignore_errors=True)
    seconds["write_outputs"] = time.perf_counter() - t0
    progress.finish("write_outputs", seconds["write_outputs"], registered_frames=len(registered_names))
    seconds["total"] = time.perf_counter() - started

    manifest = make_manifest(traversal, camera, options, fingerprint, sfm_report, alignment, seconds,
                             registered_names)
    manifest["build_id"] = build_id  # the same id as the folder's marker: proof that lmap wrote both
    manifest["landmarks"] = landmark_summary.to_dict()
    manifest["map_file"] = {"path": "map.lmap", **{k: v for k, v in map_summary.to_dict().items() if k != "path"}}
    manifest["detection"] = {k: v for k, v in detection.to_dict().items() if k != "options"}
    manifest["detection"].update({k: Path(v).name for k, v in manifest["detection"].items()
                                  if k in ("detections", "tracks", "contact_sheet") and v})
    manifest["outputs"].update(navigation_outputs)
    manifest["outputs"]["report"] = "report.html"
    t0 = time.perf_counter()
    write_report(staging, manifest)
    manifest["seconds"]["report"] = round(time.perf_counter() - t0, 3)
    write_text_atomic(staging / MANIFEST_FILE, json.dumps(manifest, indent=2) + "\n")
    return manifest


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


def align_to_priors(reconstruction, priors: dict[str, np.ndarray], source: str) -> Alignment:
    """Sim3-align the model's camera centres onto the priors' (robust to a few bad priors)."""
    world_from_cam = sfm.world_from_cam_poses(reconstruction)
    common, src, tgt = common_centres(world_from_cam, priors)
    if len(common) < 3:
        raise InputError(f"--align-to {source}: only {len(common)} of the {len(world_from_cam)} mapped frames "
                         "have a pose there; the pose file must name the frames (e.g. 00003.jpg)")
    if np.linalg.matrix_rank(tgt - tgt.mean(0), tol=1e-6) < 2:
        raise InputError(f"--align-to {source}: the prior camera centres lie on a line or a point; "
                         "a similarity needs a trajectory that spans at least a plane")
    sim, inliers = robust_umeyama(src, tgt)
    residuals = np.linalg.norm(sim.apply(src) - tgt, axis=1)[inliers]
    sfm.apply_sim3(reconstruction, sim.matrix())
    return Alignment(source=str(source), frames_used=int(inliers.sum()), frames_rejected=int((~inliers).sum()),
                     scale=sim.scale, residual_rmse=float(np.sqrt(np.mean(residuals ** 2))),
                     residual_max=float(residuals.max()))


PIPELINE = ("read_input", "features", "matching", "mapping", "detect_landmarks", "alignment", "landmarks_and_map",
            "write_outputs")  # the stages of build_into, in order ("alignment" only with --align-to)


def report_failed_build(staging: Path, build_id: str, traversal_path: str | Path, options: BuildOptions,
                        progress: BuildProgress, error: BaseException) -> None:
    """A failed build's ``manifest.json`` (``"status": "failed"``) and ``report.html`` in its staging folder: the
    stages that ran with their figures, the one that stopped and why. Never publishes; the error's message gains
    the report's path. A failure to write them is a warning: the build's own error is what the user must see."""
    manifest = progress_manifest(staging, build_id, traversal_path, options, progress, error)
    try:
        write_text_atomic(staging / MANIFEST_FILE, json.dumps(manifest, indent=2) + "\n")
        path = write_report(staging, manifest)
    except Exception as problem:  # never hide the build's own error behind the report's
        warn(f"could not write the failed build's report into {staging}: {problem}")
        return
    if isinstance(error, LmapError):  # its one line names the page; other errors keep theirs (crash log, Ctrl-C)
        error.args = (f"{error} (what ran and why it stopped: {path})",)


def progress_manifest(staging: Path, build_id: str, traversal_path: str | Path, options: BuildOptions,
                      progress: BuildProgress, error: BaseException | None = None) -> dict:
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
    }
    if error is not None:
        diagnosis = getattr(error, "diagnosis", None)
        manifest["failure"] = {
            "stage": stopped, "error": type(error).__name__,
            "message": str(error) or ("interrupted (Ctrl-C)" if isinstance(error, KeyboardInterrupt) else "no message"),
            "log": "logs/pycolmap.log" if (staging / "logs" / "pycolmap.log").is_file() else None}
        manifest["sfm"] = {"initialisation": diagnosis} if diagnosis else {}
    return manifest


def options_dict(options: BuildOptions) -> dict:
    data = asdict(options)
    data["traversal"]["frames"] = str(options.traversal.frames)
    return data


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
                  report: sfm.SfmReport, alignment: Alignment | None, seconds: dict[str, float],
                  registered_names: list[str]) -> dict:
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
        "alignment": alignment.to_dict() if alignment else None,
        "sfm": report.to_dict(),
        "counts": {"frames": len(traversal.frames), "registered_frames": len(registered_names),
                   "unregistered_frames": len(traversal.frames) - len(registered_names),
                   "longest_unregistered_run": report.longest_gap(traversal.names()),
                   "points": report.num_points, "fragments": len(report.fragments)},
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "outputs": {"map": "map.lmap", "map_glb": "map.glb", "model": "sparse/", "keyframes": "keyframes.txt",
                    "points": "points.ply", "landmark_gallery": "landmarks_gallery.png",
                    "landmark_topdown": "landmarks_topdown.png",
                    "database": "database.db", "detections": "detections.jsonl", "tracks": "tracks.npz",
                    "logs": "logs/"},
    }


def print_summary(out_dir: Path, manifest: dict) -> None:
    counts = manifest["counts"]
    sfm_report = manifest["sfm"]
    lines = [f"map written to {out_dir}/",
             f"  frames registered   {counts['registered_frames']}/{counts['frames']}"
             f" (longest unregistered run {counts['longest_unregistered_run']})",
             f"  fragments           {counts['fragments']} mapped, "
             f"{sum(1 for b in sfm_report['bridges'] if b['joined_to'])} bridged into one model",
             f"  points              {counts['points']}  (mean track length {sfm_report['mean_track_length']:.1f}, "
             f"reprojection error {sfm_report['mean_reprojection_error_px']:.2f} px)",
             f"  units               {manifest['units']}"]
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
    lines.append("  seconds             " + ", ".join(f"{k} {v:.1f}" for k, v in manifest["seconds"].items()))
    for line in lines:
        info(line)
