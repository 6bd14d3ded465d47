"""Traversal input: folders, videos, lists, selection, recording order, clear errors."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from mapper.errors import InputError
from mapper.inputs import natural_key
from mapper.traversal import FrameRange, TraversalOptions, longest_missing_run, open_traversal


def write_frames(folder, count, size=(64, 48), names=None):
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"{i:04d}.png" for i in range(count)]
    for i, name in enumerate(names):
        image = np.full((size[1], size[0], 3), 10 * i % 255, np.uint8)
        cv2.imwrite(str(folder / name), image)
    return names


def test_folder_sorted_by_name(tmp_path):
    write_frames(tmp_path / "f", 0, names=["0010.png", "0002.png", "0001.jpg"])
    (tmp_path / "f" / "notes.txt").write_text("not an image")
    traversal = open_traversal(tmp_path / "f")
    assert traversal.names() == ["0001.jpg", "0002.png", "0010.png"]
    assert (traversal.width, traversal.height) == (64, 48)
    assert [f.index for f in traversal.frames] == [0, 1, 2]


def test_selection_order_frames_then_every_then_max(tmp_path):
    write_frames(tmp_path / "f", 20)
    options = TraversalOptions(frames=FrameRange.parse("3:15"), every=4, max_frames=2)
    traversal = open_traversal(tmp_path / "f", options)
    assert traversal.names() == ["0003.png", "0007.png"]
    assert [f.source_index for f in traversal.frames] == [3, 7]


def test_video_decoded_in_order(tmp_path):
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(12):
        frame = np.zeros((48, 64, 3), np.uint8)
        cv2.putText(frame, str(i), (5, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 2)
        frame[:, :, 1] = i * 20  # the frame number, readable back from the green channel
        writer.write(frame)
    writer.release()
    options = TraversalOptions(frames=FrameRange.parse("2:"), every=3, max_frames=3)
    traversal = open_traversal(video, options, frames_dir=tmp_path / "frames")
    assert traversal.kind == "video"
    assert [f.source_index for f in traversal.frames] == [2, 5, 8]
    assert traversal.frames[1].timestamp == pytest.approx(0.5)
    greens = [int(np.median(traversal.read(f)[:, :, 1])) for f in traversal.frames]
    assert greens == sorted(greens) and abs(greens[0] - 40) <= 6


def test_tum_list(tmp_path):
    write_frames(tmp_path / "rgb", 3)
    (tmp_path / "rgb.txt").write_text("# timestamp filename\n1.0 rgb/0000.png\n1.5 rgb/0001.png\n2.0 rgb/0002.png\n")
    traversal = open_traversal(tmp_path / "rgb.txt")
    assert traversal.names() == ["rgb/0000.png", "rgb/0001.png", "rgb/0002.png"]
    assert [f.timestamp for f in traversal.frames] == [1.0, 1.5, 2.0]


@pytest.mark.parametrize("text, message", [("5", "START:END"), ("a:b", "integers"), ("5:2", "greater"),
                                           ("-1:4", "negative")])
def test_bad_frame_range(text, message):
    with pytest.raises(InputError, match=message):
        FrameRange.parse(text)


def test_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no images"):
        open_traversal(tmp_path / "empty")
    with pytest.raises(InputError, match="does not exist"):
        open_traversal(tmp_path / "nowhere")
    write_frames(tmp_path / "mixed", 2)
    cv2.imwrite(str(tmp_path / "mixed" / "0009.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="one camera at one size"):
        open_traversal(tmp_path / "mixed")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "0001.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="no usable images: 1 skipped, the first because .*0001.jpg: not an image"):
        open_traversal(tmp_path / "broken")
    write_frames(tmp_path / "few", 3)
    with pytest.raises(InputError, match="keeps none"):
        open_traversal(tmp_path / "few", TraversalOptions(frames=FrameRange.parse("10:")))


def test_longest_missing_run():
    names = list("abcdefg")
    assert longest_missing_run(names, {"b", "c", "e", "f", "g"}) == 3
    assert longest_missing_run(names, set()) == 0


def test_folder_in_natural_order(tmp_path):
    """Unpadded numbers (a phone's IMG_2, IMG_10) in recording order, not text order (1, 10, 11, 2)."""
    names = [f"frame_{i}.png" for i in range(1, 13)]
    write_frames(tmp_path / "f", 0, names=list(reversed(names)))
    assert open_traversal(tmp_path / "f").names() == names
    assert sorted(["b10.png", "a2.png", "b9.png", "a10.png"], key=natural_key) == ["a2.png", "a10.png", "b9.png",
                                                                                  "b10.png"]


def test_list_paths_with_spaces_and_association_lists(tmp_path):
    write_frames(tmp_path / "rgb", 0, names=["frame 1.png", "frame 2.png", "frame 10.png"])
    (tmp_path / "rgb.txt").write_text("1.0 rgb/frame 1.png\n1.5 rgb/frame 2.png\n2.0 rgb/frame 10.png\n")
    assert open_traversal(tmp_path / "rgb.txt").names() == ["rgb/frame 1.png", "rgb/frame 2.png", "rgb/frame 10.png"]
    write_frames(tmp_path / "depth", 0, names=["0.png", "1.png"])
    write_frames(tmp_path / "colour", 0, names=["0.png", "1.png"])
    (tmp_path / "assoc.txt").write_text("1.0 colour/0.png 1.01 depth/0.png\n1.5 colour/1.png 1.51 depth/1.png\n")
    assert open_traversal(tmp_path / "assoc.txt").names() == ["colour/0.png", "colour/1.png"]


def test_fifo_and_cut_jpeg(tmp_path, sample_dir):
    os.mkfifo(tmp_path / "walk.mp4")
    with pytest.raises(InputError, match="is a FIFO"):
        open_traversal(tmp_path / "walk.mp4", frames_dir=tmp_path / "frames")
    folder = tmp_path / "f"
    folder.mkdir()
    for name in ("00003.jpg", "00004.jpg"):
        (folder / name).write_bytes((sample_dir / "images" / name).read_bytes())
    data = (sample_dir / "images" / "00005.jpg").read_bytes()
    (folder / "00005.jpg").write_bytes(data[:len(data) * 4 // 10])
    os.mkfifo(folder / "00006.jpg")
    assert open_traversal(folder).names() == ["00003.jpg", "00004.jpg"]
    (tmp_path / "list.txt").write_text("0 f/00003.jpg\n1 f/00005.jpg\n")
    with pytest.raises(InputError, match=r"list.txt:2: .*00005.jpg: a JPEG cut short: its end-of-image marker \(EOI\) is missing"):
        open_traversal(tmp_path / "list.txt")


def test_names_no_pose_file_can_hold_are_skipped(tmp_path):
    """A leading space, a leading '#' (a comment in NAME + 16 numbers files) or a line break: skipped with a
    warning up front rather than failing the build when keyframes.txt is written at its end."""
    write_frames(tmp_path / "f", 0, names=[" lead.png", "#hash.png", "line\nbreak.png", "a 1.png", "a 2.png"])
    assert open_traversal(tmp_path / "f").names() == ["a 1.png", "a 2.png"]


def test_fingerprint_follows_names_and_bytes(tmp_path):
    write_frames(tmp_path / "a", 3)
    write_frames(tmp_path / "b", 3)
    same = open_traversal(tmp_path / "a").fingerprint()
    assert open_traversal(tmp_path / "b").fingerprint() == same  # a copy is the same walk
    (tmp_path / "b" / "0002.png").rename(tmp_path / "b" / "0003.png")
    assert open_traversal(tmp_path / "b").fingerprint() != same  # a renamed frame is not
    write_frames(tmp_path / "c", 3)
    image = cv2.imread(str(tmp_path / "c" / "0001.png"))
    image[0, 0, 0] += 1  # one pixel's value
    cv2.imwrite(str(tmp_path / "c" / "0001.png"), image)
    assert open_traversal(tmp_path / "c").fingerprint() != same


def test_fingerprint_tells_apart_walks_whose_names_and_bytes_run_together(tmp_path):
    """Two frames, and one frame whose file holds the first's bytes, the second's name and its bytes (a PNG reads
    up to its end chunk and ignores what follows): names and bytes back to back give both the same stream."""
    write_frames(tmp_path / "two", 2)
    first, second = ((tmp_path / "two" / n).read_bytes() for n in ("0000.png", "0001.png"))
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "0000.png").write_bytes(first + b"0001.png" + second)
    two, one = open_traversal(tmp_path / "two"), open_traversal(tmp_path / "one")
    assert (len(two.frames), len(one.frames)) == (2, 1)
    assert two.fingerprint() != one.fingerprint()
