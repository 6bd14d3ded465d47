"""What changed between the walks of a map, as ``lmap changes`` prints it and the report shows it.

The judging is ``landmarks.changes`` (pure, no I/O); this module reads a map (a file or a build folder), picks the
walks to compare (the stored judgement: the latest walk against the earlier ones; ``since``: the walks added after
a label against that label and the walks before it, judged again from the stored evidence) and turns the result
into lines or one JSON document. Never imports ``mapper``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from export.errors import MapFileError
from export.topomap import open_map, png_size
from landmarks.changes import ChangeOptions, judge_changes, status_counts
from landmarks.types import (CHANGE_GONE, CHANGE_MOVED, CHANGE_NEW, CHANGE_STABLE, CHANGE_STATUSES, CHANGE_UNKNOWN,
                             LandmarkChange, LandmarkMap, MapWalk)

MAP_FILE = "map.lmap"  # the map in a build folder
EVIDENCE_TABLE = "landmark_evidence"  # map file 1.5+: what each walk said about each landmark
CHANGED = (CHANGE_GONE, CHANGE_NEW, CHANGE_MOVED)  # what the report shows side by side (unknown: did not look)
MAX_WALK_NOTES = 10  # walks without frames in the map named one by one (the rest counted)
MAX_LABELS_SHOWN = 20  # walk labels in a line of text (the rest counted; the JSON lists every one)


class NoChangeEvidence(MapFileError):
    """A map written before change evidence was stored (schema 1.4 and older): nothing to judge from."""


class UnknownWalkLabel(ValueError):
    """``--since`` names no walk of the map (or its last one, after which nothing was added): a usage error."""


def map_file_of(path: str | Path) -> Path:
    """A map file, or the map in a build folder (``OUT/map.lmap``)."""
    path = Path(path)
    if path.is_dir():
        if not (path / MAP_FILE).is_file():
            raise MapFileError(f"{path} holds no {MAP_FILE}: give a map file or the folder `lmap build -o OUT` wrote "
                               "(a build without a landmark map has nothing to compare)")
        return path / MAP_FILE
    return path


@dataclass
class ChangesView:
    """The changes of one map: which walks were judged against which, and each landmark's status."""

    path: Path
    walks: list[MapWalk]  # every walk of the map, by walk_id
    judged: list[MapWalk]  # the later walks (the latest one, or those after --since)
    earlier: list[MapWalk]  # the walks they were judged against
    changes: list[LandmarkChange] = field(default_factory=list)  # one per landmark (ground excluded), by id
    since: str | None = None
    units: str = "unscaled"
    notes: list[str] = field(default_factory=list)  # what the statuses cannot show (a walk without frames in the map)
    looks: dict[int, str] = field(default_factory=dict)  # landmark id -> "planar blue 0.47 m": what people recognise

    @property
    def comparable(self) -> bool:
        """False for a map of one walk: nothing to compare."""
        return bool(self.judged and self.earlier)

    def listed(self) -> list[LandmarkChange]:
        """The landmarks that are not stable: gone, new, moved (each pair together), then unknown; by id within."""
        order = {status: i for i, status in enumerate((*CHANGED, CHANGE_UNKNOWN))}

        def key(change: LandmarkChange) -> tuple:
            pair = min(change.landmark_id, change.partner_id) if change.partner_id is not None else change.landmark_id
            return order.get(change.status, len(order)), pair, change.landmark_id

        return sorted((c for c in self.changes if c.status != CHANGE_STABLE), key=key)

    def summary(self) -> dict[str, int]:
        return status_counts(self.changes)

    def to_dict(self) -> dict:
        return {"map": str(self.path), "units": self.units, "walks": [w.label for w in self.walks],
                "judged": [w.label for w in self.judged], "against": [w.label for w in self.earlier],
                "since": self.since, "comparable": self.comparable, "notes": list(self.notes),
                "landmarks": [change_dict(c) for c in self.listed()],
                "summary": self.summary() if self.comparable else {}}

    def format_text(self) -> str:
        if not self.comparable and len(self.walks) >= 2:  # a stored judgement of every walk: none before them
            return (f"{self.path}: {len(self.walks)} walks, but its stored judgement judges all of them "
                    f"({walk_labels(self.judged)}) against no earlier walk: nothing to compare; "
                    "--since LABEL judges the walks after LABEL")
        if not self.comparable:
            label = self.walks[0].label if self.walks else "one walk"
            return f"{self.path}: one walk ({label}): nothing to compare (changes need a map of two or more walks)"
        unit = "m" if self.units == "metres" else "units"
        judged, earlier = walk_labels(self.judged), walk_labels(self.earlier)
        how = f"--since {self.since}" if self.since else "the latest walk, as the build judged it"
        lines = [f"{self.path}: {judged} judged against {earlier} ({how})"] + [f"  note: {n}" for n in self.notes]
        width = max((len(self.looks.get(c.landmark_id, "")) for c in self.listed()), default=0)
        for change in self.listed():
            centre = ", ".join(f"{float(v):.2f}" for v in change.center)
            line = (f"  #{change.landmark_id:<5d} {change.status:<8s} {self.looks.get(change.landmark_id, ''):<{width}s}  "
                    f"walks {','.join(change.walks) or '-':<12s} centre ({centre}) {unit}  expected {change.expected}  "
                    f"found {change.found}")
            if change.status == CHANGE_MOVED and change.displacement is not None:
                direction = "to" if moved_from_here(change) else "from"
                distance = float(np.linalg.norm(change.displacement))
                line += f"  moved {distance:.2f} {unit} {direction} #{change.partner_id}"
            lines.append(line)
        if not self.listed():
            lines.append("  no changes: every landmark is stable")
        counts = self.summary()
        lines.append("summary: " + ", ".join(f"{counts[s]} {s}" for s in CHANGE_STATUSES))
        return "\n".join(lines)


