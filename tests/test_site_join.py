"""Many walks, one site map: the join core (mapper.sfm.site) on rendered walks built alone the way the build's
per-walk steps build them (every frame's SIFT, the keyframes' matches, SfM, the other frames registered by PnP).

Walk A goes forward down a rendered room; walk B comes back down the same room facing the other way (it sees the
middle of the room from the other side, and no frame of A from nearby); walk C goes through another room."""

from __future__ import annotations

import re
import shutil
from types import SimpleNamespace

import cv2
import numpy as np
import pycolmap
import pytest

from mapper import sfm
from mapper.camera import from_opencv
from mapper.errors import LmapError
from mapper.poses import trajectory_error
from mapper.retrieval import RetrievalOptions
from mapper.traversal import open_traversal
from tests.scenes import render, room_tiles, walk_poses

FRAMES = 12  # per walk through the first room; every second one a keyframe
OTHER_FRAMES = 6  # the walk through the other room
STEP = 0.12  # metres between frames
BACK_START = 8.5  # where the return walk starts (z, metres): it sees z < 5.3, the forward walk z > 3.2
SIZE = (400, 300)
FOCAL = 320.0
# Small and fast: fewer SIFT features (the frames between keyframes without the upsampled octave), the vocabulary
# learned from fewer descriptors. Its 512 words stay: with few words every word is in every keyframe of a short
# walk, and TF-IDF weighs them all zero.
OPTIONS = sfm.SfmOptions(seed=0, max_num_features=2048, frame_first_octave=0, frame_max_num_features=1024,
                         retrieval=RetrievalOptions(max_training_descriptors=4_000))


def back_poses(num_frames: int, start: float) -> list[np.ndarray]:
    """walk_poses turned round: from z = start back towards the room's start, facing -z."""
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])
    turn[2, 3] = start
    return [turn @ pose for pose in walk_poses(num_frames, step=STEP)]


def write_walk(folder, poses, room_seed):
    folder.mkdir(parents=True, exist_ok=True)
    K = np.array([[FOCAL, 0, (SIZE[0] - 1) / 2], [0, FOCAL, (SIZE[1] - 1) / 2], [0, 0, 1]])
    tiles = room_tiles(room_seed)
    truth = {}
    for i, world_from_cam in enumerate(poses):
        name = f"{i:05d}.png"
        cv2.imwrite(str(folder / name), render(tiles, K, np.linalg.inv(world_from_cam), SIZE))
        truth[name] = world_from_cam
    return K, truth


def build_walk(walk, images, K):
    """features.db, database.db (the keyframes' matches) and registered_model/ of one walk, as lmap build's
    features, matching, mapping and registration steps leave them; returns the keyframes."""
    walk.mkdir(parents=True, exist_ok=True)
    traversal = open_traversal(images)
    camera = from_opencv(K, None, traversal.width, traversal.height, source="test")
    names = traversal.names()
    keyframes = names[::2] + ([names[-1]] if (len(names) - 1) % 2 else [])
    log = walk / "log.txt"
    sfm.extract_features(walk / "features.db", traversal, camera, OPTIONS, log, progress=False)
    shutil.copy(walk / "features.db", walk / "database.db")
    sfm.match_walk(walk / "database.db", keyframes, OPTIONS, walk / "work", log, progress=False)
    model, report = sfm.reconstruct_walk(walk / "database.db", traversal, camera, walk, OPTIONS, log, progress=False,
                                         names=keyframes)
    assert report.registered == len(keyframes)
    shutil.copy(walk / "database.db", walk / "registration.db")  # the build's registration matches a scratch copy
    result = sfm.register_frames(walk / "registration.db", model, traversal, camera, keyframes, OPTIONS,
                                 sfm.RegistrationOptions(), walk / "work", log, progress=False)
    assert result.registered == len(names) - len(keyframes)
    (walk / "registration.db").unlink()
    sfm.write_model(model, walk / "registered_model")
    return keyframes


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    root = tmp_path_factory.mktemp("site")
    scenes = {"A": (walk_poses(FRAMES, step=STEP), 0), "B": (back_poses(FRAMES, BACK_START), 0),
              "C": (walk_poses(OTHER_FRAMES, step=STEP), 3)}
    parts, truth = {}, {}
    for label, (poses, room) in scenes.items():
        K, walk_truth = write_walk(root / label, poses, room)
        keyframes = build_walk(root / "walks" / label, root / label, K)
        truth.update({f"{label}/{name}": pose for name, pose in walk_truth.items()})
        parts[label] = dict(labels=[label], model=root / "walks" / label / "registered_model",
                            database=root / "walks" / label / "database.db", prefix=f"{label}/", keyframes=keyframes,
                            image_dir=root / label)
    return {"root": root, "parts": parts, "truth": truth}


