"""Step 3, mapping: ONE model of the whole walk (the rule is in the package docstring, :mod:`mapper.sfm`):
lmap's initial pair, incremental mapping one fragment at a time, pycolmap's own initialisation as the
fallback, the diagnosis when nothing starts."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to, warn
from mapper.traversal import Traversal
from mapper.sfm.bridging import merge_fragments, triangulate_and_adjust
from mapper.sfm.features import feature_counts
from mapper.sfm.matching import PairStat, measure_triangulation_angles, read_pair_stats
from mapper.sfm.options import CALIBRATED, UNCALIBRATED, SfmOptions, lmap_pipeline_basics, pipeline_options
from mapper.sfm.records import Fragment, InitialisationError, SfmReport, UnregisteredFrame
from mapper.sfm.segments import plan_segments, run_tasks



def initial_configs(options: SfmOptions, calibrated: bool) -> tuple[int, ...]:
    """The two-view configurations a pair may have to start a fragment: general geometry (neither planar nor a
    pure rotation); with a given calibration (``calibrated``) and ``init_calibrated_only``, CALIBRATED alone."""
    return (CALIBRATED,) if calibrated and options.init_calibrated_only else (CALIBRATED, UNCALIBRATED)


def choose_initial_pair(stats: dict[tuple[int, int], PairStat], names_allowed: set[str],
                        options: SfmOptions, tried: set[tuple[int, int]], calibrated: bool = False) -> PairStat | None:
    """The verified pair best suited to start a fragment, among frames in ``names_allowed``.

    Score = inliers x min(angle / good angle, 1): many matches AND enough parallax. Only pairs that
    COLMAP's verification classified as general (not planar, not pure rotation) qualify; with a given calibration
    (``calibrated``: the camera's intrinsics given, not estimated) only CALIBRATED ones (``init_calibrated_only``).
    """
    configs = initial_configs(options, calibrated)
    best, best_score = None, 0.0
    for key, pair in stats.items():
        if key in tried or pair.name1 not in names_allowed or pair.name2 not in names_allowed:
            continue
        if pair.config not in configs or pair.num_inliers < options.init_min_inliers:
            continue
        if pair.tri_angle_deg is None or pair.tri_angle_deg < options.init_min_angle_deg:
            continue
        score = pair.num_inliers * min(pair.tri_angle_deg / options.init_good_angle_deg, 1.0)
        if score > best_score or (score == best_score and best is not None and key < (best.image_id1, best.image_id2)):
            best, best_score = pair, score
    return best


@dataclass
class InitLimits:
    """Limits of pycolmap's initial-pair search."""

    min_inliers: int
    min_angle_deg: float
    max_forward_motion: float

    def to_dict(self) -> dict:
        return asdict(self)


def map_fragment(database_path: Path, image_dir: Path, work_dir: Path, pair: PairStat, image_names: list[str],
                  options: SfmOptions, refine_intrinsics: bool, on_image: Callable[[], None],
                  log_path: Path | None) -> pycolmap.Reconstruction | None:
    """Incremental mapping of ``image_names`` from ``pair`` (one lmap's rule chose)."""
    pipeline = pipeline_options(options, refine_intrinsics)
    pipeline.init_image_id1 = pair.image_id1
    pipeline.init_image_id2 = pair.image_id2
    # The pair was screened here (general geometry, parallax), so COLMAP's own screening is relaxed: its
    # forward-motion test rejects exactly the pairs a walk or a drive offers.
    pipeline.mapper.init_min_tri_angle = min(options.init_good_angle_deg, 0.5 * (pair.tri_angle_deg or 0.0))
    pipeline.mapper.init_max_forward_motion = options.init_max_forward_motion
    # A refused pair must fail once, not be retried (with a fixed pair COLMAP otherwise loops
    # init_num_trials x max_num_models times).
    pipeline.init_num_trials = 1
    pipeline.max_num_models = 1
    models = _run_incremental(database_path, image_dir, work_dir, pipeline, image_names, on_image, log_path)
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


def _run_incremental(database_path: Path, image_dir: Path, work_dir: Path, pipeline, image_names: list[str],
                     on_image: Callable[[], None], log_path: Path | None) -> dict:
    """pycolmap's incremental mapping of ``image_names`` into a fresh ``work_dir`` (lmap's own scratch folder
    inside the staging folder), its log into ``log_path``; the models by index."""
    pipeline.image_names = image_names
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    with native_log_to(log_path):
        return pycolmap.incremental_mapping(database_path, image_dir, work_dir, pipeline, next_image_callback=on_image)


def _offered_names(names: list[str], registered: set[str], margin: int) -> list[str]:
    """Unregistered frames plus up to ``margin`` registered frames on each side of each unregistered run."""
    keep = set()
    for i, name in enumerate(names):
        if name not in registered:
            keep.update(names[max(0, i - margin):i + margin + 1])
    return [n for n in names if n in keep]


PYCOLMAP_RELAXATIONS = 2  # pycolmap's incremental pipeline relaxes its initialisation limits this often (fixed in C++)


def fallback_levels(options: SfmOptions) -> list[InitLimits]:
    """pycolmap's initialisation limits and its relaxations: inliers halved, then the angle halved, per round."""
    inliers, angle, forward = options.fallback_min_inliers, options.fallback_min_angle_deg, options.fallback_max_forward_motion
    levels = [InitLimits(inliers, angle, forward)]
    for _ in range(PYCOLMAP_RELAXATIONS):
        inliers //= 2
        levels.append(InitLimits(inliers, angle, forward))
        angle /= 2
        levels.append(InitLimits(inliers, angle, forward))
    return levels


def _map_with_pycolmap_init(database_path: Path, image_dir: Path, work_dir: Path, image_names: list[str],
                            options: SfmOptions, refine_intrinsics: bool, on_image: Callable[[], None],
                            log_path: Path | None) -> list[pycolmap.Reconstruction]:
    """Plain pycolmap's incremental mapping of ``image_names``: its own initial-pair search (its trials, its
    limits from ``fallback_*``, relaxed as it relaxes them), several models, its mapper options; only the seed,
    the threads, the intrinsics' refinement and the smallest model kept are lmap's. (lmap's own mapper options,
    tuned for a well-started walk, gave 0.5-3x the ATE on blank corridors: 4 renders, 16 frames.) The models with
    at least ``min_fragment_frames`` frames, largest first."""
    pipeline = lmap_pipeline_basics(options, refine_intrinsics)
    pipeline.mapper.init_min_num_inliers = options.fallback_min_inliers
    pipeline.mapper.init_min_tri_angle = options.fallback_min_angle_deg
    pipeline.mapper.init_max_forward_motion = options.fallback_max_forward_motion
    models = _run_incremental(database_path, image_dir, work_dir, pipeline, image_names, on_image, log_path)
    kept = [m for m in models.values() if m.num_reg_images() >= options.min_fragment_frames]
    return sorted(kept, key=lambda m: -m.num_reg_images())


def initial_pair_of(model: pycolmap.Reconstruction) -> tuple[str, str] | None:
    """The first two frames pycolmap registered in ``model``: its initial pair (registration order is kept)."""
    ids = list(model.reg_image_ids())[:2]
    return (model.images[ids[0]].name, model.images[ids[1]].name) if len(ids) == 2 else None


def median_point_angle(model: pycolmap.Reconstruction, max_points: int = 3000, seed: int = 0) -> float | None:
    """Median over the model's points (a seeded sample of ``max_points``) of the widest angle between two of the
    rays that observe it, in degrees: how much parallax holds the model's structure."""
    point_ids = sorted(model.point3D_ids())
    if not point_ids:
        return None
    if len(point_ids) > max_points:
        point_ids = list(np.random.default_rng(seed).choice(point_ids, max_points, replace=False))
    centres = {image_id: image.projection_center() for image_id, image in model.images.items() if image.has_pose}
    angles = []
    for point_id in point_ids:
        point = model.points3D[int(point_id)]
        rays = np.array([point.xyz - centres[e.image_id] for e in point.track.elements if e.image_id in centres][:12])
        if len(rays) < 2:
            continue
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        angles.append(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))
    return float(np.median(angles)) if angles else None


