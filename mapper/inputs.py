"""Checks on the files a user names, before anything opens or decodes them.

* :func:`require_regular_file` refuses a FIFO, a device or a folder without opening it (opening a FIFO blocks
  until a writer appears; reading a device never ends).
* :func:`read_text_input` reads a text input (pose file, list file, calibration, results) and says which file
  and which line is not text, instead of a ``UnicodeDecodeError``.
* :func:`natural_key` orders frame names as people number them: ``2.png`` before ``10.png``.
* :func:`read_image_header` reads an image's size from its header (JPEG SOF, PNG IHDR, BMP, TIFF, PGM/PPM)
  without decoding it, refuses one above a pixel limit, and detects a file cut short (no JPEG EOI marker, no
  PNG IEND chunk, fewer bytes than a BMP/PGM/PPM header promises), which OpenCV would decode with grey rows.
"""

from __future__ import annotations

import os
import re
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

from mapper.errors import InputError

# Images above this many pixels (width x height, read from the header) are refused before decoding: a
# 100-kB PNG can declare 30000 x 30000 pixels and take gigabytes to decode. 50 MP is above any robot or
# phone camera frame in use (a 48 MP phone sensor is 8000 x 6000).
MAX_IMAGE_PIXELS = 50_000_000


# Text inputs (pose files, lists, calibrations, results) larger than this are refused before being read: a video
# or a map named by mistake as --gt would otherwise be read whole into memory. A pose line is ~200 bytes, so this
# holds over two million frames.
MAX_TEXT_BYTES = 512 * 1024 * 1024


class ImageFileError(InputError):
    """An image file that cannot be used: not a regular file, not an image, truncated, or too large."""

    def __init__(self, message: str, detail: str | None = None) -> None:
        super().__init__(message)
        self.detail = detail or message  # what is wrong, without the file name


class ImageTooLargeError(ImageFileError):
    """An image whose header declares more pixels than the limit."""


def file_kind(mode: int) -> str:
    """What a non-regular file is, in words."""
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def require_regular_file(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a Path when it is a regular file (symlinks followed); otherwise an InputError that names it.

    Uses ``stat`` only, so a FIFO is refused without being opened.
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(f"{what} {path} does not exist") from None
    except OSError as error:
        raise InputError(f"{what} {path}: cannot access it ({error.strerror})") from None
    if not stat.S_ISREG(mode):
        raise InputError(f"{what} {path} is {file_kind(mode)}, not a regular file: give a file")
    return path


def read_text_input(path: str | os.PathLike, what: str) -> str:
    """The text of a user's input file (UTF-8, a BOM allowed), or an InputError that names the file and the
    line that is not text."""
    path = require_regular_file(path, what)
    size = path.stat().st_size
    if size > MAX_TEXT_BYTES:
        raise InputError(f"{what} {path} is {size / 1e6:.0f} MB, too large for a text input (limit "
                         f"{MAX_TEXT_BYTES / 1e6:.0f} MB); is this the right file?")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"{what} {path}: cannot read it ({error.strerror})") from None
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    nul = data.find(b"\x00")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise InputError(f"{what} {path}:{line}: not UTF-8 text (byte 0x{data[error.start]:02x}); "
                         "is this the right file?") from None
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise InputError(f"{what} {path}:{line}: holds a NUL byte, so it is binary, not text; is this the right file?")
    return text


_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key for frame names: runs of digits compare as numbers (``frame_2.png`` before ``frame_10.png``),
    the rest as text; names that compare equal this way (``1.png``, ``01.png``) fall back to plain text order."""
    parts = _DIGITS.split(name)  # text, digits, text, ...: the same kinds at the same positions in every key
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)), name


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header says."""

    format: str  # "jpeg", "png", "bmp", "tiff", "pnm"
    width: int
    height: int