def join(walks, labels, out, options=None):
    """site_database, match_across_walks and join_walks on the walks ``labels``, in that order."""
    parts = [sfm.SitePart(**walks["parts"][label]) for label in labels]
    options = options or sfm.SiteOptions()
    return join_parts(parts, out, options)


def join_parts(parts, out, options=None):
    options = options or sfm.SiteOptions()
    sfm.site_database(parts, out / "site.db")
    counts = sfm.match_across_walks(out / "site.db", parts, OPTIONS, options, out / "work", out / "log.txt", False)
    result = sfm.join_walks(parts, out / "site.db", OPTIONS, options, out / "work", out / "log.txt", False)
    return counts, result


@pytest.fixture(scope="module")
def joined(walks, tmp_path_factory):
    """The three walks joined, given as A, B, C and as C, B, A (with the folder of each join)."""
    joins = {}
    for order in ("ABC", "CBA"):
        out = tmp_path_factory.mktemp("join")
        joins[order] = (*join(walks, order, out), out)
    return joins


def test_forward_and_return_walks_join_and_another_room_stays_apart(walks, joined):
    counts, result, _ = joined["ABC"]
    walk = {w["label"]: w for w in result.walks}
    assert [c["labels"] for c in result.components] == [["A", "B"], ["C"]]
    assert [c["id"] for c in result.components] == [0, 1]
    assert walk["A"]["component"] == walk["B"]["component"] == 0 and walk["C"]["component"] == 1
    assert walk["A"]["joined"] and walk["B"]["joined"] and not walk["C"]["joined"]
    assert walk["B"]["reason"].startswith("joined to A: ") and "Sim3 inliers of" in walk["B"]["reason"]
    assert walk["C"]["reason"] == "no verified pair with another walk"
    # Every frame of A and B in the site model, none of C's.
    names = {image.name for image in result.reconstruction.images.values() if image.has_pose}
    assert names == {n for n in walks["truth"] if not n.startswith("C/")}
    assert walk["A"]["registered"] == walk["A"]["frames"] == FRAMES == walk["B"]["registered"]
    assert walk["C"]["frames"] == OTHER_FRAMES and walk["C"]["registered"] == 0
    # One camera per walk, site names.
    assert len(result.reconstruction.cameras) == 2
    assert {result.reconstruction.images[i].camera_id for i in result.reconstruction.reg_image_ids()} == {1, 2}
    # The cross-walk pairs: only between walks, verified only between A and B (the same room).
    assert counts["walk_pairs"]["A|B"]["verified_pairs"] > 0
    assert counts["walk_pairs"].get("A|C", {}).get("verified_pairs", 0) == 0
    assert counts["walk_pairs"].get("B|C", {}).get("verified_pairs", 0) == 0
    accepted = [b for b in result.bridges if b["accepted"]]
    assert [(b["walk"], b["to"]) for b in accepted] == [("B", "A")] and accepted[0]["inliers"] >= 20
    # Poses against the truth after one Sim3 (the room is in metres; the walks are 1.3 m long, 7 m apart).
    poses = sfm.world_from_cam_poses(result.reconstruction)
    error = trajectory_error(poses, {n: walks["truth"][n] for n in poses})
    assert error.rmse < 0.03, error
    # Cross-walk tracks: points seen from both walks after the merge.
    both = 0
    for point in result.reconstruction.points3D.values():
        seen = {result.reconstruction.images[e.image_id].name[0] for e in point.track.elements}
        both += seen == {"A", "B"}
    assert both >= 20
    assert result.reconstruction.compute_mean_reprojection_error() < 1.0