def walk_labels(walks: list[MapWalk], limit: int = MAX_LABELS_SHOWN) -> str:
    """The walks' labels for a line of text: the first ``limit``, then how many more (a map may list any number)."""
    shown = ", ".join(w.label for w in walks[:limit])
    return shown + (f" and {len(walks) - limit} more" if len(walks) > limit else "")


def moved_from_here(change: LandmarkChange) -> bool:
    """A moved landmark is the object's old place (the earlier walks found it there) or its new one."""
    return change.earlier_found > 0


def rounded(values) -> list[float]:
    return [round(float(v), 6) + 0.0 for v in np.asarray(values, dtype=np.float64).reshape(-1)]  # no -0.0


def change_dict(change: LandmarkChange) -> dict:
    """One landmark's change for JSON: ``displacement`` [dx, dy, dz] (map units, towards the partner's centre: on
    the old place, where the object went) and ``distance`` for moved, else null."""
    moved = change.displacement is not None
    return {"id": change.landmark_id, "status": change.status, "walks": list(change.walks),
            "center": rounded(change.center), "expected": int(change.expected), "found": int(change.found),
            "earlier_expected": int(change.earlier_expected), "earlier_found": int(change.earlier_found),
            "displacement": rounded(change.displacement) if moved else None,
            "distance": round(float(np.linalg.norm(change.displacement)), 6) if moved else None,
            "partner": change.partner_id,
            "place": ("old" if moved_from_here(change) else "new") if change.status == CHANGE_MOVED else None}


def walks_after(walks: list[MapWalk], since: str) -> tuple[list[MapWalk], list[MapWalk]]:
    """(earlier, later): ``since`` and the walks before it (walk_id order), and those after it (none on a map of
    one walk)."""
    labels = [w.label for w in walks]
    if since not in labels:
        raise UnknownWalkLabel(f"{since!r} is not a walk of this map; its walks are: {', '.join(labels)}")
    index = labels.index(since)
    if len(walks) == 1:
        return walks, []  # the map's one walk: nothing to compare, as without --since
    if index == len(walks) - 1:
        raise UnknownWalkLabel(f"{since!r} is the map's last walk: no walk was added after it; give one of: "
                               f"{', '.join(labels[:-1])}")
    return walks[:index + 1], walks[index + 1:]