def geometry_name(config: int) -> str:
    """A verified pair's two-view configuration in words."""
    if config in (CALIBRATED, UNCALIBRATED):
        return "general"
    names = {pycolmap.TwoViewGeometryConfiguration.PLANAR: "planar",
             pycolmap.TwoViewGeometryConfiguration.PANORAMIC: "pure rotation",
             pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC: "planar or pure rotation"}
    try:
        return names.get(pycolmap.TwoViewGeometryConfiguration(config),
                         pycolmap.TwoViewGeometryConfiguration(config).name.lower().replace("_", " "))
    except ValueError:
        return f"configuration {config}"


def _rounded(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(float(value), digits)


@dataclass
class FragmentRun:
    """What incremental mapping of one set of frames made."""

    fragments: list[Fragment]
    # SfmReport.fallback's figures (without "message" and "diagnosis") when plain pycolmap started the map
    fallback: dict | None
    fallback_outcome: str | None  # what the fallback did, for the diagnosis (None: it was not needed)


def map_fragments(database_path: Path, image_dir: Path, names: list[str], stats: dict[tuple[int, int], PairStat],
                  options: SfmOptions, refine: bool, work: Path, log_path: Path | None,
                  on_progress: Callable[[int], None] = lambda registered: None,
                  calibrated: bool = False) -> FragmentRun:
    """Incremental mapping of ``names`` one fragment at a time (each from the best pair left, offered with a margin
    of mapped frames), plain pycolmap's mapping once when lmap's rule starts nothing. ``stats``: the verified pairs
    with their triangulation angles measured; ``on_progress(frames registered so far)``; ``calibrated``: the
    camera's intrinsics were given (:func:`choose_initial_pair`)."""
    fragments: list[Fragment] = []
    registered: set[str] = set()
    tried: set[tuple[int, int]] = set()
    fallback: dict | None = None
    fallback_outcome = (None if options.init_fallback else
                        "plain pycolmap's incremental mapping was not tried (init_fallback off: --no-init-fallback)")
    for attempt in range(options.max_fragments):
        allowed = {n for n in names if n not in registered}
        pair = choose_initial_pair(stats, allowed, options, tried, calibrated)
        offered = _offered_names(names, registered, options.bridge_margin)
        counter = {"n": 0, "before": len(registered)}

        def on_image(counter=counter) -> None:  # called by pycolmap after each registered frame
            counter["n"] += 1
            on_progress(counter["before"] + counter["n"])

        if pair is None:
            # lmap's rule starts nothing at all: plain pycolmap's incremental mapping, once (a weak start).
            if fragments or fallback_outcome is not None:
                break
            models = _map_with_pycolmap_init(database_path, image_dir, work / f"{attempt:02d}", offered,
                                             options, refine, on_image, log_path)
            lowest = fallback_levels(options)[-1]
            how = (f"its own initial-pair search, limits relaxed down to {lowest.min_inliers} inliers and "
                   f"{lowest.min_angle_deg:g} deg")
            if not models:
                fallback_outcome = (f"plain pycolmap's incremental mapping ({how}) mapped no model of "
                                    f"{options.min_fragment_frames} frames either")
                break
            for model in models:  # bridged below like lmap's own fragments
                model_names = {image.name for image in model.images.values() if image.has_pose}
                fragments.append(Fragment(model, initial_pair_of(model) or (min(model_names), max(model_names)),
                                          model_names))
                registered |= model_names
            on_progress(len(registered))
            fallback = {
                "how": how, "limits": fallback_levels(options)[0].to_dict(), "lowest_limits": lowest.to_dict(),
                "frames": len(registered),
                "models": [{"frames": m.num_reg_images(), "points": m.num_points3D(),
                            "initial_pair": list(initial_pair_of(m) or []),
                            "median_point_angle_deg": _rounded(median_point_angle(m, seed=options.seed))}
                           for m in models]}
            fallback_outcome = f"plain pycolmap's incremental mapping ({how}) started the map"
            continue
        tried.add((pair.image_id1, pair.image_id2))
        model = map_fragment(database_path, image_dir, work / f"{attempt:02d}", pair, offered,
                              options, refine, on_image, log_path)
        if model is None or model.num_reg_images() < options.min_fragment_frames:
            continue
        fragment_names = {image.name for image in model.images.values() if image.has_pose}
        new = fragment_names - registered
        if len(new) < 1:
            continue
        fragments.append(Fragment(model, (pair.name1, pair.name2), fragment_names))
        registered |= fragment_names
        on_progress(len(registered))
    return FragmentRun(fragments, fallback, fallback_outcome)


def _refine_intrinsics(camera: CameraModel, options: SfmOptions) -> bool:
    return (not camera.calibrated) if options.refine_intrinsics is None else options.refine_intrinsics


@dataclass
class SegmentRecord:
    """What :func:`map_segment` wrote: small and picklable (paths, names, figures), for a scheduler."""

    names: list[str]  # the frames the segment was given, in recording order
    model_dirs: list[str]  # its fragments, COLMAP binary models, in the order they were mapped
    initial_pairs: list[list[str]]  # each fragment's initial pair
    fallback: dict | None  # as FragmentRun.fallback
    fallback_outcome: str | None
    seconds: float
    log_path: str  # pycolmap's log of this segment

    def fragments(self) -> list[Fragment]:
        """The fragments, read back from disk."""
        out = []
        for model_dir, pair in zip(self.model_dirs, self.initial_pairs):
            model = pycolmap.Reconstruction(model_dir)
            out.append(Fragment(model, (pair[0], pair[1]),
                                {image.name for image in model.images.values() if image.has_pose}))
        return out


def map_segment(database_path: Path, image_dir: Path, names: list[str], camera: CameraModel, options: SfmOptions,
                work_dir: Path) -> SegmentRecord:
    """One segment of a long walk mapped on its own, as :func:`reconstruct_walk` maps a short walk: the verified
    pairs among ``names``, their angles, fragments (lmap's initial pair, the fallback), each written as a COLMAP
    model under ``work_dir`` (replaced; lmap's own scratch folder). Seeds are set here, so the result is the same in
    any process and in any order of segments. Raises nothing when no fragment starts: the record holds none."""
    import cv2

    start = time.perf_counter()
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    log_path = work_dir / "pycolmap.log"
    segment = set(names)
    stats = {key: pair for key, pair in read_pair_stats(database_path).items()
             if pair.name1 in segment and pair.name2 in segment}
    cv2.setRNGSeed(options.seed)
    measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    pycolmap.set_random_seed(options.seed)
    run = map_fragments(database_path, image_dir, names, stats, options, _refine_intrinsics(camera, options),
                        work_dir / "fragments", log_path, calibrated=camera.calibrated)
    model_dirs = []
    for k, fragment in enumerate(run.fragments):
        model_dir = work_dir / f"model-{k:02d}"
        model_dir.mkdir()
        fragment.reconstruction.write(model_dir)
        model_dirs.append(str(model_dir))
    shutil.rmtree(work_dir / "fragments", ignore_errors=True)
    return SegmentRecord(names=list(names), model_dirs=model_dirs,
                         initial_pairs=[list(f.initial_pair) for f in run.fragments], fallback=run.fallback,
                         fallback_outcome=run.fallback_outcome, seconds=time.perf_counter() - start,
                         log_path=str(log_path))


def _map_segments(database_path: Path, image_dir: Path, names: list[str], plan: list[tuple[int, int]],
                  camera: CameraModel, options: SfmOptions, work: Path, log_path: Path | None, stage: Stage
                  ) -> tuple[FragmentRun, list[int], list[SegmentRecord]]:
    """Every segment of ``plan`` mapped by :func:`map_segment` (``segment_workers`` at once), read back in segment
    order: the fragments of all, the segment of each fragment, the records."""
    tasks = [(database_path, image_dir, names[a:b], camera, options, work / f"segment-{k:03d}")
             for k, (a, b) in enumerate(plan)]
    done_names: set[str] = set()

    def on_done(index: int, record: SegmentRecord) -> None:
        done_names.update(record.names)
        stage.set(len(done_names))

    records = run_tasks(map_segment, tasks, options.segment_workers, on_done, folders=[t[-1] for t in tasks])
    if log_path is not None:
        with open(log_path, "ab") as log:  # the segments' logs in segment order, whoever finished first
            for record in records:
                log.write(Path(record.log_path).read_bytes())
    fragments: list[Fragment] = []
    segment_of: list[int] = []
    for k, record in enumerate(records):
        loaded = record.fragments()
        fragments += loaded
        segment_of += [k] * len(loaded)
    fallbacks = [(k, r.fallback) for k, r in enumerate(records) if r.fallback is not None]
    fallback = None
    if fallbacks:
        fallback = dict(fallbacks[0][1], frames=sum(f["frames"] for _, f in fallbacks),
                        models=sorted((m for _, f in fallbacks for m in f["models"]), key=lambda m: -m["frames"]),
                        segments=[k for k, _ in fallbacks])
    outcome = next((r.fallback_outcome for r in records if r.fallback_outcome is not None), None)
    return FragmentRun(fragments, fallback, outcome), segment_of, records


def reconstruct_walk(database_path: Path, traversal: Traversal, camera: CameraModel, out_dir: Path,
                     options: SfmOptions, log_path: Path | None = None,
                     progress: bool = True, names: list[str] | None = None
                     ) -> tuple[pycolmap.Reconstruction, SfmReport]:
    """ONE model of the walk: fragments mapped incrementally, bridged, merged, bundle-adjusted. ``names``: the
    frames to map, in recording order (the keyframes; None: every frame of the traversal). More than
    ``segment_frames`` frames: overlapping segments mapped independently (:func:`map_segment`), joined by the same
    bridging, then a bounded global adjustment (docs/sfm.md, "Segments")."""
    names = traversal.names() if names is None else list(names)
    report = SfmReport(num_frames=len(names))
    refine = _refine_intrinsics(camera, options)
    plan = plan_segments(len(names), options.segment_frames, options.segment_overlap)
    segmented = len(plan) > 1
    work = out_dir / ("segments" if segmented else "fragments")
    if not segmented:
        stats = read_pair_stats(database_path)
        import cv2
        cv2.setRNGSeed(options.seed)
        measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
        pycolmap.set_random_seed(options.seed)
    start = time.perf_counter()
    with Stage("mapping", len(names), quiet=not progress) as stage:
        if segmented:
            run, segment_of, records = _map_segments(database_path, traversal.image_dir, names, plan, camera,
                                                     options, work, log_path, stage)
        else:
            run = map_fragments(database_path, traversal.image_dir, names, stats, options, refine, work, log_path,
                                stage.set, calibrated=camera.calibrated)
    report.seconds["incremental_mapping"] = time.perf_counter() - start
    fragments = run.fragments
    report.fallback = run.fallback
    if segmented:
        stats = read_pair_stats(database_path)
        report.counts["segments"] = len(plan)
        report.seconds["segments_summed"] = sum(r.seconds for r in records)  # over wall time: the workers' speed-up
    if not fragments or report.fallback is not None:
        diagnosis = initialisation_diagnosis(database_path, names, stats, camera, options, run.fallback_outcome)
        if not fragments:
            raise InitialisationError(diagnosis["message"], diagnosis)
        report.fallback["message"] = fallback_warning(diagnosis, report.fallback, len(names))
        report.fallback["diagnosis"] = diagnosis
        warn(report.fallback["message"])
    for k, fragment in enumerate(fragments):
        first, last = fragment.first_last
        report.fragments.append({"frames": len(fragment.names), "first": first, "last": last,
                                 "initial_pair": list(fragment.initial_pair),
                                 "points": fragment.reconstruction.num_points3D(),
                                 **({"segment": segment_of[k]} if segmented else {})})
    if len(fragments) == 1:
        merged = fragments[0].reconstruction  # incremental mapping already used every verified match
    else:
        start = time.perf_counter()
        with native_log_to(log_path):
            merged = merge_fragments(fragments, stats, database_path, options, report)
        report.seconds["merge_fragments"] = time.perf_counter() - start
        # A segmented walk's join is bounded: its segments are adjusted already, the join only settles the seams
        # and the loops, so each adjustment gets a cap on its iterations (docs/sfm.md, "Segments").
        rounds, max_iterations = ((options.segment_ba_rounds, options.segment_ba_max_iterations) if segmented
                                  else (options.global_ba_rounds, None))
        start = time.perf_counter()
        with Stage("bundle adjustment", rounds, quiet=not progress) as stage:
            for _ in range(rounds):
                with native_log_to(log_path):
                    merged = triangulate_and_adjust(merged, database_path, traversal.image_dir,
                                                     out_dir / "triangulated", options, refine, max_iterations)
                stage.advance()
        report.seconds["global_bundle_adjustment"] = time.perf_counter() - start
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out_dir / "triangulated", ignore_errors=True)
    _fill_report(report, merged, names, stats, database_path)
    return merged, report