def test_the_order_the_walks_are_given_in_changes_nothing(joined):
    (counts1, first, _), (counts2, second, _) = joined["ABC"], joined["CBA"]
    # The same candidates, walks, components and poses. Each join matches across walks on its own, and COLMAP's
    # multi-threaded verification draws RANSAC samples per thread (which pairs a thread gets varies): the verified
    # matches, and so inlier counts and poses, agree up to that, not bit for bit.
    assert counts1["candidate_pairs"] == counts2["candidate_pairs"] and counts1["keyframes"] == counts2["keyframes"]
    def shape(join):
        return ([(w["label"], w["component"], w["joined"], w["registered"]) for w in join.walks],
                [(c["labels"], c["base"]) for c in join.components])
    assert shape(first) == shape(second)
    poses1, poses2 = sfm.world_from_cam_poses(first.reconstruction), sfm.world_from_cam_poses(second.reconstruction)
    assert sorted(poses1) == sorted(poses2)
    for name in poses1:
        np.testing.assert_allclose(poses1[name], poses2[name], atol=1e-3)


def test_a_walk_under_min_inliers_is_its_own_component_with_the_figures(walks, joined):
    """The same site database, a Sim3 bar no bridge reaches and no piecewise placement: three components, each walk
    with its best attempt."""
    _, _, out = joined["ABC"]
    parts = [sfm.SitePart(**walks["parts"][label]) for label in "ABC"]
    result = sfm.join_walks(parts, out / "site.db", OPTIONS, sfm.SiteOptions(min_inliers=100_000, place_unjoined=False),
                            out / "work2", None, False)
    walk = {w["label"]: w for w in result.walks}
    assert [c["labels"] for c in result.components] == [["A"], ["B"], ["C"]]  # ties on frames: smallest label first
    assert not any(w["joined"] for w in result.walks)
    assert re.fullmatch(r"\d+ Sim3 inliers of \d+ correspondences with B, under min_inliers 100000", walk["A"]["reason"])
    assert re.fullmatch(r"\d+ Sim3 inliers of \d+ correspondences with A, under min_inliers 100000", walk["B"]["reason"])
    assert walk["C"]["reason"] == "no verified pair with another walk"
    assert {image.name[0] for image in result.reconstruction.images.values()} == {"A"}
    assert walk["B"]["registered"] == walk["C"]["registered"] == 0


def test_a_walk_whose_model_does_not_join_is_placed_keyframe_by_keyframe(walks, joined):
    """The same Sim3 bar no bridge reaches: B's own model stays out, but its keyframes that see what A saw are
    placed one by one by PnP against A's model (each checked against B's frames placed before it), B is joined in
    component 0 with those frames, near the truth; C (another room) stays apart; A is joined to B."""
    _, _, out = joined["ABC"]
    parts = [sfm.SitePart(**walks["parts"][label]) for label in "ABC"]
    # The rendered walks' cross-walk pairs are weak (15-36 inliers: B sees the room from the other side), under
    # the 50 PnP inliers the first keyframe of a walk needs by default; 25 lets the first one in.
    result = sfm.join_walks(parts, out / "site.db", OPTIONS,
                            sfm.SiteOptions(min_inliers=100_000, pnp_min_inliers_unvouched=25), out / "work3", None,
                            False)
    walk = {w["label"]: w for w in result.walks}
    assert walk["B"]["joined"] and walk["B"]["component"] == 0 and walk["B"].get("piecewise")
    placed = [image.name for image in result.reconstruction.images.values() if image.has_pose and image.name[0] == "B"]
    assert walk["B"]["registered"] == len(placed) >= 2
    assert set(placed) <= {f"B/{name}" for name in walks["parts"]["B"]["keyframes"]}  # keyframes only, at the join
    assert re.fullmatch(r"\d+ keyframes placed one by one by PnP against the site model; its own model did not "
                        r"join: \d+ Sim3 inliers of \d+ correspondences with A, under min_inliers 100000",
                        walk["B"]["reason"])
    assert walk["A"]["joined"] and walk["A"]["reason"] == "B placed one by one against it"
    assert not walk["C"]["joined"] and walk["C"]["registered"] == 0
    assert [(c["id"], c["labels"]) for c in result.components] == [(0, ["A", "B"]), (1, ["C"])]
    assert walk["C"]["component"] == 1
    assert walk["A"]["frames"] == walk["A"]["registered"] == FRAMES  # A's own figures: B's frames are not A's
    # B's camera came into the model with its first frame; the placed frames are where they belong.
    assert len(result.reconstruction.cameras) == 2
    poses = sfm.world_from_cam_poses(result.reconstruction)
    error = trajectory_error(poses, {n: walks["truth"][n] for n in poses})
    assert error.rmse < 0.03, error


