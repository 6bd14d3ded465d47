"""SfM on pycolmap's synthetic scenes: the whole pipeline against ground truth, the initial-pair rule,
and fragment bridging with explicit tolerances."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from mapper import sfm
from mapper.camera import from_opencv, parse_camera_string
from mapper.console import native_log_to
from mapper.poses import trajectory_error
from mapper.traversal import open_traversal
from tests.scenes import write_room_walk

CAMERA = "PINHOLE 640 480 500,500,320,240"


def synthetic_scene(tmp_path: Path, frames: int = 12, points: int = 600, with_database: bool = False):
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = frames
    options.num_points3D = points
    options.camera_width, options.camera_height = 640, 480
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [500.0, 500.0, 320.0, 240.0]
    options.sensor_from_rig_translation_stddev = 0.0
    options.sensor_from_rig_rotation_stddev = 0.0
    pycolmap.set_random_seed(0)
    database_path = tmp_path / "synthetic.db"
    if with_database:
        db = pycolmap.Database.open(database_path)
        try:
            truth = pycolmap.synthesize_dataset(options, db)
            # As a build with the known K (CAMERA) writes it: the focal length a prior, so that verification calls
            # pairs of general geometry CALIBRATED (the synthesizer marks them UNCALIBRATED, which
            # SfmOptions.init_calibrated_only would refuse to start a fragment from).
            for camera in db.read_all_cameras():
                camera.has_prior_focal_length = True
                db.update_camera(camera)
            for pair_id, geometry in zip(*db.read_two_view_geometries()):
                if geometry.config == sfm.UNCALIBRATED:
                    geometry.config = sfm.CALIBRATED
                    db.update_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), geometry)
        finally:
            db.close()
    else:
        truth = pycolmap.synthesize_dataset(options)
    images = tmp_path / "images"
    images.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), truth, images)
    return truth, images, database_path


def test_sequential_pairs():
    pairs = sfm.sequential_pairs(40, overlap=3, long_links=2)
    assert (0, 1) in pairs and (0, 3) in pairs and (0, 4) in pairs  # 4 = 2^2 > overlap
    assert (0, 5) not in pairs and (0, 8) in pairs and (0, 16) not in pairs  # only the first 2 long links
    assert all(i < j for i, j in pairs)
    assert sfm.sequential_pairs(5, overlap=10, long_links=0) == [(i, j) for i in range(5) for j in range(i + 1, 5)]


def make_pair(i, j, inliers, angle, config=sfm.CALIBRATED):
    return sfm.PairStat(i, j, f"{i}", f"{j}", np.zeros((inliers, 2), int), int(config), angle)


def test_initial_pair_rule():
    options = sfm.SfmOptions(init_min_inliers=100, init_good_angle_deg=16.0, init_min_angle_deg=3.0)
    stats = {
        (1, 2): make_pair(1, 2, 2000, 10.0, config=pycolmap.TwoViewGeometryConfiguration.PLANAR),  # planar: never
        (2, 3): make_pair(2, 3, 1500, 2.0),  # too little parallax: never
        (3, 4): make_pair(3, 4, 90, 20.0),  # too few inliers: never
        (4, 5): make_pair(4, 5, 400, 8.0),  # score 200
        (5, 6): make_pair(5, 6, 300, 16.0),  # score 300: the winner
    }
    allowed = {str(i) for i in range(1, 7)}
    assert (sfm.choose_initial_pair(stats, allowed, options, set()).image_id1) == 5
    assert sfm.choose_initial_pair(stats, allowed, options, {(5, 6)}).image_id1 == 4
    assert sfm.choose_initial_pair(stats, allowed - {"6"}, options, set()).image_id1 == 4
    assert sfm.choose_initial_pair(stats, {"1", "2", "3"}, options, set()) is None


def test_walk_through_a_rendered_room_matches_ground_truth(tmp_path):
    """Extraction, matching and mapping on rendered frames with known poses; twice, for determinism."""
    K, truth = write_room_walk(tmp_path / "images", num_frames=24)
    traversal = open_traversal(tmp_path / "images")
    camera = from_opencv(K, None, traversal.width, traversal.height, source="test")
    poses = []
    for run in range(2):  # same input and seed twice: the same map
        out = tmp_path / f"run{run}"
        out.mkdir()
        options = sfm.SfmOptions(seed=3)
        sfm.extract_features(out / "db.db", traversal, camera, options, out / "log.txt", progress=False)
        sfm.match_walk(out / "db.db", traversal.names(), options, out / "work", out / "log.txt", progress=False)
        model, report = sfm.reconstruct_walk(out / "db.db", traversal, camera, out, options, out / "log.txt",
                                             progress=False)
        assert report.registered == 24 and not report.unregistered
        assert model.compute_mean_reprojection_error() < 1.0
        poses.append(sfm.world_from_cam_poses(model))
    error = trajectory_error(poses[0], truth)
    assert error.rmse < 0.02  # metres, over a 2.8 m walk
    for name in poses[0]:  # the same up to multi-threaded verification's RANSAC samples (mapping itself: bit for bit)
        np.testing.assert_allclose(poses[0][name], poses[1][name], atol=1e-3)


@pytest.mark.parametrize("split", ["shared-frames", "cross-matches-only"])
def test_fragments_are_bridged_into_one_model(tmp_path, split):
    """Two fragments, one moved by a Sim3 (its own gauge), join into one model with every frame."""
    truth, images, database_path = synthetic_scene(tmp_path, frames=12, points=500, with_database=True)
    camera = parse_camera_string(CAMERA)
    names = sorted(image.name for image in truth.images.values())
    first, second = (names[:7], names[5:]) if split == "shared-frames" else (names[:6], names[6:])
    options = sfm.SfmOptions(seed=0, init_min_inliers=50)
    stats = sfm.read_pair_stats(database_path)
    sfm.measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    fragments = []
    log = tmp_path / "log.txt"
    for k, subset in enumerate((first, second)):
        pair = sfm.choose_initial_pair(stats, set(subset), options, set())
        with native_log_to(log):
            model = sfm.map_fragment(database_path, images, tmp_path / f"frag{k}", pair, subset, options, False,
                                      lambda: None, log)
        assert model is not None and model.num_reg_images() == len(subset)
        fragments.append(sfm.Fragment(model, (pair.name1, pair.name2), set(subset)))
    fragments[1].reconstruction.transform(pycolmap.Sim3d(3.0, pycolmap.Rotation3d([0.2, 0.9, -0.3, 0.2]),
                                                         [5.0, -1.0, 2.0]))
    report = sfm.SfmReport(num_frames=12)
    with native_log_to(log):
        merged = sfm.merge_fragments(fragments, stats, database_path, options, report)
        merged = sfm.triangulate_and_adjust(merged, database_path, images, tmp_path / "tri", options, False)
    assert merged.num_reg_images() == 12
    assert report.bridges and report.bridges[0]["joined_to"] is not None
    assert report.bridges[0]["inliers"] >= options.bridge_min_inliers
    error = trajectory_error(sfm.world_from_cam_poses(merged), sfm.world_from_cam_poses(truth))
    assert error.rmse < 0.01 * 5.0


def test_no_model_is_an_error_with_numbers(tmp_path):
    """Frames of a plain wall: no features, no pairs, a message that says so with counts."""
    import cv2

    images = tmp_path / "images"
    images.mkdir()
    for i in range(5):
        cv2.imwrite(str(images / f"{i:03d}.png"), np.full((120, 160, 3), 128, np.uint8))
    traversal = open_traversal(images)
    camera = parse_camera_string("PINHOLE 160 120 100,100,80,60")
    options = sfm.SfmOptions()
    sfm.extract_features(tmp_path / "db.db", traversal, camera, options, tmp_path / "log.txt", progress=False)
    sfm.match_walk(tmp_path / "db.db", traversal.names(), options, tmp_path / "work", tmp_path / "log.txt",
                   progress=False)
    with pytest.raises(sfm.ReconstructionError, match=r"5 frames, median 0 SIFT features"):
        sfm.reconstruct_walk(tmp_path / "db.db", traversal, camera, tmp_path, options, tmp_path / "log.txt",
                             progress=False)


def test_distinct_descriptors_keep_other_appearances_and_skip_near_copies():
    rng = np.random.default_rng(0)
    out_walk, back_walk = rng.uniform(0, 60, (2, 128))  # one floor patch seen walking out and walking back
    track = np.vstack([out_walk + rng.normal(0, 2, (6, 128)), back_walk + rng.normal(0, 2, (3, 128))])
    medoid = 0
    apart = float(np.linalg.norm(out_walk - back_walk))
    chosen = sfm.distinct_descriptors(track, medoid, count=16, min_distance=apart / 2)
    assert len(chosen) == 1 and chosen[0] >= 6  # one of the way back; none of the medoid's near copies
    assert sfm.distinct_descriptors(track, medoid, count=16, min_distance=2 * apart) == []
    farthest_first = sfm.distinct_descriptors(track, medoid, count=3, min_distance=0.0)
    assert len(farthest_first) == 3 and farthest_first[0] >= 6 and medoid not in farthest_first
    assert sfm.distinct_descriptors(track, medoid, count=0, min_distance=0.0) == []
    assert sfm.distinct_descriptors(track[:1], 0, count=3, min_distance=0.0) == []