def _unique(pairs: list[PairStat]) -> list[PairStat]:
    seen: set[tuple[int, int]] = set()
    return [p for p in pairs if not ((p.image_id1, p.image_id2) in seen or seen.add((p.image_id1, p.image_id2)))]


def _angle_text(angle: float | None) -> str:
    return "not measured" if angle is None else f"{angle:.1f} deg"


def _below(value: float, limit: float) -> str:
    """``value`` with one decimal, rounded down when it lies under ``limit`` (2.98 under 3 reads 2.9, not 3.0)."""
    return f"{np.floor(value * 10) / 10:.1f}" if value < limit else f"{value:.1f}"


def _pair_record(pair: PairStat) -> dict:
    return {"pair": [pair.name1, pair.name2], "inliers": pair.num_inliers, "geometry": geometry_name(pair.config),
            "angle_deg": _rounded(pair.tri_angle_deg)}


def initialisation_diagnosis(database_path: Path, names: list[str], stats: dict[tuple[int, int], PairStat],
                             camera: CameraModel, options: SfmOptions, fallback_outcome: str | None) -> dict:
    """Why lmap's initial-pair rule found no pair: the pair behind each limit, what to record differently.

    Angles are measured here for every general pair (the rule itself measures only pairs with enough inliers),
    so that no figure is a placeholder."""
    with native_log_to(None):
        features = feature_counts(database_path, names)
        measure_triangulation_angles(stats, database_path, camera, options.min_pair_inliers)
    pairs = sorted(stats.values(), key=lambda p: (-p.num_inliers, p.image_id1, p.image_id2))
    general = [p for p in pairs if p.config in (CALIBRATED, UNCALIBRATED)]
    configs = initial_configs(options, camera.calibrated)
    starting = [p for p in general if p.config in configs]  # general pairs of the configurations that may start
    enough = [p for p in starting if p.num_inliers >= options.init_min_inliers]
    measured = [p for p in starting if p.tri_angle_deg is not None]
    median_features = int(np.median(features)) if features else 0
    widest = max((p for p in enough if p.tri_angle_deg is not None), key=lambda p: p.tri_angle_deg, default=None)
    widest_any = max(measured, key=lambda p: p.tri_angle_deg, default=None)
    parts = [f"no model: no pair of frames can start a reconstruction. {len(names)} frames, median "
             f"{median_features} SIFT features per frame; {len(stats)} verified pairs, {len(general)} of them with "
             "general (non-planar, non-rotation) geometry."]
    advice = []
    if not pairs:
        parts.append("No two frames share enough verified matches.")
    elif widest is not None:
        parts.append(f"Best pair {widest.name1}-{widest.name2}: {widest.num_inliers} inliers, triangulation angle "
                     f"{_below(widest.tri_angle_deg, options.init_min_angle_deg)} deg (needs "
                     f"{options.init_min_angle_deg:g} deg).")
    elif starting:
        best = starting[0]
        parts.append(f"Best pair {best.name1}-{best.name2}: {best.num_inliers} inliers (needs "
                     f"{options.init_min_inliers}), triangulation angle {_angle_text(best.tri_angle_deg)}.")
    if widest_any is not None and widest_any is not widest and widest_any.tri_angle_deg >= options.init_min_angle_deg:
        parts.append(f"Widest angle {widest_any.name1}-{widest_any.name2}: {widest_any.tri_angle_deg:.1f} deg, but "
                     f"{widest_any.num_inliers} inliers (needs {options.init_min_inliers}).")
    refused = [p for p in general if p.config not in configs and p.num_inliers >= options.init_min_inliers
               and p.tri_angle_deg is not None and p.tri_angle_deg >= options.init_min_angle_deg]
    if refused:
        parts.append(f"{len(refused)} general pairs pass the limits but are UNCALIBRATED (a fundamental matrix fits "
                     "many more of their matches than any essential matrix of the given calibration: wrong matches "
                     "on repeated texture, or a wrong calibration), and with a given calibration only CALIBRATED "
                     "pairs start a fragment (SfmOptions.init_calibrated_only).")
    if pairs and pairs[0].config not in (CALIBRATED, UNCALIBRATED):
        parts.append(f"Most inliers {pairs[0].name1}-{pairs[0].name2}: {pairs[0].num_inliers}, but "
                     f"{geometry_name(pairs[0].config)} (lmap starts only from general geometry).")
    if fallback_outcome:
        parts.append(fallback_outcome + ".")  # it starts with "pycolmap", lower case
    # What to record differently, from the limit that stopped it.
    if median_features < 300 or not pairs:
        advice.append("aim at textured surfaces (plain walls, floors and sky give few features) and avoid blur "
                      "(move slower, more light)")
    if not general and pairs:
        advice.append("every pair's matches fit one plane or a pure rotation (the camera turned on the spot, faced one "
                      "flat surface, or moved straight ahead with little parallax): move past the scene, sideways as "
                      "well as forward, so that near and far things shift against each other")
    if starting and (widest is None or widest.tri_angle_deg < options.init_min_angle_deg) and \
            (widest is not None or (widest_any is not None and widest_any.tri_angle_deg < options.init_min_angle_deg)):
        advice.append("add sideways motion: a camera moving straight ahead (a corridor, a road) sees almost no "
                      "parallax near the centre of its view; walk a gentle zig-zag or sidestep, or keep fewer frames "
                      "(--every 2) so that the frames of a pair are farther apart")
    if starting and not enough:
        advice.append("move slower or record more frames per second, so that neighbouring frames share more matches")
    advice.append("or lower --init-min-angle / --init-min-inliers to accept a weaker start")
    message = " ".join(parts) + " To record it again: " + "; ".join(advice) + "."
    return {"message": message, "frames": len(names), "median_features": median_features,
            "verified_pairs": len(stats), "general_pairs": len(general),
            "limits": {"min_inliers": options.init_min_inliers, "min_angle_deg": options.init_min_angle_deg,
                       "good_angle_deg": options.init_good_angle_deg},
            "best_pair": _pair_record(widest) if widest is not None else (_pair_record(starting[0]) if starting
                                                                          else None),
            "widest_angle": _pair_record(widest_any) if widest_any is not None else None,
            "most_inliers": _pair_record(pairs[0]) if pairs else None,
            # For the report's table: the pairs with most inliers, then the general pairs with the widest angles.
            "candidates": [_pair_record(p) for p in _unique(pairs[:8] + sorted(
                measured, key=lambda p: -p.tri_angle_deg)[:8])],
            "fallback": fallback_outcome, "advice": advice}


