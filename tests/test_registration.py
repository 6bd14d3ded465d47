"""The registration of the frames between keyframes (mapper.sfm.register): PnP with the shared absolute pose, the
triangulation of their matches with every pose fixed (mapper.sfm.triangulate), and keyframes SfM left out retried."""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest

from landmarks.types import MapCamera
from mapper import sfm
from mapper.camera import from_opencv
from mapper.poses import trajectory_error
from mapper.traversal import open_traversal
from tests.scenes import write_room_walk

KEYFRAMES = (0, 2, 4, 6, 7, 9)  # of 10 rendered frames; 1, 3, 5 and 8 are registered by PnP


@pytest.fixture(scope="module")
def keyframe_walk(tmp_path_factory):
    """A rendered walk of 10 frames: every frame's SIFT and the keyframes' matches in a database, the keyframes'
    model on disk (as the build's mapping step leaves them)."""
    root = tmp_path_factory.mktemp("registration")
    K, truth = write_room_walk(root / "images", num_frames=10)
    traversal = open_traversal(root / "images")
    camera = from_opencv(K, None, traversal.width, traversal.height, source="test")
    names = traversal.names()
    keyframes = [names[i] for i in KEYFRAMES]
    options = sfm.SfmOptions(seed=1)
    database, log = root / "database.db", root / "log.txt"
    sfm.extract_features(database, traversal, camera, options, log, progress=False)
    sfm.match_walk(database, keyframes, options, root / "work", log, progress=False)
    model, report = sfm.reconstruct_walk(database, traversal, camera, root, options, log, progress=False,
                                         names=keyframes)
    assert report.registered == len(keyframes)
    sfm.write_model(model, root / "model")
    return {"root": root, "traversal": traversal, "camera": camera, "keyframes": keyframes, "options": options,
            "truth": truth, "report": report}


def register(walk, tmp_path, registration: sfm.RegistrationOptions, model: pycolmap.Reconstruction | None = None,
             report: sfm.SfmReport | None = None):
    """register_frames on a fresh copy of the walk's database and (unless given) its keyframe model."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    database = tmp_path / "database.db"
    shutil.copy(walk["root"] / "database.db", database)
    model = model if model is not None else sfm.read_model(walk["root"] / "model")
    result = sfm.register_frames(database, model, walk["traversal"], walk["camera"], walk["keyframes"],
                                 walk["options"], registration, tmp_path / "work", tmp_path / "log.txt",
                                 progress=False, report=report)
    return model, result


def test_registered_frames_add_new_points_and_no_pose_moves(keyframe_walk, tmp_path):
    keyframe_model = sfm.read_model(keyframe_walk["root"] / "model")
    keyframe_poses = sfm.world_from_cam_poses(keyframe_model)
    pnp_only, pnp_result = register(keyframe_walk, tmp_path / "a", sfm.RegistrationOptions(triangulate=False))
    model, result = register(keyframe_walk, tmp_path / "b", sfm.RegistrationOptions(ba_iterations=10))
    assert result.registered == pnp_result.registered == 4 and not result.unregistered
    poses, pnp_poses = sfm.world_from_cam_poses(model), sfm.world_from_cam_poses(pnp_only)
    assert sorted(poses) == keyframe_walk["traversal"].names()
    # Every pose is the PnP's (keyframes: SfM's), bit for bit: the triangulation moves points only.
    assert all(np.array_equal(poses[n], pnp_poses[n]) for n in poses)
    assert all(np.array_equal(poses[n], keyframe_poses[n]) for n in keyframe_poses)
    assert trajectory_error(poses, keyframe_walk["truth"]).rmse < 0.02  # metres
    # PnP alone only adds observations to the keyframes' points; the triangulation adds points.
    assert pnp_only.num_points3D() == keyframe_model.num_points3D()
    triangulation = result.triangulation
    assert triangulation["points_before"] == keyframe_model.num_points3D()
    assert triangulation["points_after"] == model.num_points3D() >= 1.3 * keyframe_model.num_points3D()
    assert triangulation["adjusted_points"] > 0
    new_points = set(model.point3D_ids()) - set(keyframe_model.point3D_ids())
    registered_ids = {model.find_image_with_name(keyframe_walk["traversal"].names()[i]).image_id
                      for i in (1, 3, 5, 8)}
    # Each new point filtered by reprojection error (4 px); the new ids are the registered frames' points (and
    # keyframe points that one of them merged).
    assert new_points and all(model.points3D[p].error <= 4.0 for p in new_points)
    seen = [p for p in new_points if {e.image_id for e in model.points3D[p].track.elements} & registered_ids]
    assert len(seen) >= 0.3 * keyframe_model.num_points3D()
    assert model.compute_mean_reprojection_error() < 1.0


def test_the_same_input_gives_the_same_points(keyframe_walk, tmp_path):
    first, _ = register(keyframe_walk, tmp_path / "a", sfm.RegistrationOptions(ba_iterations=10))
    second, _ = register(keyframe_walk, tmp_path / "b", sfm.RegistrationOptions(ba_iterations=10))
    assert sorted(first.point3D_ids()) == sorted(second.point3D_ids())
    assert all(np.array_equal(first.points3D[p].xyz, second.points3D[p].xyz) for p in first.point3D_ids())


def test_a_keyframe_sfm_left_out_is_registered_by_pnp(keyframe_walk, tmp_path):
    """A keyframe without a pose in the keyframes' model (SfM could not register it) is retried like the other
    frames; once registered it is no longer listed as unregistered."""
    model = sfm.read_model(keyframe_walk["root"] / "model")
    left_out = keyframe_walk["keyframes"][2]
    model.deregister_frame(model.find_image_with_name(left_out).frame_id)  # the image stays, without a pose
    report = sfm.SfmReport(**{**keyframe_walk["report"].to_dict(), "unregistered": []})
    report.unregistered = [sfm.UnregisteredFrame(left_out, 1000, 2, 80, "not registered by incremental SfM")]
    model, result = register(keyframe_walk, tmp_path, sfm.RegistrationOptions(), model=model, report=report)
    assert result.retried_keyframes == 1 and result.recovered_keyframes == [left_out]
    assert result.frames == 5 and result.registered == 5
    assert model.find_image_with_name(left_out).has_pose
    assert report.registered == 10 and report.unregistered == []


def test_the_shared_pnp_takes_the_map_camera_or_a_model_camera():
    """One PnP for localization (a MapCamera) and registration (the model's pycolmap.Camera): the same pose."""
    rng = np.random.default_rng(0)
    params = np.array([400.0, 400.0, 320.0, 240.0])
    map_camera = MapCamera(camera_id=1, model="PINHOLE", width=640, height=480, params=params)
    model_camera = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=list(params))
    points3D = rng.uniform([-2, -2, 4], [2, 2, 8], (200, 3))
    angle = 0.1
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cam_from_world = np.hstack([rotation, [[0.3], [-0.1], [0.5]]])
    in_camera = points3D @ rotation.T + cam_from_world[:, 3]
    opencv_pixels = in_camera[:, :2] / in_camera[:, 2:] * 400.0 + [320.0, 240.0] - 0.5
    opencv_pixels[:40] += rng.uniform(30, 60, (40, 2))  # outliers
    by_map = sfm.estimate_absolute_pose(opencv_pixels, points3D, map_camera, 4.0, seed=2, min_inlier_ratio=0.2)
    by_model = sfm.estimate_absolute_pose(opencv_pixels, points3D, model_camera, 4.0, seed=2, min_inlier_ratio=0.2)
    assert by_map.num_inliers == by_model.num_inliers == 160
    assert np.array_equal(by_map.cam_from_world, by_model.cam_from_world)
    assert np.allclose(by_map.cam_from_world, cam_from_world, atol=1e-6)
    assert not by_map.inliers[:40].any()


