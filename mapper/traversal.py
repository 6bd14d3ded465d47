"""Traversal input: the frames of one recorded walk, in recording order.

A traversal is an image folder (frames in natural name order: ``2.png`` before ``10.png``), a video file
(decoded with OpenCV), a TUM-style list file (``timestamp path`` per line, ``#`` comments), or a ROS bag
(:mod:`mapper.bags`: ROS 1 ``.bag``, a ROS 2 bag folder or its ``.db3``/``.mcap`` file). Selection options are
applied in this order: ``time`` (bags only), ``frames`` (a range of recording positions), then ``every``, then
``max_frames``.

Every frame's header is read before any frame is decoded (:func:`mapper.inputs.read_image_header`): in a
folder, a file that is not a regular file (a FIFO, a folder named like an image), not an image, cut short or
above the pixel limit is skipped with a warning; a frame a list file names is refused with its line.

pycolmap reads frames from files, so a video is decoded once into ``frames_dir`` (PNG, lossless), and a
bag's selected images are written there one message at a time; image folders and lists are used in place.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from mapper.errors import InputError
from export.posefile import pose_name_ok
from mapper.inputs import (MAX_IMAGE_PIXELS, ImageFileError, natural_key, read_image_header,
                           read_text_input, require_regular_file)

if TYPE_CHECKING:
    from mapper.bags import BagSource, TimeRange
    from mapper.camera import CameraInfo

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
LIST_EXTENSIONS = (".txt", ".csv")


@dataclass(frozen=True)
class FrameRange:
    """Half-open range ``[start, end)`` of 0-based positions in recording order (Python slice rules)."""

    start: int | None = None
    end: int | None = None

    @classmethod
    def parse(cls, text: str) -> "FrameRange":
        """Parse ``START:END`` (either side may be empty), e.g. ``0:100``, ``50:``, ``:200``."""
        if ":" not in text:
            raise InputError(f"--frames {text!r}: expected START:END, e.g. 0:100 or 50: (0-based, END excluded)")
        start_text, end_text = text.split(":", 1)
        try:
            start = int(start_text) if start_text.strip() else None
            end = int(end_text) if end_text.strip() else None
        except ValueError:
            raise InputError(f"--frames {text!r}: START and END must be integers, e.g. 0:100") from None
        if (start is not None and start < 0) or (end is not None and end < 0):
            raise InputError(f"--frames {text!r}: positions count from 0 and cannot be negative")
        if start is not None and end is not None and end <= start:
            raise InputError(f"--frames {text!r}: END must be greater than START")
        return cls(start, end)

    def __str__(self) -> str:
        return f"{'' if self.start is None else self.start}:{'' if self.end is None else self.end}"


@dataclass(kw_only=True)
class TraversalOptions:
    """How to read a traversal."""

    frames: FrameRange = field(default_factory=FrameRange)  # positions to keep; default: all
    every: int = 1  # keep every N-th frame of the selected range (1 = all)
    max_frames: int | None = None  # stop after this many frames (None = no limit)
    max_pixels: int | None = MAX_IMAGE_PIXELS  # frames above width x height (read from the header) are refused; None = no limit
    topic: str | None = None  # a bag's image topic (None: the bag's only one)
    time: "TimeRange | None" = None  # a bag's seconds from its start to keep (None: all)


@dataclass(frozen=True)
class Frame:
    """One frame of the walk."""

    index: int  # position in the selected traversal, 0-based, recording order
    name: str  # file name relative to ``Traversal.image_dir`` (what pycolmap and the outputs call it)
    source_index: int  # position in the full recording before selection (video frame number, list line)
    timestamp: float | None  # seconds, when the source says (video: frame / fps; TUM list); else None


@dataclass
class Traversal:
    """The selected frames of one recording, all of one size, readable by name."""

    source: Path
    kind: str  # "images" | "video" | "list" | "bag"
    image_dir: Path  # folder that holds every frame's file under ``Frame.name``
    frames: list[Frame]
    width: int
    height: int
    bag: "BagSource | None" = None  # a bag's topic, stamps and CameraInfo (None: not a bag)

    @property
    def carried_camera(self) -> "CameraInfo | None":
        """The calibration the recording itself carries (a bag's CameraInfo), if any."""
        return self.bag.camera_info if self.bag else None

    def path(self, frame: Frame) -> Path:
        return self.image_dir / frame.name

    def read(self, frame: Frame, grayscale: bool = False) -> np.ndarray:
        """The frame's pixels (BGR uint8, or one channel when ``grayscale``)."""
        flag = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
        image = cv2.imread(str(self.path(frame)), flag)
        if image is None:
            raise InputError(f"cannot read frame {frame.name} from {self.image_dir}: the file is missing or not an image")
        return image

    def names(self) -> list[str]:
        return [frame.name for frame in self.frames]

    def fingerprint(self) -> str:
        """SHA-256 over the frame names, sizes and file contents, to tell inputs apart in manifests. Each name and
        each file's bytes go in behind their length, so that no two different walks give the same stream
        ("a.png" + b"b..." against "a.pngb" + b"...")."""
        digest = hashlib.sha256()
        for frame in self.frames:
            name = frame.name.encode()
            data = self.path(frame).read_bytes()
            digest.update(len(name).to_bytes(8, "little") + name)
            digest.update(len(data).to_bytes(8, "little"))
            digest.update(data)
        return digest.hexdigest()


def longest_missing_run(names: list[str], missing: set[str]) -> int:
    """Most consecutive entries of ``names`` (recording order) that are in ``missing``."""
    best = run = 0
    for name in names:
        run = run + 1 if name in missing else 0
        best = max(best, run)
    return best


def open_traversal(source: str | os.PathLike, options: TraversalOptions | None = None,
                   frames_dir: str | os.PathLike | None = None) -> Traversal:
    """Open an image folder, a video or a TUM-style list, apply the selection, check every frame.

    ``frames_dir`` is where a video's or a bag's frames are written; it is required for those.
    """
    from mapper.bags import is_bag, open_bag

    options = options or TraversalOptions()
    if options.every < 1:
        raise InputError(f"--every {options.every}: must be 1 or more")
    if options.max_frames is not None and options.max_frames < 1:
        raise InputError(f"--max-frames {options.max_frames}: must be 1 or more")
    source = Path(source)
    if not source.exists():
        raise InputError(f"traversal {source} does not exist: give an image folder, a video file, a list file or "
                         "a ROS bag")
    if is_bag(source):  # before the folder test: a ROS 2 bag is a folder, never an image folder
        if source.is_file():
            require_regular_file(source, "bag")
        return _checked(open_bag(source, options, None if frames_dir is None else Path(frames_dir)),
                        options.max_pixels)
    if options.topic is not None or (options.time is not None and not options.time.everything):
        raise InputError(f"--topic and --time select from a ROS bag; {source} is not one (.bag, .db3, .mcap or a "
                         "folder with metadata.yaml)")
    if source.is_dir():
        return _open_image_folder(source, options)
    try:
        require_regular_file(source, "traversal")  # a FIFO or a device would block or never end
    except InputError as error:
        raise InputError(f"{error} (an image folder, a video file or a list file)") from None
    suffix = source.suffix.lower()
    if suffix in LIST_EXTENSIONS:
        return _open_list(source, options)
    if suffix in VIDEO_EXTENSIONS or _looks_like_video(source):
        if frames_dir is None:
            raise InputError("reading a video needs a folder for its frames (frames_dir)")
        return _open_video(source, options, Path(frames_dir))
    raise InputError(
        f"traversal {source}: not a folder, a video ({', '.join(VIDEO_EXTENSIONS)}) or a list file "
        f"({', '.join(LIST_EXTENSIONS)})")


def _select(positions: list[int], options: TraversalOptions) -> list[int]:
    """Apply frames, every, max_frames to recording positions, in that order."""
    chosen = positions[options.frames.start:options.frames.end][::options.every]
    if options.max_frames is not None:
        chosen = chosen[:options.max_frames]
    return chosen


def list_image_folder(folder: Path, max_pixels: int | None = MAX_IMAGE_PIXELS) -> tuple[list[str], list[str]]:
    """The usable image files of a folder in natural name order (``2.png`` before ``10.png``), and why each
    other file with an image extension was skipped.

    The one listing that ``build``, ``detect`` and ``localize`` use. A file with an image extension that is not a
    regular file, whose name is not valid Unicode or cannot be written in a ``NAME + 16 numbers`` line, or whose
    header is bad (not an image, cut short, above ``max_pixels``) is skipped with a warning; nothing is decoded.
    """
    from mapper.console import warn

    try:
        entries = sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
    except OSError as error:
        raise InputError(f"image folder {folder}: cannot list it ({error.strerror})") from None
    names: list[str] = []
    skipped: list[str] = []
    for entry in entries:
        if entry.suffix.lower() not in IMAGE_EXTENSIONS:
            continue
        try:
            entry.name.encode("utf-8")
        except UnicodeEncodeError:
            skipped.append(f"{entry.name.encode('utf-8', 'replace').decode()}: its name is not valid UTF-8")
            continue
        if not pose_name_ok(entry.name):  # keyframes.txt could not hold it: the build would fail at its end
            skipped.append(f"{entry.name!r}: a name that starts or ends with a space, starts with '#' or holds a "
                           "line break cannot be written in NAME + 16 numbers files")
            continue
        try:
            read_image_header(entry, max_pixels)
        except ImageFileError as error:
            skipped.append(str(error))
            continue
        names.append(entry.name)
    for reason in skipped[:5]:
        warn(f"skipped {reason}")
    if len(skipped) > 5:
        warn(f"skipped {len(skipped) - 5} more files of {folder} that are not usable images")
    return names, skipped


def _open_image_folder(folder: Path, options: TraversalOptions) -> Traversal:
    names, skipped = list_image_folder(folder, options.max_pixels)
    if not names and skipped:
        raise InputError(f"image folder {folder} holds no usable images: {len(skipped)} skipped, the first "
                         f"because {skipped[0]}")
    if not names:
        raise InputError(f"image folder {folder} holds no images ({', '.join(IMAGE_EXTENSIONS)})")
    kept = _select(list(range(len(names))), options)
    if not kept:
        raise InputError(f"the selection (--frames {options.frames}, --every {options.every}) keeps none of "
                         f"the {len(names)} frames in {folder}")
    frames = [Frame(index=i, name=names[p], source_index=p, timestamp=None) for i, p in enumerate(kept)]
    return _checked(Traversal(source=folder, kind="images", image_dir=folder, frames=frames, width=0, height=0),
                    options.max_pixels)


def _open_list(list_file: Path, options: TraversalOptions) -> Traversal:
    """TUM RGB-D style: ``timestamp relative/path.png`` per line; paths relative to the list's folder.

    The path is the rest of the line after the timestamp (it may hold spaces); when that names no file but its
    first field does (TUM's ``associate.py`` output: ``ts rgb/x.png ts depth/x.png``), the first field.
    """
    entries: list[tuple[float, str]] = []
    for line_no, line in enumerate(read_text_input(list_file, "list file").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = re.split(r"[\s,]+", line, maxsplit=1)
        if len(parts) < 2:
            raise InputError(f"{list_file}:{line_no}: expected 'TIMESTAMP PATH', got {line!r}")
        try:
            timestamp = float(parts[0])
        except ValueError:
            raise InputError(f"{list_file}:{line_no}: timestamp {parts[0]!r} is not a number") from None
        if not math.isfinite(timestamp):
            raise InputError(f"{list_file}:{line_no}: timestamp {parts[0]!r} is not a finite number")
        path = parts[1].strip()
        if not (list_file.parent / path).exists():
            first = re.split(r"[\s,]+", path, maxsplit=1)[0]
            path = first if (list_file.parent / first).exists() else path
        try:
            read_image_header(list_file.parent / path, options.max_pixels)
        except ImageFileError as error:
            raise InputError(f"{list_file}:{line_no}: {error}") from None
        entries.append((timestamp, path))
    if not entries:
        raise InputError(f"list file {list_file} names no frames")
    names = [path for _, path in entries]
    if len(set(names)) != len(names):
        raise InputError(f"list file {list_file} names a frame twice")
    kept = _select(list(range(len(entries))), options)
    if not kept:
        raise InputError(f"the selection keeps none of the {len(entries)} frames in {list_file}")
    frames = [Frame(index=i, name=entries[p][1], source_index=p, timestamp=entries[p][0]) for i, p in enumerate(kept)]
    return _checked(Traversal(source=list_file, kind="list", image_dir=list_file.parent, frames=frames,
                              width=0, height=0), options.max_pixels)


def _looks_like_video(path: Path) -> bool:
    capture = cv2.VideoCapture(str(path))
    try:
        return capture.isOpened() and capture.get(cv2.CAP_PROP_FRAME_COUNT) > 1
    finally:
        capture.release()


def _open_video(video: Path, options: TraversalOptions, frames_dir: Path) -> Traversal:
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise InputError(f"cannot open video {video} with OpenCV: is it a video file in a format FFmpeg reads?")
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    pixels = capture.get(cv2.CAP_PROP_FRAME_WIDTH) * capture.get(cv2.CAP_PROP_FRAME_HEIGHT)
    if options.max_pixels is not None and pixels > options.max_pixels:
        capture.release()
        raise InputError(f"video {video}: its frames are {pixels / 1e6:.1f} megapixels, over the limit of "
                         f"{options.max_pixels / 1e6:g} megapixels")
    frames_dir.mkdir(parents=True, exist_ok=True)
    start = options.frames.start or 0
    end = options.frames.end
    frames: list[Frame] = []
    position = 0
    try:
        while end is None or position < end:
            ok, image = capture.read()
            if not ok:
                break
            keep = position >= start and (position - start) % options.every == 0
            if keep:
                name = f"{position:06d}.png"
                cv2.imwrite(str(frames_dir / name), image)
                timestamp = position / fps if fps > 0 else None
                frames.append(Frame(index=len(frames), name=name, source_index=position, timestamp=timestamp))
                if options.max_frames is not None and len(frames) >= options.max_frames:
                    break
            position += 1
    finally:
        capture.release()
    if not frames:
        raise InputError(f"video {video}: no frames decoded for the selection (read {position} frames)")
    return _checked(Traversal(source=video, kind="video", image_dir=frames_dir, frames=frames, width=0, height=0),
                    options.max_pixels)


def _checked(traversal: Traversal, max_pixels: int | None = MAX_IMAGE_PIXELS) -> Traversal:
    """Every frame's header (size, truncation, pixel limit) before its first decode; all frames must exist,
    decode and share one size."""
    size: tuple[int, int] | None = None
    for frame in traversal.frames:
        path = traversal.path(frame)
        try:
            header = read_image_header(path, max_pixels)
        except ImageFileError as error:
            raise InputError(f"frame {frame.name}: {error}") from None
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"frame {frame.name}: cannot read {path} as an image (missing, empty or corrupt)")
        frame_size = (image.shape[1], image.shape[0])
        if frame_size != (header.width, header.height):
            raise InputError(f"frame {frame.name}: {path} decodes as {frame_size[0]}x{frame_size[1]} but its header "
                             f"says {header.width}x{header.height}: the file is damaged")
        if size is None:
            size = frame_size
        elif frame_size != size:
            raise InputError(f"frame {frame.name} is {frame_size[0]}x{frame_size[1]} but the first frame is "
                             f"{size[0]}x{size[1]}: one traversal must come from one camera at one size")
    assert size is not None  # frames is never empty here
    traversal.width, traversal.height = size
    return traversal