def fallback_warning(diagnosis: dict, fallback: dict, num_frames: int) -> str:
    """The warning of a map started by plain pycolmap's incremental mapping: why lmap's rule refused, what
    pycolmap started from and how weak it is, what to record differently."""
    best = diagnosis.get("best_pair")
    min_angle = diagnosis["limits"]["min_angle_deg"]
    angle = "not measured" if best is None or best["angle_deg"] is None else f"{_below(best['angle_deg'], min_angle)} deg"
    refused = (f"best pair {best['pair'][0]}-{best['pair'][1]}: {best['inliers']} inliers, triangulation angle "
               f"{angle}, needs {min_angle:g} deg and "
               f"{diagnosis['limits']['min_inliers']} inliers of general geometry") if best else "no pair of general geometry"
    largest = fallback["models"][0]
    start = ("from " + "-".join(largest["initial_pair"])) if largest["initial_pair"] else ""
    spread = f" in {len(fallback['models'])} models" if len(fallback["models"]) > 1 else ""
    advice = [a for a in diagnosis["advice"] if not a.startswith("or lower")] or [
        "add sideways motion (a gentle zig-zag or a sidestep) and aim at textured surfaces"]
    return (f"no pair passes lmap's initial-pair limits ({refused}); plain pycolmap's incremental mapping "
            f"({fallback['how']}) started the map {start} instead: {fallback['frames']} of {num_frames} frames"
            f"{spread}, median triangulation angle at its points {_angle_text(largest['median_point_angle_deg'])}. "
            "WEAK GEOMETRY: check the map (lmap evaluate-map, the report) before relying on it. To record it again: "
            + "; ".join(advice) + ".")