def recorded_options(landmark_map: LandmarkMap, path: Path) -> ChangeOptions:
    """The change options the map was built with (its build options' "changes" section), defaults for the rest."""
    recorded = landmark_map.build_options.get("changes") or {}
    defaults = ChangeOptions()
    values = {}
    for name in (f.name for f in dataclasses.fields(ChangeOptions)):
        if name not in recorded:
            continue
        value, default = recorded[name], getattr(defaults, name)
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        fits = (isinstance(value, bool) if isinstance(default, bool) else
                number and not isinstance(value, float) if isinstance(default, int) else
                number if isinstance(default, float) or default is None else isinstance(value, type(default)))
        if not fits:
            raise MapFileError(f"{path}: the change option {name} it records is {value!r}, not a value of its type "
                               f"(like the default {default!r}); rebuild the map")
        values[name] = float(value) if isinstance(default, float) or default is None else value
    options = ChangeOptions(**values)
    try:
        options.validate()
    except ValueError as error:
        raise MapFileError(f"{path}: the change options it records cannot be used: {error}") from None
    return options


def changes_of_map(landmark_map: LandmarkMap, path: Path, since: str | None = None, *,
                   has_evidence: bool = True, version: str = "before 1.5") -> ChangesView:
    """The changes of an open map: the stored ones (``since`` None) or judged again for the walks after ``since``."""
    walks = sorted(landmark_map.walks_or_implicit(), key=lambda w: w.walk_id)
    unit = "m" if landmark_map.units == "metres" else "units"
    view = ChangesView(path=path, walks=walks, judged=walks[-1:], earlier=walks[:-1], since=since,
                       units=landmark_map.units,
                       looks={lm.landmark_id: f"{lm.kind} {lm.colour_name} {lm.size:.2f} {unit}"
                              for lm in landmark_map.objects})
    if since is not None:
        view.earlier, view.judged = walks_after(walks, since)  # a bad label is refused even on a one-walk map
    if not view.comparable:
        return view
    if not has_evidence:
        raise NoChangeEvidence(f"{path}: this map predates change evidence (map file {version}, evidence is stored "
                               "from 1.5 on), so it cannot say what changed between its walks; rebuild it with this "
                               "version of lmap (the same `lmap build` or `lmap extend` command into the same folder: "
                               "only the landmark step runs again), which stores each landmark's evidence per walk")
    frames_of = Counter(k.walk_id for k in landmark_map.keyframes)
    if since is None:
        view.changes = sorted(landmark_map.changes, key=lambda c: c.landmark_id)
        judged_ids = set(view.changes[0].judged_walk_ids) if view.changes else set()
        if judged_ids and judged_ids != {w.walk_id for w in view.judged}:  # the build judged another split
            view.judged = [w for w in walks if w.walk_id in judged_ids]
            view.earlier = [w for w in walks if w.walk_id not in judged_ids]
            if not view.earlier:  # every walk judged, none to judge against: no status says anything
                view.changes = []
        stored = {c.landmark_id for c in view.changes}
        missing = [lm for lm in landmark_map.objects if lm.landmark_id not in stored]
        if view.earlier and missing:  # a status missing is not "stable": judge the stored split again, all of it
            view.changes = judge_changes(landmark_map, landmark_map.evidence, {w.walk_id for w in view.judged},
                                         recorded_options(landmark_map, path))
    else:
        view.changes = judge_changes(landmark_map, landmark_map.evidence, {w.walk_id for w in view.judged},
                                     recorded_options(landmark_map, path))
        missing = []
    absent = [w for w in view.judged + view.earlier if not frames_of.get(w.walk_id)]
    view.notes = [f"walk {w.label} has no frames in the map (component {w.component}: not joined to the map), so it "
                  "looked at nothing here" for w in absent[:MAX_WALK_NOTES]]
    if view.earlier and missing:
        view.notes.insert(0, f"the map stores no status for {len(missing)} of its {len(landmark_map.objects)} "
                             "landmarks: every status judged again from its evidence")
    if len(absent) > MAX_WALK_NOTES:  # a map may list any number of walks: the output stays a screen
        view.notes.append(f"{len(absent) - MAX_WALK_NOTES} more walks have no frames in the map either")
    return view