def test_extend_keeps_the_earlier_site_as_the_base_and_places_its_lost_keyframes(walks, tmp_path):
    """An earlier site holding walk B alone (its model and database in site names; its model lacks two of B's
    frames, as if B's own bridging had left them out), extended by walk A: one component whose base is the earlier
    site (not the smallest label), its frame kept, its model re-adjusted, and the lost keyframe registered."""
    b = walks["parts"]["B"]
    lost = ["00004.png", "00005.png"]  # a keyframe and the frame after it
    lossy = sfm.read_model(b["model"])
    for name in lost:
        lossy.deregister_frame(lossy.find_image_with_name(name).frame_id)
    sfm.write_model(lossy, tmp_path / "lossy")
    walk_b = sfm.SitePart(**{**b, "model": tmp_path / "lossy"})
    earlier = tmp_path / "earlier"
    sfm.site_database([walk_b], earlier / "site.db")  # a lone walk: nothing to match across walks
    alone = sfm.join_walks([walk_b], earlier / "site.db", OPTIONS, sfm.SiteOptions(), earlier / "work", None, False)
    assert alone.walks == [{"label": "B", "frames": FRAMES - 2, "registered": FRAMES - 2, "recovered": 0,
                            "component": 0, "joined": False, "reason": "only walk"}]
    sfm.write_model(alone.reconstruction, earlier / "model")
    old = sfm.SitePart(labels=["B"], model=earlier / "model", database=earlier / "site.db", prefix=None,
                       keyframes=["B/" + name for name in b["keyframes"]], image_dir=walks["root"], new=False)
    counts, result = join_parts([sfm.SitePart(**walks["parts"]["A"]), old], tmp_path / "extended")
    assert counts["walk_pairs"]["A|B"]["verified_pairs"] > 0
    assert result.components == [{"id": 0, "labels": ["A", "B"], "frames": 2 * FRAMES - 2, "base": "B"}]
    assert all(w["joined"] for w in result.walks)
    walk = {w["label"]: w for w in result.walks}
    assert walk["B"]["recovered"] == 1 and walk["B"]["registered"] == FRAMES - 1
    assert result.counts["recovered_keyframes"] == 1
    before, after = sfm.world_from_cam_poses(alone.reconstruction), sfm.world_from_cam_poses(result.reconstruction)
    assert "B/00004.png" in after and "B/00005.png" not in after  # a frame between keyframes: the registration's
    kept = sorted(before)[:2]  # the gauge: the base's first two frames
    for name in kept:
        np.testing.assert_array_equal(after[name], before[name])
    moved = [np.linalg.norm(after[n][:3, 3] - before[n][:3, 3]) for n in before]
    scale = np.linalg.norm(before[sorted(before)[-1]][:3, 3] - before[kept[0]][:3, 3])
    assert max(moved) < 0.02 * scale  # re-adjusted, in the earlier frame
    error = trajectory_error(after, {n: walks["truth"][n] for n in after})  # the placed keyframes too
    assert error.rmse < 0.03, error
    assert error.per_frame["B/00004.png"] < 0.05


def test_a_walks_frame_is_registered_into_the_site_model_by_its_own_neighbours(walks, joined, tmp_path):
    """What the build's site registration does after the join: a frame of walk B the site model lacks, registered by
    PnP against B's frames there and its matches triangulated, in a model that also holds walk A's frames (pycolmap's
    ObservationManager needs every model image in the correspondence graph)."""
    _, result, out = joined["ABC"]
    sfm.write_model(result.reconstruction, tmp_path / "site")
    model = sfm.read_model(tmp_path / "site")
    model.deregister_frame(model.find_image_with_name("B/00005.png").frame_id)
    shutil.copy(out / "site.db", tmp_path / "registration.db")
    names = [f"B/{i:05d}.png" for i in range(FRAMES)]
    traversal = SimpleNamespace(names=lambda: names, image_dir=walks["root"])
    registered = sfm.register_frames(tmp_path / "registration.db", model, traversal, None,
                                     [n for n in names if n != "B/00005.png"], OPTIONS, sfm.RegistrationOptions(),
                                     tmp_path / "work", None, progress=False)
    assert registered.registered == 1 and not registered.unregistered
    assert registered.triangulation["created_observations"] > 0  # its matches triangulated
    pose = sfm.world_from_cam_poses(model)["B/00005.png"]
    before = sfm.world_from_cam_poses(result.reconstruction)["B/00005.png"]
    assert np.linalg.norm(pose[:3, 3] - before[:3, 3]) < 0.02


