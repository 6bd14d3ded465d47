"""The registration's memory (mapper.sfm.register, docs/sfm.md "Memory"): the PnP reads the database one frame at a
time instead of a correspondence graph of the whole walk, and gives the matches that graph gives."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pycolmap

from mapper import sfm
from mapper.sfm.register import frames_from_database
from tests.test_registration import keyframe_walk, register  # noqa: F401 - the rendered walk and its keyframe model

MIN_MATCHES = 15


def _ids(database):
    db = pycolmap.Database.open(database)
    try:
        return {image.name: image.image_id for image in db.read_all_images()}
    finally:
        db.close()


def test_frame_reader_gives_the_correspondence_graphs_matches(keyframe_walk, tmp_path):  # noqa: F811
    register(keyframe_walk, tmp_path, sfm.RegistrationOptions(triangulate=False))  # its matches into the copy
    database = tmp_path / "database.db"
    ids = _ids(database)
    names = keyframe_walk["traversal"].names()
    options = pycolmap.DatabaseCacheOptions()
    options.min_num_matches = MIN_MATCHES
    options.image_names = set(names)
    db = pycolmap.Database.open(database)
    try:
        graph = pycolmap.DatabaseCache.create(db, options).correspondence_graph
        keypoints = {name: np.asarray(db.read_keypoints(ids[name]))[:, :2] for name in names}
    finally:
        db.close()
    compared = 0
    every_other = lambda frame: [(n, ids[n]) for n in names if n != frame]  # noqa: E731
    for frame, frame_keypoints, matches in frames_from_database(database, names, ids, every_other, MIN_MATCHES):
        np.testing.assert_array_equal(frame_keypoints, keypoints[frame])
        for partner, partner_id in every_other(frame):
            in_graph = graph.num_matches_between_images(partner_id, ids[frame]) > 0
            assert (partner in matches) == in_graph, (partner, frame)
            if in_graph:
                expected = np.asarray(graph.extract_matches_between_images(partner_id, ids[frame]))
                np.testing.assert_array_equal(matches[partner], expected)
                compared += 1
    assert compared >= 20  # frames with keyframes both before and after them: real pairs, both orientations


def test_frame_reader_holds_one_frame_at_a_time(keyframe_walk, tmp_path):  # noqa: F811
    database = keyframe_walk["root"] / "database.db"
    ids = _ids(database)
    names = keyframe_walk["traversal"].names()
    keyframes = keyframe_walk["keyframes"]
    partners = lambda frame: [(k, ids[k]) for k in keyframes if k != frame]  # noqa: E731
    earlier: list[weakref.ref] = []
    seen = 0
    for _frame, frame_keypoints, matches in frames_from_database(database, names, ids, partners, MIN_MATCHES):
        gc.collect()
        # every earlier frame's keypoints and matches are gone once the caller let go of them
        assert all(ref() is None for ref in earlier)
        earlier = [weakref.ref(frame_keypoints), *(weakref.ref(m) for m in matches.values())]
        seen += bool(matches)
        del frame_keypoints, matches
    assert seen >= len(keyframes) - 1
