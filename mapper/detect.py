"""Step: run the live landmark detector over a traversal and write what it found (issue 3, `lmap detect`).

``run_detection`` feeds every frame, in recording order, to one :class:`landmarks.detector.LandmarkDetector`
(exactly what a robot runs live) and writes into ``out_dir``:

* ``detections.jsonl`` -- one line per frame, in order:
  ``{"frame": NAME, "index": i, "detected": true|false, "points": n, "boxes": [[x0, y0, x1, y1], ...]}``
  (``detected``: FAST ran on this frame; boxes in frame pixels, OpenCV convention: the centre of the top-left
  pixel is (0, 0), a point (x, y) is inside when x0 <= x < x1 and y0 <= y < y1);
* ``tracks.npz`` -- every frame's points with their track ids (read back with :func:`read_tracks`);
* ``detections_contact_sheet.png`` -- a few frames with their points and boxes;
* ``overlays/`` -- every frame with its points and boxes drawn (JPEG), when ``overlays`` is set.

Files are written to a temporary name in ``out_dir`` and renamed into place, so a crash never leaves half a file.
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from export.buildfiles import DETECTIONS_FILE
from export.buildfiles import read_detections as read_detection_records
from export.files import write_bytes_atomic
from landmarks.carry import box_iou
from landmarks.detector import FrameDetections, LandmarkDetector
from landmarks.options import DetectorOptions
from landmarks.pyramid import pyramid_levels
from landmarks.saliency import Box
from landmarks.tracker import TrackedPoints
from mapper.console import Stage
from mapper.errors import InputError
from mapper.traversal import Traversal


TRACKS_FILE = "tracks.npz"
CONTACT_SHEET_FILE = "detections_contact_sheet.png"
OVERLAYS_DIR = "overlays"
REPEATABILITY_IOU = 0.5  # a box in frame t is repeated when a box of frame t+1 overlaps it with IoU >= this
CONTACT_SHEET_FRAMES = 8
CONTACT_SHEET_COLUMNS = 4

# BGR colours: points by pyramid level (fine = green ... coarse = red), boxes in magenta.
LEVEL_COLOURS = [(0, 220, 0), (0, 220, 220), (0, 140, 255), (0, 0, 255), (255, 0, 180), (255, 255, 255)]
BOX_COLOUR = (255, 0, 255)


@dataclass
class DetectionSummary:
    """What :func:`run_detection` did and wrote."""

    frames: int
    detection_frames: int  # frames where FAST ran
    boxes: int  # over all frames
    points: int  # over all frames
    detector_seconds: float  # time inside LandmarkDetector.process only (no decoding, no writing)
    repeated_boxes: int  # boxes of frames 0..n-2 overlapped by a box of the next frame with IoU >= 0.5
    compared_boxes: int  # boxes of frames 0..n-2
    out_dir: Path
    detections_path: Path
    tracks_path: Path
    contact_sheet_path: Path
    overlays_dir: Path | None
    options: DetectorOptions
    names: list[str] = field(repr=False)  # frame names, in order
    detections: list[FrameDetections] = field(repr=False)  # per frame, in order: points with ids, boxes

    @property
    def mean_boxes_per_frame(self) -> float:
        return self.boxes / self.frames if self.frames else 0.0

    @property
    def mean_points_per_frame(self) -> float:
        return self.points / self.frames if self.frames else 0.0

    @property
    def frames_per_second(self) -> float:
        """Throughput of the detector alone."""
        return self.frames / self.detector_seconds if self.detector_seconds > 0 else float("inf")

    @property
    def repeatability(self) -> float | None:
        """Share of boxes in frame t overlapping a box in frame t+1 with IoU >= 0.5 (None: no box to compare)."""
        return self.repeated_boxes / self.compared_boxes if self.compared_boxes else None

    def points_by_frame(self) -> dict[str, TrackedPoints]:
        """Frame name -> its points (track ids, xy in frame pixels, levels), in recording order."""
        return {name: d.points for name, d in zip(self.names, self.detections)}

    def to_dict(self) -> dict:
        """Plain figures, for manifests and reports."""
        return {
            "frames": self.frames, "detection_frames": self.detection_frames, "boxes": self.boxes,
            "mean_boxes_per_frame": self.mean_boxes_per_frame, "mean_points_per_frame": self.mean_points_per_frame,
            "detector_seconds": self.detector_seconds, "frames_per_second": self.frames_per_second,
            "repeatability": self.repeatability, "repeated_boxes": self.repeated_boxes,
            "compared_boxes": self.compared_boxes, "repeatability_iou": REPEATABILITY_IOU,
            "detections": str(self.detections_path), "tracks": str(self.tracks_path),
            "contact_sheet": str(self.contact_sheet_path),
            "overlays": str(self.overlays_dir) if self.overlays_dir else None,
            "options": self.options.to_dict(),
        }

    def moved_to(self, out_dir: Path) -> "DetectionSummary":
        """The same summary after its folder was renamed to ``out_dir`` (staging published as OUT)."""
        def moved(path: Path | None) -> Path | None:
            return None if path is None else out_dir / path.relative_to(self.out_dir)

        return replace(self, out_dir=out_dir, detections_path=moved(self.detections_path),
                       tracks_path=moved(self.tracks_path), contact_sheet_path=moved(self.contact_sheet_path),
                       overlays_dir=moved(self.overlays_dir))

    def format_summary(self) -> str:
        lines = [
            f"detect: {self.frames} frames ({self.detection_frames} detection frames, FAST every "
            f"{self.options.detection_interval}), {self.boxes} landmark boxes ({self.mean_boxes_per_frame:.2f} per "
            f"frame), {self.mean_points_per_frame:.0f} points per frame",
            f"detector alone: {self.detector_seconds:.2f} s, {self.frames_per_second:.1f} frames/s",
        ]
        if self.repeatability is None:
            lines.append("repeatability: no boxes to compare")
        else:
            lines.append(f"repeatability: {100 * self.repeatability:.1f} % of the boxes in frame t overlap a box in "
                         f"frame t+1 with IoU >= {REPEATABILITY_IOU} ({self.repeated_boxes} of {self.compared_boxes})")
        written = [self.detections_path, self.tracks_path, self.contact_sheet_path]
        lines.append("wrote: " + ", ".join(str(p) for p in written)
                     + (f", {self.overlays_dir}/ ({self.frames} images)" if self.overlays_dir else ""))
        return "\n".join(lines)


def run_detection(traversal: Traversal, out_dir: str | os.PathLike, options: DetectorOptions | None = None,
                  overlays: bool = False, progress: bool = True) -> DetectionSummary:
    """Run the detector on every frame in order; write detections, tracks, a contact sheet (and overlays)."""
    options = options or DetectorOptions()
    try:
        options.validate()
        pyramid_levels(traversal.width, traversal.height, options.pyramid_min_size)
    except ValueError as error:
        raise InputError(str(error)) from None
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    overlays_dir = out_dir / OVERLAYS_DIR if overlays else None
    if overlays_dir is not None:
        overlays_dir.mkdir(exist_ok=True)

    detector = LandmarkDetector(options)
    detections: list[FrameDetections] = []
    seconds = 0.0
    with Stage("detect landmarks", total=len(traversal.frames), quiet=not progress) as stage:
        for frame in traversal.frames:
            # Always the grey decode, so detections never depend on whether overlays are drawn.
            gray = traversal.read(frame, grayscale=True)
            start = time.perf_counter()
            result = detector.process(gray)
            seconds += time.perf_counter() - start
            detections.append(result)
            if overlays_dir is not None:
                image = draw_detections(traversal.read(frame), result)
                cv2.imwrite(str(overlays_dir / overlay_name(frame.name)), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
            stage.advance()

    names = traversal.names()
    detections_path = out_dir / DETECTIONS_FILE
    tracks_path = out_dir / TRACKS_FILE
    contact_sheet_path = out_dir / CONTACT_SHEET_FILE
    write_bytes_atomic(detections_path, "".join(json.dumps(detection_record(name, d)) + "\n"
                                           for name, d in zip(names, detections)).encode())
    write_bytes_atomic(tracks_path, _tracks_npz_bytes(names, detections))
    write_bytes_atomic(contact_sheet_path, _png_bytes(contact_sheet(traversal, detections)))
    repeated, compared = box_repeatability([d.boxes for d in detections])
    return DetectionSummary(
        frames=len(detections), detection_frames=sum(d.detected for d in detections),
        boxes=sum(len(d.boxes) for d in detections), points=sum(len(d.points) for d in detections),
        detector_seconds=seconds, repeated_boxes=repeated, compared_boxes=compared, out_dir=out_dir,
        detections_path=detections_path, tracks_path=tracks_path, contact_sheet_path=contact_sheet_path,
        overlays_dir=overlays_dir, options=options, names=names, detections=detections)


def detection_record(name: str, detections: FrameDetections) -> dict:
    """One line of detections.jsonl."""
    return {"frame": name, "index": detections.index, "detected": bool(detections.detected),
            "points": len(detections.points),
            "boxes": [[round(v, 2) for v in box] for box in detections.boxes]}


def read_detections(out_dir: str | os.PathLike) -> list[dict]:
    """The records of ``OUT/detections.jsonl``, in frame order."""
    path = Path(out_dir) / DETECTIONS_FILE
    if not path.is_file():
        raise InputError(f"{path} does not exist: run `lmap detect` (or `lmap build`) into {out_dir} first")
    return read_detection_records(path)


def read_tracks(out_dir: str | os.PathLike) -> dict[str, TrackedPoints]:
    """Frame name -> its points (track ids, xy frame pixels OpenCV convention, levels) from ``OUT/tracks.npz``.

    Same content as :meth:`DetectionSummary.points_by_frame`; a track id names one physical point in every frame
    where it appears.
    """
    path = Path(out_dir) / TRACKS_FILE
    if not path.is_file():
        raise InputError(f"{path} does not exist: run `lmap detect` (or `lmap build`) into {out_dir} first")
    with np.load(path) as data:
        names = [str(n) for n in data["names"]]
        frame = data["frame"]
        ids, xy, levels = data["track_id"], data["xy"], data["level"]
    # Rows are sorted by frame: split at frame boundaries.
    bounds = np.searchsorted(frame, np.arange(len(names) + 1))
    return {name: TrackedPoints(ids[a:b].astype(np.int64), xy[a:b].astype(np.float32), levels[a:b].astype(np.int8))
            for name, a, b in zip(names, bounds[:-1], bounds[1:])}


def box_repeatability(boxes_per_frame: list[list[Box]], iou: float = REPEATABILITY_IOU) -> tuple[int, int]:
    """(boxes of frame t overlapped by a box of frame t+1 with IoU >= ``iou``, boxes of frames 0..n-2)."""
    repeated = compared = 0
    for boxes, next_boxes in zip(boxes_per_frame[:-1], boxes_per_frame[1:]):
        compared += len(boxes)
        repeated += sum(any(box_iou(box, other) >= iou for other in next_boxes) for box in boxes)
    return repeated, compared


def overlay_name(frame_name: str) -> str:
    """File name of a frame's overlay: the frame's path flattened, as JPEG."""
    return str(Path(frame_name).with_suffix(".jpg")).replace(os.sep, "_").replace("/", "_")


def draw_detections(image: np.ndarray, detections: FrameDetections) -> np.ndarray:
    """A copy of the BGR (or grey) frame with the points (coloured by level) and the boxes drawn."""
    canvas = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    points = detections.points
    for (x, y), level in zip(points.xy, points.levels):
        colour = LEVEL_COLOURS[min(int(level), len(LEVEL_COLOURS) - 1)]
        cv2.circle(canvas, (int(round(x)), int(round(y))), 1 + int(level), colour, 1, cv2.LINE_AA)
    for x0, y0, x1, y1 in detections.boxes:
        cv2.rectangle(canvas, (int(round(x0)), int(round(y0))), (int(round(x1)), int(round(y1))), BOX_COLOUR, 2)
    label = (f"#{detections.index} {'FAST' if detections.detected else 'LK'} {len(points)} pts "
             f"{len(detections.boxes)} boxes")
    cv2.putText(canvas, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def contact_sheet(traversal: Traversal, detections: list[FrameDetections],
                  count: int = CONTACT_SHEET_FRAMES, columns: int = CONTACT_SHEET_COLUMNS) -> np.ndarray:
    """Up to ``count`` frames spread over the traversal, drawn with their detections, tiled at half size."""
    picks = sorted(set(np.linspace(0, len(detections) - 1, min(count, len(detections))).round().astype(int)))
    tile_w, tile_h = max(1, traversal.width // 2), max(1, traversal.height // 2)
    tiles = []
    for i in picks:
        drawn = draw_detections(traversal.read(traversal.frames[i]), detections[i])
        tiles.append(cv2.resize(drawn, (tile_w, tile_h), interpolation=cv2.INTER_AREA))
    while len(tiles) % columns and len(tiles) > columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r:r + columns]) for r in range(0, len(tiles), columns)]
    return np.vstack(rows)


def _tracks_npz_bytes(names: list[str], detections: list[FrameDetections]) -> bytes:
    frame = np.concatenate([np.full(len(d.points), d.index, np.int32) for d in detections])
    arrays = {
        "names": np.array(names, dtype=str),
        "frame": frame,
        "track_id": np.concatenate([d.points.ids for d in detections]).astype(np.int64),
        "xy": np.concatenate([d.points.xy for d in detections]).astype(np.float32).reshape(-1, 2),
        "level": np.concatenate([d.points.levels for d in detections]).astype(np.int8),
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def _png_bytes(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError("could not encode the contact sheet as PNG")
    return encoded.tobytes()