def read_changes(path: str | Path, since: str | None = None) -> ChangesView:
    """The changes of a map file or build folder (checked first, like every reader of a map)."""
    map_path = map_file_of(path)
    with open_map(map_path) as reader:
        landmark_map = reader.read()
        has_evidence, version = EVIDENCE_TABLE in reader.tables, reader.meta.get("schema_version", "?")
    return changes_of_map(landmark_map, map_path, since, has_evidence=has_evidence, version=version)


# ------------------------------------------------------------------------------- the place in a walk's frames

CROP_HEIGHT_PX = 96  # a place crop is shown this tall in the report (downscaled: the page stays small)
CROP_PADDING = 0.35  # the crop reaches this share of the landmark's projected size beyond it on every side
MAX_FRAME_BYTES = 100_000_000  # a frame file larger than this is not decoded for a crop (the page goes without)
MAX_VIEW_ANGLE_DEG = 60.0  # a frame looks at the place "like its views" within this angle of their mean direction


def box_corners(landmark) -> np.ndarray:
    """(8, 3) corners of a landmark's oriented box, map frame."""
    signs = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
    return landmark.center + (signs * landmark.extent) @ np.asarray(landmark.axes).T


def project(world_from_cam: np.ndarray, K: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (N, 2), depth (N,)) of map points in a pinhole camera (OpenCV pixels; distortion ignored: the crop
    is padded well beyond it)."""
    cam = (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (cam[:, :2] / depth[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return pixels, depth


def best_frame(landmark_map: LandmarkMap, landmark, walk_ids: set[int]):
    """The keyframe of ``walk_ids`` that looks at the landmark's place most like the landmark's own views did (the
    centre in front and inside the frame, at a distance like theirs, from a direction like theirs), or None."""
    keyframes = {k.keyframe_id: k for k in landmark_map.keyframes}
    cameras = {c.camera_id: c for c in landmark_map.cameras}
    views = [v for v in landmark_map.views if v.landmark_id == landmark.landmark_id and v.keyframe_id in keyframes]
    if views:
        distance = float(np.median([v.distance for v in views]))
        directions = np.array([landmark.center - keyframes[v.keyframe_id].world_from_cam[:3, 3] for v in views])
        direction = (directions / np.linalg.norm(directions, axis=1, keepdims=True).clip(1e-12)).mean(0)
    else:
        distance, direction = None, np.zeros(3)
    best, best_cost = None, math.inf
    for keyframe in landmark_map.keyframes:
        camera = cameras.get(keyframe.camera_id)
        if keyframe.walk_id not in walk_ids or camera is None:
            continue
        pixel, depth = project(keyframe.world_from_cam, camera.opencv_K(), landmark.center)
        x, y = pixel[0]
        if not (depth[0] > 0 and 0.05 * camera.width <= x < 0.95 * camera.width
                and 0.05 * camera.height <= y < 0.95 * camera.height):
            continue
        cost = abs(x / camera.width - 0.5) + abs(y / camera.height - 0.5)  # nearer the middle: the whole place shown
        if distance is not None and distance > 0:
            cost += abs(math.log(max(float(depth[0]), 1e-9) / distance))
        norm = float(np.linalg.norm(direction))
        if norm > 1e-9:
            seen = landmark.center - keyframe.world_from_cam[:3, 3]
            cosine = float(seen @ direction) / (np.linalg.norm(seen) * norm + 1e-12)
            angle = math.degrees(math.acos(max(-1.0, min(1.0, cosine))))
            if angle > MAX_VIEW_ANGLE_DEG:
                continue
            cost += math.radians(angle)
        if cost < best_cost:
            best, best_cost = keyframe, cost
    return best


def walk_image_dirs(folder: Path, manifest: dict) -> dict[str, list[Path]]:
    """walk label -> the folders its frames may be in (a frame name is relative to its walk's folder): an image
    folder's own path, a list file's folder, the build's decoded frames of a video or a bag (walks/LABEL/frames)."""
    dirs: dict[str, list[Path]] = {}
    walks = manifest.get("walks") if isinstance(manifest.get("walks"), list) else []
    for walk in walks:
        if not isinstance(walk, dict) or not isinstance(walk.get("label"), str):
            continue
        candidates = []
        walk_folder = walk.get("folder")
        if isinstance(walk_folder, str) and ".." not in Path(walk_folder).parts and not Path(walk_folder).is_absolute():
            candidates.append(folder / walk_folder / "frames")
        candidates += source_dirs(walk.get("source"), walk.get("kind"))
        dirs[walk["label"]] = candidates
    one = (manifest.get("input") or {}).get("source") if isinstance(manifest.get("input"), dict) else None
    kind = manifest["input"].get("kind") if isinstance(manifest.get("input"), dict) else None
    outputs = manifest.get("outputs") if isinstance(manifest.get("outputs"), dict) else {}
    frames = outputs.get("frames")
    extra = [folder / frames.strip("/")] if isinstance(frames, str) and ".." not in Path(frames).parts \
        and not Path(frames).is_absolute() else []
    extra += source_dirs(one, kind)
    dirs.setdefault("", extra)  # a one-walk map's bare frame names
    return dirs


def source_dirs(source, kind) -> list[Path]:
    """Where a recording's own frames are: an image folder itself, a list file's folder (its names are relative
    to it); no kind (an older manifest): either. None for a video or a bag (their frames were decoded into the
    build's folder: the folder holding the file is none of the build's inputs) nor a site (``input.source`` joins
    its walks' sources; each walk has its own entry)."""
    if not isinstance(source, str) or not source:
        return []
    if kind == "images":
        return [Path(source)]
    if kind == "list":
        return [Path(source).parent]
    return [Path(source), Path(source).parent] if kind is None else []


def frame_file(dirs: dict[str, list[Path]], keyframe_name: str, label: str) -> Path | None:
    """The file of a map keyframe (``LABEL/IMAGE`` in a map of several walks, a bare name in one of one walk), or
    None when the recording is not where the build read it. A name that climbs out of its folder is never read."""
    prefix = f"{label}/"
    relative = keyframe_name[len(prefix):] if keyframe_name.startswith(prefix) else keyframe_name
    parts = Path(relative).parts
    if not parts or Path(relative).is_absolute() or ".." in parts:
        return None
    for base in dirs.get(label, []) + dirs.get("", []):
        path = base / relative
        if path.is_file():
            return path
    return None


MAX_HEADER_SEGMENTS = 10_000  # JPEG segments walked to its frame header at most (EXIF, ICC, thumbnails come first)


def header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from an image file's header, read before decoding (a small file can declare a huge image):
    PNG, JPEG (its segments walked to the frame header, however far into the file), BMP, TIFF (the first image
    directory), PGM/PPM -- the formats a traversal reads; None for anything else or a header that does not say."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(65536)
            if head.startswith(b"\x89PNG"):
                return png_size(head[:33])
            if head.startswith(b"\xff\xd8"):
                return _jpeg_size(handle)
            if head.startswith(b"BM") and len(head) >= 26:
                width, height = (struct.unpack("<HH", head[18:22]) if struct.unpack("<I", head[14:18])[0] == 12
                                 else struct.unpack("<ii", head[18:26]))
                return width, abs(height)
            if head[:4] in (b"II*\x00", b"MM\x00*"):
                return _tiff_size(handle, head)
            if head[:1] == b"P" and head[1:2] in (b"1", b"2", b"3", b"4", b"5", b"6"):
                fields = re.sub(rb"#[^\n]*", b" ", head[2:4096]).split()
                return int(fields[0]), int(fields[1])
    except (OSError, struct.error, ValueError, IndexError):
        return None
    return None


def _jpeg_size(handle) -> tuple[int, int] | None:
    handle.seek(2)
    for _ in range(MAX_HEADER_SEGMENTS):
        segment = handle.read(4)
        if len(segment) < 4 or segment[0] != 0xFF:
            return None
        marker = segment[1]
        if marker == 0xFF:  # a fill byte
            handle.seek(-3, 1)
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length
            handle.seek(-2, 1)
            continue
        length = int.from_bytes(segment[2:4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame: its size
            body = handle.read(5)
            return (int.from_bytes(body[3:5], "big"), int.from_bytes(body[1:3], "big")) if len(body) == 5 else None
        if marker == 0xDA or length < 2:  # image data before any frame header, or a damaged length
            return None
        handle.seek(length - 2, 1)
    return None


def _tiff_size(handle, head: bytes) -> tuple[int, int] | None:
    order = "<" if head[:2] == b"II" else ">"
    handle.seek(struct.unpack(order + "I", head[4:8])[0])
    count = struct.unpack(order + "H", handle.read(2))[0]
    entries = handle.read(12 * count)
    values = {}
    for i in range(count):
        tag, kind = struct.unpack(order + "HH", entries[12 * i:12 * i + 4])
        if tag in (256, 257):
            value = entries[12 * i + 8:12 * i + 12]
            values[tag] = struct.unpack(order + ("H" if kind == 3 else "I"), value[:2] if kind == 3 else value)[0]
    return (values[256], values[257]) if 256 in values and 257 in values else None


def read_frame(path: Path, camera) -> np.ndarray | None:
    """A walk's frame as BGR, only when its header says the camera's size (nothing is decoded whose header does not
    say its size: its pixels would be unbounded); None when it is not that frame or not readable."""
    import cv2

    try:
        if not path.is_file() or path.stat().st_size > MAX_FRAME_BYTES:
            return None
    except OSError:
        return None
    if header_size(path) != (camera.width, camera.height):
        return None  # replaced since the build (or never the frame the map was made from), or not an image
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.shape[:2] != (camera.height, camera.width):
        return None
    return image


def place_crop(image: np.ndarray, landmark, keyframe, camera) -> bytes | None:
    """JPEG of the part of a frame (BGR, the camera's size) where the landmark's box projects (padded, its outline
    drawn, downscaled to ``CROP_HEIGHT_PX``), or None when the box is not in front of the camera or in the frame."""
    import cv2

    height, width = image.shape[:2]
    pixels, depth = project(keyframe.world_from_cam, camera.opencv_K(), box_corners(landmark))
    if not np.all(depth > 0) or not np.all(np.isfinite(pixels)):
        return None
    low, high = pixels.min(0), pixels.max(0)
    pad = np.maximum(CROP_PADDING * (high - low), 12.0)
    x0, y0 = np.floor(np.maximum(low - pad, 0)).astype(int)
    x1, y1 = np.ceil(np.minimum(high + pad, [width, height])).astype(int)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    crop = image[y0:y1, x0:x1].copy()
    hull = cv2.convexHull((pixels - [x0, y0]).astype(np.float32)).astype(np.int32)
    cv2.polylines(crop, [hull], True, (0, 215, 255), max(1, round(crop.shape[0] / CROP_HEIGHT_PX)), cv2.LINE_AA)
    scale = min(CROP_HEIGHT_PX / crop.shape[0], 4 * CROP_HEIGHT_PX / crop.shape[1])  # a wide place: 4:1 at most
    crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    ok, jpeg = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return jpeg.tobytes() if ok else None