def test_site_database_renames_reids_and_keeps_every_match(walks, tmp_path):
    parts = [sfm.SitePart(**walks["parts"][label]) for label in ("B", "A")]
    sfm.site_database(parts, tmp_path / "site.db")
    db = pycolmap.Database.open(tmp_path / "site.db")
    try:
        images = sorted(db.read_all_images(), key=lambda image: image.image_id)
        assert [image.name for image in images] == sorted(f"{w}/{i:05d}.png" for w in "AB" for i in range(FRAMES))
        assert [image.camera_id for image in images] == [1] * FRAMES + [2] * FRAMES
        assert db.num_cameras() == 2 and db.num_frames() == 2 * FRAMES
        site = {image.name: image.image_id for image in images}
        for part in parts:
            source = pycolmap.Database.open(part.database)
            try:
                names = {image.image_id: image.name for image in source.read_all_images()}
                for image_id, name in names.items():
                    np.testing.assert_array_equal(db.read_keypoints(site[part.prefix + name]),
                                                  source.read_keypoints(image_id))
                pair_ids, geometries = source.read_two_view_geometries()
                for pair_id, geometry in zip(pair_ids, geometries):
                    id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
                    # the same inlier matches, whichever way round the new ids put the pair
                    moved = np.asarray(db.read_two_view_geometry(site[part.prefix + names[id1]],
                                                                 site[part.prefix + names[id2]]).inlier_matches)
                    np.testing.assert_array_equal(moved, np.asarray(geometry.inlier_matches))
            finally:
                source.close()
    finally:
        db.close()
    with pytest.raises(LmapError, match="unique"):
        sfm.site_database([parts[0], parts[0]], tmp_path / "twice.db")


def test_cross_candidates_never_pair_a_walk_with_itself_or_two_old_parts():
    """Retrieval's choice alone: four keyframes per walk, every histogram alike."""
    from mapper.sfm.site import _cross_candidates
    import scipy.sparse

    parts = [sfm.SitePart(labels=["old1", "old2"], model=None, database=None, prefix=None, keyframes=[],
                          image_dir=None, new=False),
             sfm.SitePart(labels=["new"], model=None, database=None, prefix="new/", keyframes=[], image_dir=None)]
    entries = ([(f"old1/{i}", 0, "old1", i) for i in range(4)] + [(f"old2/{i}", 0, "old2", i) for i in range(4)]
               + [(f"new/{i}", 1, "new", i) for i in range(4)])
    histograms = scipy.sparse.csr_matrix(np.ones((12, 8)) / np.sqrt(8))
    found = _cross_candidates(histograms, entries, parts, k=3, nms=2, min_similarity=0.05, max_block_elements=50)
    walk = [e[2] for e in entries]
    assert found and all(walk[i] != walk[j] for i, j, _ in found)
    assert not any(walk[i].startswith("old") and walk[j].startswith("old") for i, j, _ in found)
    # an old keyframe gets new ones only, two positions apart (0 and 2: the earliest on a tie); a new one gets k
    assert [j for i, j, _ in found if i == 0] == [8, 10]
    assert [j for i, j, _ in found if i == 8] == [0, 2, 4]


def test_epipolar_agreement_rejects_a_wrong_pose():
    """The check a keyframe placed through another walk must pass against its own walk's verified matches."""
    from mapper.sfm.site import _epipolar_error

    rng = np.random.default_rng(0)
    camera = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 500.0, 320.0, 240.0], camera_id=1)
    points = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (200, 3))
    other_from_world = np.hstack([np.eye(3), np.zeros((3, 1))])
    angle = np.radians(10)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    this_from_world = np.hstack([rotation, [[-0.5], [0.05], [0.1]]])

    def project(cam_from_world):
        in_camera = points @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        return np.asarray(camera.img_from_cam(in_camera))

    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(camera)
    model.add_image_with_trivial_frame(pycolmap.Image(name="A/x.png", keypoints=project(other_from_world), camera_id=1,
                                                      image_id=1), pycolmap.Rigid3d(other_from_world))
    keypoints = project(this_from_world)
    matches = np.stack([np.arange(200), np.arange(200)], axis=1)
    other = model.images[1]
    assert _epipolar_error(this_from_world, other, camera, camera, keypoints, matches) < 1e-6
    wrong = this_from_world.copy()
    wrong[:, 3] += [0.4, 0.3, 0.0]  # 0.5 m off
    assert _epipolar_error(wrong, other, camera, camera, keypoints, matches) > 4.0