def _fill_report(report: SfmReport, reconstruction: pycolmap.Reconstruction, names: list[str],
                 stats: dict[tuple[int, int], PairStat], database_path: Path) -> None:
    registered = {image.name for image in reconstruction.images.values() if image.has_pose}
    report.registered = len(registered)
    report.num_points = reconstruction.num_points3D()
    report.mean_reprojection_error_px = float(reconstruction.compute_mean_reprojection_error())
    report.mean_track_length = float(reconstruction.compute_mean_track_length()) if report.num_points else 0.0
    missing = [n for n in names if n not in registered]
    if not missing:
        return
    keypoints = dict(zip(names, feature_counts(database_path, names)))
    pairs_of: dict[str, list[PairStat]] = {}  # one pass over the pairs, not one per missing frame
    for pair in stats.values():
        pairs_of.setdefault(pair.name1, []).append(pair)
        pairs_of.setdefault(pair.name2, []).append(pair)
    for name in missing:
        pairs = pairs_of.get(name, [])
        to_registered = [p.num_inliers for p in pairs if (p.name2 if p.name1 == name else p.name1) in registered]
        best = max(to_registered, default=0)
        if keypoints[name] < 100:
            reason = "too few features (blur or a textureless view)"
        elif not pairs:
            reason = "no verified pair with any frame"
        elif best < 30:
            reason = "too few inlier matches with registered frames"
        else:
            reason = "matches exist but pose estimation failed (too few 3-D points seen, or inconsistent)"
        report.unregistered.append(UnregisteredFrame(name, keypoints[name], len(pairs), best, reason))
