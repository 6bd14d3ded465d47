"""With a given calibration only CALIBRATED pairs start a fragment (SfmOptions.init_calibrated_only): on a real
database of pycolmap's synthetic scene, the pair the rule likes best is given the UNCALIBRATED configuration that
COLMAP's verification gives a pair whose matches a fundamental matrix fits better than any essential matrix (on a
synthetic walk's repeated wallpaper: matches with the wrong panel copy), and mapping starts elsewhere."""

from __future__ import annotations

import pycolmap
import pytest

from mapper import sfm
from mapper.camera import parse_camera_string
from mapper.console import native_log_to
from mapper.poses import trajectory_error
from tests.test_sfm import CAMERA, synthetic_scene


@pytest.fixture(scope="module")
def calibrated_scene(tmp_path_factory):
    """The scene's database as a calibrated build's: the camera's focal length given (a prior), every verified pair
    CALIBRATED but the rule's favourite, UNCALIBRATED."""
    tmp_path = tmp_path_factory.mktemp("scene")
    truth, images, database_path = synthetic_scene(tmp_path, frames=12, points=600, with_database=True)
    db = pycolmap.Database.open(database_path)
    try:
        for camera in db.read_all_cameras():
            camera.has_prior_focal_length = True
            db.update_camera(camera)
        for pair_id, geometry in zip(*db.read_two_view_geometries()):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            geometry.config = sfm.CALIBRATED
            db.update_two_view_geometry(id1, id2, geometry)
    finally:
        db.close()
    camera = parse_camera_string(CAMERA)
    assert camera.calibrated
    options = sfm.SfmOptions(seed=0, init_min_inliers=50)
    stats = sfm.read_pair_stats(database_path)
    sfm.measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    names = {pair.name1 for pair in stats.values()} | {pair.name2 for pair in stats.values()}
    favourite = sfm.choose_initial_pair(stats, names, options, set(), calibrated=True)
    db = pycolmap.Database.open(database_path)
    try:
        geometry = db.read_two_view_geometry(favourite.image_id1, favourite.image_id2)
        geometry.config = sfm.UNCALIBRATED
        db.update_two_view_geometry(favourite.image_id1, favourite.image_id2, geometry)
    finally:
        db.close()
    stats = sfm.read_pair_stats(database_path)
    sfm.measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    return truth, images, database_path, stats, options, favourite, sorted(names)


def test_the_rule_takes_calibrated_pairs_only_under_a_given_calibration(calibrated_scene):
    _truth, _images, _database, stats, options, favourite, names = calibrated_scene
    key = (favourite.image_id1, favourite.image_id2)
    assert stats[key].config == sfm.UNCALIBRATED
    chosen = sfm.choose_initial_pair(stats, set(names), options, set(), calibrated=True)
    assert (chosen.image_id1, chosen.image_id2) != key and chosen.config == sfm.CALIBRATED
    # an estimated camera (every pair UNCALIBRATED then) and the option off: UNCALIBRATED pairs start too
    for calibrated, option in ((False, True), (True, False)):
        other = sfm.SfmOptions(seed=0, init_min_inliers=50, init_calibrated_only=option)
        pair = sfm.choose_initial_pair(stats, set(names), other, set(), calibrated=calibrated)
        assert (pair.image_id1, pair.image_id2) == key
    # no CALIBRATED pair left among the frames allowed: nothing starts (pycolmap's fallback is the caller's)
    assert sfm.choose_initial_pair(stats, {favourite.name1, favourite.name2}, options, set(), calibrated=True) is None


def test_mapping_starts_from_a_calibrated_pair_and_maps_every_frame(calibrated_scene, tmp_path):
    truth, images, database_path, stats, options, favourite, names = calibrated_scene
    with native_log_to(tmp_path / "log.txt"):
        run = sfm.map_fragments(database_path, images, names, stats, options, False, tmp_path / "work",
                                tmp_path / "log.txt", calibrated=True)
    assert run.fallback is None and len(run.fragments) == 1
    fragment = run.fragments[0]
    assert set(fragment.initial_pair) != {favourite.name1, favourite.name2}
    assert fragment.names == set(names)
    error = trajectory_error(sfm.world_from_cam_poses(fragment.reconstruction), sfm.world_from_cam_poses(truth))
    assert error.rmse < 0.01 * 5.0
