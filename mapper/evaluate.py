"""``lmap evaluate-map``: how much of the walk a map holds and how accurate it is against ground truth."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from export.buildfiles import MANIFEST_FILE, read_manifest
from mapper.errors import InputError
from mapper.inputs import read_text_input
from mapper.poses import read_pose_file, trajectory_error
from mapper.traversal import longest_missing_run


@dataclass
class MapEvaluation:
    frames: int  # frames in the build's input
    registered: int  # frames with a pose in the map
    frames_with_ground_truth: int  # registered frames that the ground truth names
    longest_unregistered_run: int  # most consecutive input frames without a pose
    ate_rmse_m: float  # RMSE of camera centres after a Sim3 alignment onto the ground truth
    ate_median_m: float
    ate_max_m: float
    sim3_scale: float  # scale of that alignment (1.0 for a map built with --align-to on metric poses)
    units: str

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        return "\n".join([
            f"registered frames          {self.registered}/{self.frames}",
            f"longest unregistered run   {self.longest_unregistered_run}",
            f"ATE (RMSE after Sim3)      {self.ate_rmse_m:.4f} m  over {self.frames_with_ground_truth} frames",
            f"ATE median / max           {self.ate_median_m:.4f} / {self.ate_max_m:.4f} m",
            f"Sim3 scale to ground truth {self.sim3_scale:.4f}  (map units: {self.units})",
        ])


def load_build(out_dir: Path) -> tuple[dict, dict]:
    """The manifest and the keyframe poses of a finished build (export.buildfiles reads and checks the manifest)."""
    out_dir = Path(out_dir)
    return read_manifest(out_dir), read_pose_file(out_dir / "keyframes.txt")


def manifest_frame_names(manifest: dict, where: Path) -> list[str]:
    """``input.frame_names`` of a manifest, or an InputError naming the field."""
    names = manifest["input"].get("frame_names") if isinstance(manifest.get("input"), dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{where}: field input.frame_names (the list of frame names) is missing or not a list "
                         "of names; rebuild with `lmap build`")
    return names


def evaluate_map(out_dir: Path, ground_truth: Path) -> MapEvaluation:
    manifest, keyframes = load_build(out_dir)
    reference = read_pose_file(ground_truth)
    names = manifest_frame_names(manifest, Path(out_dir) / MANIFEST_FILE)
    ate = trajectory_error(keyframes, reference)
    return MapEvaluation(frames=len(names), registered=len(keyframes), frames_with_ground_truth=ate.num_frames,
                         longest_unregistered_run=longest_missing_run(names, set(names) - set(keyframes)),
                         ate_rmse_m=ate.rmse, ate_median_m=ate.median, ate_max_m=ate.max,
                         sim3_scale=ate.alignment.scale, units=str(manifest.get("units", "unknown")))


RECALL_THRESHOLDS = ((0.05, 5.0), (0.10, 5.0), (0.25, 5.0), (0.5, 10.0))  # (metres, degrees)
GROSS_ERROR = (0.5, 10.0)  # localized but off by more than this (either) is a gross error


@dataclass
class LocalizationEvaluation:
    queries: int
    localized: int
    failures: int  # not localized: counted as failures, never given a pose
    gross_errors: int  # localized but off by > 0.5 m or > 10 deg
    median_translation_m: float  # over localized queries
    median_rotation_deg: float
    recall: dict  # "0.25m/5deg" -> share of ALL queries within both thresholds
    median_ms: float
    aligned_with_map_keyframes: bool
    # Each gross error, in query order: image, translation_m, rotation_deg, and what the result said of it (inliers,
    # landmarks; for a sequence its method, "global", "tracked" or "lost", and tracking_lost: why tracking was
    # dropped).
    gross_error_queries: list[dict] = field(default_factory=list)
    # Each failure, in query order: image, the localizer's reason (no error: a failure has no pose), and for a
    # sequence its method and tracking_lost.
    failed_queries: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        lines = [f"queries                 {self.queries}",
                 f"localized / failures    {self.localized} / {self.failures}",
                 f"gross errors            {self.gross_errors}  (localized, off by > {GROSS_ERROR[0]} m or "
                 f"> {GROSS_ERROR[1]:.0f} deg)",
                 f"median error            {self.median_translation_m:.3f} m, {self.median_rotation_deg:.2f} deg",
                 "recall                  " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in self.recall.items()),
                 f"median time             {self.median_ms:.0f} ms per query"]
        if self.gross_error_queries:
            lines.append(f"gross errors by query ({len(self.gross_error_queries)}):")
            width = max(len(_one_line(q["image"], 200)) for q in self.gross_error_queries)
            for query in self.gross_error_queries:
                said = [f"{query['inliers']} inliers" if query.get("inliers") is not None else "",
                        f"landmarks {', '.join(map(str, query['landmarks']))}" if query.get("landmarks") else "",
                        str(query["method"]) if query.get("method") else "",
                        f"tracking lost: {query['tracking_lost']}" if query.get("tracking_lost") else ""]
                said_text = "; ".join(p for p in said if p)
                lines.append(f"  {_one_line(query['image'], 200):<{width}}  {query['translation_m']:8.3f} m  "
                             f"{query['rotation_deg']:7.2f} deg" + (f"  ({said_text})" if said_text else ""))
        if self.failed_queries:
            lines.append(f"failures by query ({len(self.failed_queries)}):")
            width = max(len(_one_line(q["image"], 200)) for q in self.failed_queries)
            for query in self.failed_queries:
                method = f"{query['method']}: " if query.get("method") else ""
                lost = f" (tracking lost: {query['tracking_lost']})" if query.get("tracking_lost") else ""
                lines.append(f"  {_one_line(query['image'], 200):<{width}}  {method}{query['reason']}{lost}")
        return "\n".join(lines)


def read_results(path: Path) -> list[dict]:
    """The records of an ``lmap localize`` results file, each checked: ``image`` (a name), ``localized`` (true or
    false), ``world_from_cam`` (16 finite numbers when localized), ``time_ms`` (a number or null)."""
    path = Path(path)
    records = []
    for line_no, line in enumerate(read_text_input(path, "results file").split("\n"), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise InputError(f"{path}:{line_no}: not a JSON line ({error.msg})") from None
        check_result_record(record, f"{path}:{line_no}")
        records.append(record)
    if not records:
        raise InputError(f"results file {path} holds no results")
    return records


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_result_record(record, where: str) -> None:
    """An InputError naming ``where`` and the field when ``record`` is not a localize result."""
    if not isinstance(record, dict):
        raise InputError(f"{where}: a result is a JSON object with 'image' and 'localized', got {type(record).__name__}")
    if "image" not in record or "localized" not in record:
        raise InputError(f"{where}: a result needs 'image' and 'localized'")
    if not isinstance(record["image"], str):
        raise InputError(f"{where}: field 'image' must be the query's name (a string), got {record['image']!r:.60}")
    if not isinstance(record["localized"], bool):
        raise InputError(f"{where}: field 'localized' must be true or false, got {record['localized']!r:.60}")
    if record["localized"]:
        pose = record.get("world_from_cam")
        if not isinstance(pose, list) or len(pose) != 16 or not all(_finite_number(v) for v in pose):
            raise InputError(f"{where}: a localized result needs field 'world_from_cam': 16 finite numbers "
                             f"(row-major 4x4), got {json.dumps(pose)[:60]}")
    if record.get("time_ms") is not None and not _finite_number(record["time_ms"]):
        raise InputError(f"{where}: field 'time_ms' must be a number or null, got {record['time_ms']!r:.60}")


def rotation_error_deg(a, b) -> float:
    import numpy as np

    relative = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0))))


def evaluate_localization(results_path: Path, ground_truth: Path,
                          map_keyframes: dict | None = None) -> LocalizationEvaluation:
    """Errors of localized queries against ground truth; failures count as failures.

    With ``map_keyframes`` (name -> world_from_cam of the map), the map frame is first Sim3-aligned onto the
    ground truth using the keyframes only (never the queries' own ground truth).
    """
    import numpy as np

    from mapper.poses import ground_truth_names, umeyama

    records = read_results(results_path)
    reference = read_pose_file(ground_truth)
    missing = [r["image"] for r in records if r["image"] not in reference]
    if missing:
        raise InputError(f"{len(missing)} queries have no ground truth in {ground_truth} (first: {missing[0]})")
    query_names = {r["image"] for r in records}
    sim = None
    if map_keyframes:
        # A site map's keyframes are LABEL/IMAGE: each is matched to the walk's own ground-truth name.
        truth_of = ground_truth_names(map_keyframes, reference)
        common = sorted(n for n, truth in truth_of.items() if truth not in query_names)
        if len(common) < 3:
            raise InputError("fewer than 3 map keyframes have ground truth to align the map with")
        sim = umeyama(np.array([map_keyframes[n][:3, 3] for n in common]),
                      np.array([reference[truth_of[n]][:3, 3] for n in common]))
    translation, rotation, times = [], [], []
    within = {f"{m:g}m/{d:g}deg": 0 for m, d in RECALL_THRESHOLDS}
    gross_queries, failed_queries = [], []
    for record in records:
        if record.get("time_ms") is not None:
            times.append(float(record["time_ms"]))
        if not record["localized"]:
            reason = record.get("reason")
            failed_queries.append({"image": record["image"],
                                   "reason": _one_line(reason) if isinstance(reason, str) and reason.strip()
                                   else "no reason given in the results file", **_method_of(record)})
            continue
        pose = np.array(record["world_from_cam"], dtype=float).reshape(4, 4)
        if sim is not None:
            pose = sim.apply_pose(pose)
        truth = reference[record["image"]]
        t_err = float(np.linalg.norm(pose[:3, 3] - truth[:3, 3]))
        r_err = rotation_error_deg(pose, truth)
        translation.append(t_err)
        rotation.append(r_err)
        for (metres, degrees), key in zip(RECALL_THRESHOLDS, within):
            within[key] += int(t_err <= metres and r_err <= degrees)
        if t_err > GROSS_ERROR[0] or r_err > GROSS_ERROR[1]:
            gross_queries.append({"image": record["image"], "translation_m": t_err, "rotation_deg": r_err,
                                  **_what_the_result_said(record)})
    n = len(records)
    return LocalizationEvaluation(
        queries=n, localized=len(translation), failures=n - len(translation), gross_errors=len(gross_queries),
        gross_error_queries=gross_queries, failed_queries=failed_queries,
        median_translation_m=float(np.median(translation)) if translation else float("nan"),
        median_rotation_deg=float(np.median(rotation)) if rotation else float("nan"),
        recall={k: v / n for k, v in within.items()}, median_ms=float(np.median(times)) if times else float("nan"),
        aligned_with_map_keyframes=sim is not None)


def _one_line(text: str, limit: int = 300) -> str:
    """A reason as one printable line (a results file is input: it may hold anything)."""
    flat = " ".join("".join(ch if ch.isprintable() else " " for ch in text).split())
    return flat if len(flat) <= limit else flat[:limit - 3] + "..."


def _what_the_result_said(record: dict) -> dict:
    """The figures of a localized result that help to see why it went wrong: inliers, landmarks, method (optional
    fields; what is missing or not of its type is left out)."""
    said = {}
    if isinstance(record.get("inliers"), int) and not isinstance(record["inliers"], bool):
        said["inliers"] = record["inliers"]
    landmarks = record.get("landmarks")
    if isinstance(landmarks, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in landmarks):
        said["landmarks"] = landmarks[:50]
    return {**said, **_method_of(record)}


def _method_of(record: dict) -> dict:
    """How a sequence's result was obtained (``method``: "global", "tracked", "lost") and why tracking was dropped on
    that frame (``tracking_lost``), when the results file says; {} for single images."""
    return {key: _one_line(record[key], 200) for key in ("method", "tracking_lost") if isinstance(record.get(key), str)}


def map_keyframe_poses(map_path: Path) -> dict:
    """name -> world_from_cam of a map's keyframes: from map.lmap, or from a build folder's keyframes.txt."""
    map_path = Path(map_path)
    if map_path.is_dir():
        return read_pose_file(map_path / "keyframes.txt")
    from export.topomap import read_map

    return {k.name: k.world_from_cam for k in read_map(map_path).keyframes}
