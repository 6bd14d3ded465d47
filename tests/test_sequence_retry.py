"""Sequence mode while lost: the single-image path on every ``global_retry_every``-th frame only, the frames
between given up at once (``method`` "lost"); 1 (the default) tries every frame. A made-up landmark map and blank
frames, which the single-image path never localizes."""

from __future__ import annotations

import numpy as np
import pytest

from mapper.errors import InputError
from mapper.localize import Localizer
from mapper.sequence import SequenceOptions
from tests.mapdata import make_landmark_map

BLANK = np.full((360, 540, 3), 128, np.uint8)  # the made-up map's camera size; grey-level std 0: "blank image"


@pytest.fixture(scope="module")
def localizer():
    return Localizer.from_landmark_map(make_landmark_map(), map_options=False)


def methods(localizer, options: SequenceOptions, frames: int) -> list[tuple[str, str]]:
    localizer.start_sequence(options)
    results = [localizer.track(BLANK, f"{i:05d}.png") for i in range(frames)]
    assert not any(r.localized for r in results)
    return [(r.method, r.reason) for r in results]


def test_every_lost_frame_tries_the_single_image_path_by_default(localizer):
    assert SequenceOptions().global_retry_every == 1
    got = methods(localizer, SequenceOptions(), 5)
    assert all(method == "global" and reason.startswith("blank image") for method, reason in got)


def test_a_lost_stream_retries_on_every_nth_frame_only(localizer):
    got = methods(localizer, SequenceOptions(global_retry_every=3), 8)
    assert [method for method, _ in got] == ["global", "lost", "lost", "global", "lost", "lost", "global", "lost"]
    assert got[1][1] == "lost, waiting for the global retry (every 3 frames while lost)"
    assert got[3][1].startswith("blank image")


def test_a_missing_frame_makes_the_next_one_try_at_once(localizer):
    localizer.start_sequence(SequenceOptions(global_retry_every=4))
    first = [localizer.track(BLANK, "a.png").method, localizer.track(BLANK, "b.png").method]
    localizer.lose_track()  # an unreadable frame: the stream starts again
    assert first == ["global", "lost"] and localizer.track(BLANK, "c.png").method == "global"


def test_global_retry_every_must_be_one_or_more():
    with pytest.raises(InputError, match="global_retry_every must be 1"):
        SequenceOptions(global_retry_every=0).validate()


def test_the_cli_gives_lost_frames_up_between_retries(tmp_path):
    import json

    import cv2
    from click.testing import CliRunner

    from export.topomap import write_map
    from mapper.cli import main

    write_map(make_landmark_map(), tmp_path / "map.lmap")
    (tmp_path / "stream").mkdir()
    for i in range(5):
        cv2.imwrite(str(tmp_path / "stream" / f"{i:05d}.png"), BLANK)
    args = ["localize", str(tmp_path / "map.lmap"), str(tmp_path / "stream"), "-o", str(tmp_path / "r.jsonl"),
            "--quiet"]
    refused = CliRunner().invoke(main, [*args, "--global-retry-every", "2"])
    assert refused.exit_code == 2 and "--global-retry-every applies to --sequence only" in refused.output
    ran = CliRunner().invoke(main, [*args, "--sequence", "--global-retry-every", "2"])
    assert ran.exit_code == 0, ran.output
    records = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [r["method"] for r in records] == ["global", "lost", "global", "lost", "global"]
    assert not any(r["localized"] for r in records)


def test_frames_of_another_size_count_as_lost_frames_and_skipped_ones_cost_nothing(localizer):
    """A frame not of the camera's size takes the single-image path alone; it counts like any lost frame, so a
    stream at another size still retries every N-th frame only."""
    small = np.full((180, 270, 3), 128, np.uint8)
    localizer.start_sequence(SequenceOptions(global_retry_every=3))
    got = [localizer.track(frame, f"{i}.png").method for i, frame in enumerate([BLANK, small, small, BLANK, small])]
    assert got == ["global", "lost", "lost", "global", "lost"]