_HEAD_BYTES = 1 << 16  # read this much of the file for the header (a JPEG's SOF may follow large EXIF blocks)
_TAIL_BYTES = 1 << 16  # look for the end marker within this much of the file's end (tolerates trailing padding)
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def read_image_header(path: str | os.PathLike, max_pixels: int | None = MAX_IMAGE_PIXELS) -> ImageHeader:
    """The image's format and size from its header, without decoding it.

    Raises :class:`ImageFileError` (naming the file) when it is not a regular file, is not a JPEG, PNG, BMP,
    TIFF or PGM/PPM, is cut short, or has more than ``max_pixels`` pixels (None: no limit).
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except OSError as error:
        raise ImageFileError(f"image {path}: {error.strerror}", error.strerror) from None
    if not stat.S_ISREG(mode):
        detail = f"it is {file_kind(mode)}, not a regular file"
        raise ImageFileError(f"image {path}: {detail}", detail)
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            header = _parse_header(handle, size)
    except _Bad as error:
        raise ImageFileError(f"image {path}: {error}", str(error)) from None
    except OSError as error:
        raise ImageFileError(f"image {path}: cannot read it ({error.strerror})", error.strerror) from None
    if header.width <= 0 or header.height <= 0:
        detail = f"its header says {header.width}x{header.height} pixels"
        raise ImageFileError(f"image {path}: {detail}", detail)
    if max_pixels is not None and header.width * header.height > max_pixels:
        detail = (f"{header.width}x{header.height} = {header.width * header.height / 1e6:.1f} megapixels, over the "
                  f"limit of {max_pixels / 1e6:g} megapixels; resize it or raise the limit")
        raise ImageTooLargeError(f"image {path} is {detail}", detail)
    return header


class _Bad(Exception):
    """A header problem; read_image_header adds the file name."""


def _parse_header(handle, size: int) -> ImageHeader:
    head = handle.read(_HEAD_BYTES)
    if not head:
        raise _Bad("the file is empty")
    if head.startswith(b"\xff\xd8"):
        return _jpeg(handle, size)
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise _Bad("a PNG without its IHDR header (cut short or damaged)")
        width, height = struct.unpack(">II", head[16:24])
        _require_tail(handle, size, b"IEND", "PNG", "IEND chunk")
        return ImageHeader(format="png", width=width, height=height)
    if head.startswith(b"BM") and len(head) >= 26:
        declared, = struct.unpack("<I", head[2:6])
        dib, = struct.unpack("<I", head[14:18])
        if dib == 12:
            width, height = struct.unpack("<HH", head[18:22])
        else:
            width, height = struct.unpack("<ii", head[18:26])
        if declared > size:
            raise _Bad(f"a BMP of {size} bytes whose header says {declared}: the file is cut short")
        return ImageHeader(format="bmp", width=width, height=abs(height))
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff(handle, head)
    if len(head) >= 2 and head[:1] == b"P" and head[1:2] in b"123456":
        return _pnm(head, size)
    raise _Bad("not an image lmap can read (JPEG, PNG, BMP, TIFF, PGM/PPM): the file does not start like one")


def _require_tail(handle, size: int, marker: bytes, kind: str, what: str, start: int = 0) -> None:
    begin = max(start, size - _TAIL_BYTES)
    handle.seek(begin)
    if handle.read().rfind(marker) < 0:
        raise _Bad(f"a {kind} cut short: its {what} is missing (an interrupted copy or download?)")


def _jpeg(handle, size: int) -> ImageHeader:
    """Walk the JPEG segments to the frame header (SOF) and the scan (SOS); then the EOI must end the file."""
    handle.seek(2)
    dims = None
    while True:
        byte = handle.read(1)
        if not byte:
            raise _Bad("a JPEG that ends before its image data: the file is cut short")
        if byte != b"\xff":
            raise _Bad("a JPEG with damaged segment headers")
        marker = handle.read(1)
        while marker == b"\xff":  # fill bytes
            marker = handle.read(1)
        if not marker:
            raise _Bad("a JPEG that ends before its image data: the file is cut short")
        code = marker[0]
        if code == 0x01 or 0xD0 <= code <= 0xD8:  # markers without a length
            continue
        if code == 0xD9:
            raise _Bad("a JPEG that ends (EOI) before any image data")
        length_bytes = handle.read(2)
        if len(length_bytes) < 2:
            raise _Bad("a JPEG that ends inside a segment header: the file is cut short")
        length, = struct.unpack(">H", length_bytes)
        if length < 2:
            raise _Bad("a JPEG with a damaged segment length")
        start = handle.tell()
        if code in _JPEG_SOF:
            body = handle.read(5)
            if len(body) < 5:
                raise _Bad("a JPEG that ends inside its frame header: the file is cut short")
            height, width = struct.unpack(">HH", body[1:5])
            dims = (width, height)
        elif code == 0xDA:  # start of scan: the entropy-coded data follows
            if dims is None:
                raise _Bad("a JPEG whose image data comes before its frame header")
            _require_tail(handle, size, b"\xff\xd9", "JPEG", "end-of-image marker (EOI)", start)
            return ImageHeader(format="jpeg", width=dims[0], height=dims[1])
        if start + length - 2 > size:
            raise _Bad("a JPEG that ends inside a segment: the file is cut short")
        handle.seek(start + length - 2)


def _tiff(handle, head: bytes) -> ImageHeader:
    """The first image file directory's ImageWidth (256) and ImageLength (257) tags."""
    order = "<" if head[:2] == b"II" else ">"
    values = {}
    try:
        offset, = struct.unpack(order + "I", head[4:8])
        handle.seek(offset)
        count, = struct.unpack(order + "H", handle.read(2))
        entries = handle.read(12 * count)
        for i in range(count):
            tag, kind = struct.unpack(order + "HH", entries[12 * i:12 * i + 4])
            if tag in (256, 257):
                value = entries[12 * i + 8:12 * i + 12]
                values[tag] = struct.unpack(order + "H", value[:2])[0] if kind == 3 else struct.unpack(order + "I", value)[0]
    except struct.error:
        raise _Bad("a TIFF whose first image directory is missing: the file is cut short or damaged") from None
    if 256 not in values or 257 not in values:
        raise _Bad("a TIFF without its ImageWidth/ImageLength tags")
    return ImageHeader(format="tiff", width=values[256], height=values[257])


def _pnm(head: bytes, size: int) -> ImageHeader:
    """PBM/PGM/PPM: magic, width, height[, maxval] as ASCII tokens (``#`` comments), then the raster."""
    tokens: list[int] = []
    position = 2
    needed = 2 if head[1:2] in b"14" else 3
    while len(tokens) < needed:
        match = re.compile(rb"(?:\s|#[^\n]*\n?)*(\d+)").match(head, position)
        if not match:
            raise _Bad("a PGM/PPM with a damaged header")
        tokens.append(int(match.group(1)))
        position = match.end()
    width, height = tokens[0], tokens[1]
    kind = head[1:2]
    if kind in b"56":  # binary raster: its byte count is known
        channels = 3 if kind == b"6" else 1
        sample = 2 if tokens[2] > 255 else 1
        if size < position + 1 + width * height * channels * sample:
            raise _Bad(f"a {'PPM' if channels == 3 else 'PGM'} with fewer bytes than its {width}x{height} "
                       "pixels: the file is cut short")
    return ImageHeader(format="pnm", width=width, height=height)