def test_a_frame_whose_pnp_fails_leaves_the_triangulation_of_the_others(keyframe_walk, tmp_path, monkeypatch):
    """A frame with verified matches whose PnP fails has no image in the model; the triangulation of the frames
    that did register must not trip over it (pycolmap's ObservationManager looks up every image of the graph)."""
    from mapper.sfm import register as register_module

    failing = keyframe_walk["traversal"].names()[3]
    real_pnp = register_module.estimate_absolute_pose
    calls = []

    def pnp_failing_on_one_frame(*args, **kwargs):
        calls.append(1)
        return None if len(calls) == 2 else real_pnp(*args, **kwargs)  # the targets go in recording order: 1, 3, ...

    monkeypatch.setattr(register_module, "estimate_absolute_pose", pnp_failing_on_one_frame)
    model, result = register(keyframe_walk, tmp_path, sfm.RegistrationOptions())
    assert [u.name for u in result.unregistered] == [failing] and "pose estimation" in result.unregistered[0].reason
    assert result.registered == 3 and failing not in sfm.world_from_cam_poses(model)
    assert result.triangulation["points_after"] > result.triangulation["points_before"]


def test_frames_the_model_holds_without_matches_in_the_database(keyframe_walk, tmp_path):
    """A site's registration: its model holds frames that were registered against their walk's own database, whose
    matches the site database lacks, and registers the rest against every frame the model holds (the site step's
    anchors). When every frame of the walk is in the model after the PnP, the triangulation must still see them all
    (pycolmap's ObservationManager needs every model image in the correspondence graph: IndexError
    'unordered_map::at' in a real two-walk build whose walks did not join)."""
    full, first = register(keyframe_walk, tmp_path / "a", sfm.RegistrationOptions())
    assert first.registered == 4
    names = keyframe_walk["traversal"].names()
    last = names[8]
    full.deregister_frame(full.find_image_with_name(last).frame_id)  # the image stays, without a pose
    anchors = [name for name in names if name != last]
    # The keyframes' database: frames 1, 3 and 5 have a pose in the model but no verified match there.
    database = tmp_path / "b" / "database.db"
    database.parent.mkdir()
    shutil.copy(keyframe_walk["root"] / "database.db", database)
    result = sfm.register_frames(database, full, keyframe_walk["traversal"], keyframe_walk["camera"], anchors,
                                 keyframe_walk["options"], sfm.RegistrationOptions(), tmp_path / "b" / "work",
                                 tmp_path / "b" / "log.txt", progress=False)
    assert result.registered == 1 and not result.unregistered
    assert sorted(sfm.world_from_cam_poses(full)) == names
    assert result.triangulation["points_after"] >= result.triangulation["points_before"]
