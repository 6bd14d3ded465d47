"""Localization against a map built from the sample, with the frames it must find held out; bad inputs."""

from __future__ import annotations

import json
import shutil
import sqlite3

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mapper.cli import main
from mapper.localize import Localizer
from mapper.poses import read_pose_file

HELD_OUT = [f"{n:05d}.jpg" for n in range(5, 43, 5)]  # every 5th frame of the sample's first 40


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def sample_map(tmp_path_factory, sample_dir):
    """A map of frames 3-42 of the sample without the multiples of 5 (a TUM-style list selects them)."""
    root = tmp_path_factory.mktemp("localize")
    names = [f"{n:05d}.jpg" for n in range(3, 43) if n % 5]
    (root / "map_frames.txt").write_text("".join(f"{i} images/{name}\n" for i, name in enumerate(names)))
    shutil.copytree(sample_dir / "images", root / "images")
    result = run("build", root / "map_frames.txt", "--calibration", sample_dir / "K.txt", "--align-to",
                 sample_dir / "poses.txt", "-o", root / "out", "--quiet")
    assert result.exit_code == 0, result.output
    return root


def test_held_out_frames_are_localized_accurately(sample_map, sample_dir):
    queries = [sample_dir / "images" / name for name in HELD_OUT]
    results_path = sample_map / "results.jsonl"
    result = run("localize", sample_map / "out" / "map.lmap", *queries, "-o", results_path, "--quiet")
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in results_path.read_text().splitlines()]
    assert [r["image"] for r in records] == HELD_OUT
    truth = read_pose_file(sample_dir / "poses.txt")
    localized = [r for r in records if r["localized"]]
    assert len(localized) >= 6, [r["reason"] for r in records]
    for r in localized:
        world_from_cam = np.array(r["world_from_cam"]).reshape(4, 4)
        assert np.linalg.norm(world_from_cam[:3, 3] - truth[r["image"]][:3, 3]) < 0.25, r
        assert r["landmarks"] and r["nearest_keyframe"] and r["inliers"] >= 20 and r["reason"] is None
        assert r["walk"] == "map_frames"  # the label of its nearest keyframe's walk (one walk: the list's name)
    for r in records:
        if not r["localized"]:
            assert r["world_from_cam"] is None and r["reason"]  # a failure says why, never a guessed pose
    evaluation = run("evaluate", results_path, "--gt", sample_dir / "poses.txt", "--json")
    assert evaluation.exit_code == 0, evaluation.output
    figures = json.loads(evaluation.output)
    assert figures["queries"] == len(HELD_OUT) and figures["gross_errors"] == 0
    assert set(figures["recall"]) == {"0.05m/5deg", "0.1m/5deg", "0.25m/5deg", "0.5m/10deg"}
    assert figures["recall"]["0.25m/5deg"] == pytest.approx(len(localized) / len(HELD_OUT))


def test_full_point_map_baseline_has_the_same_output(sample_map, sample_dir):
    results_path = sample_map / "results-full.jsonl"
    result = run("localize", sample_map / "out" / "map.lmap", sample_dir / "images" / HELD_OUT[2],
                 "-o", results_path, "--against", "full", "--quiet")
    assert result.exit_code == 0, result.output
    record = json.loads(results_path.read_text())
    assert record["localized"] and record["landmarks"] == [] and len(record["world_from_cam"]) == 16
    assert record["walk"] == "map_frames"  # the walk of its nearest keyframe, from the map beside the model
    guided = run("localize", sample_map / "out" / "map.lmap", sample_dir / "images" / HELD_OUT[2],
                 "-o", results_path, "--against", "full", "--guided", "--quiet")
    assert guided.exit_code == 0, guided.output
    # A query the first pass localizes is not changed by guided matching (FLANN's random trees: within 1 cm).
    assert np.allclose(json.loads(results_path.read_text())["world_from_cam"], record["world_from_cam"], atol=0.01)


def test_bad_queries_fail_alone_with_their_reason(sample_map, sample_dir, tmp_path):
    good = sample_dir / "images" / HELD_OUT[1]
    image = cv2.imread(str(good))
    cv2.imwrite(str(tmp_path / "small.png"), cv2.resize(image, (270, 180)))
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros_like(image))
    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    results_path = tmp_path / "results.jsonl"
    result = run("localize", sample_map / "out" / "map.lmap", tmp_path / "small.png", tmp_path / "black.png",
                 tmp_path / "broken.jpg", good, "-o", results_path, "--quiet")
    assert result.exit_code == 0, result.output
    records = {r["image"]: r for r in map(json.loads, results_path.read_text().splitlines())}
    assert "270x180 but the camera is 540x360" in records["small.png"]["reason"]
    assert "blank image" in records["black.png"]["reason"]
    assert "cannot read" in records["broken.jpg"]["reason"]
    assert not any(records[n]["localized"] for n in ("small.png", "black.png", "broken.jpg"))
    assert records[good.name]["localized"]  # the other queries are still processed
    again = run("localize", sample_map / "out" / "map.lmap", good, "-o", results_path, "--quiet")
    assert again.exit_code == 0, again.output  # lmap's own results file is replaced


def test_results_never_overwrite_a_file_lmap_did_not_write(sample_map, sample_dir, tmp_path):
    notes = tmp_path / "notes.jsonl"
    notes.write_text('{"mine": 1}\n')
    result = run("localize", sample_map / "out" / "map.lmap", sample_dir / "images" / HELD_OUT[1], "-o", notes,
                 "--quiet")
    assert result.exit_code == 1 and result.output.startswith(f"error: {notes} exists and is not a results file")
    assert notes.read_text() == '{"mine": 1}\n'


def test_missing_or_wrong_version_map(sample_map, sample_dir, tmp_path):
    query = sample_dir / "images" / HELD_OUT[0]
    missing = run("localize", tmp_path / "nope.lmap", query, "-o", tmp_path / "r.jsonl")
    assert missing.exit_code == 2  # click: the path does not exist
    future = tmp_path / "future.lmap"
    shutil.copy(sample_map / "out" / "map.lmap", future)
    with sqlite3.connect(future) as db:
        db.execute("UPDATE meta SET value = '2.0' WHERE key = 'schema_version'")
        db.execute("PRAGMA user_version = 2000")
    result = run("localize", future, query, "-o", tmp_path / "r.jsonl")
    assert result.exit_code == 1 and result.output.startswith("error: ") and "2.0" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "r.jsonl").exists()
    truncated = tmp_path / "truncated.lmap"
    truncated.write_bytes((sample_map / "out" / "map.lmap").read_bytes()[:5000])
    result = run("localize", truncated, query, "-o", tmp_path / "r.jsonl")
    assert result.exit_code == 1 and result.output.startswith("error: ")


def test_python_api(sample_map, sample_dir):
    localizer = Localizer.from_map(sample_map / "out" / "map.lmap")
    image = cv2.imread(str(sample_dir / "images" / HELD_OUT[3]), cv2.IMREAD_GRAYSCALE)
    result = localizer.localize(image, name=HELD_OUT[3])
    assert result.localized and result.world_from_cam.shape == (4, 4) and result.time_ms > 0
    noise = np.random.default_rng(0).integers(0, 256, image.shape, dtype=np.uint8)  # textured, but no place
    lost = localizer.localize(noise, name="noise")
    assert not lost.localized and lost.world_from_cam is None and lost.reason


def test_a_pose_at_a_height_the_walk_never_had_is_refused(sample_map, sample_dir):
    localizer = Localizer.from_map(sample_map / "out" / "map.lmap")
    ground = localizer.ground
    assert ground is not None, "the sample's map holds the floor as its ground landmark"
    heights = ground.keyframe_heights
    assert 1.2 < np.median(heights) < 2.0  # a head-mounted camera, metres above the floor
    image = cv2.imread(str(sample_dir / "images" / HELD_OUT[3]), cv2.IMREAD_GRAYSCALE)
    result = localizer.localize(image, name=HELD_OUT[3])
    assert result.localized
    assert ground.implausible(result.world_from_cam, localizer.options.height_tolerance) is None
    lowered = result.world_from_cam.copy()
    lowered[:3, 3] -= 0.8 * ground.normal  # the mirrored solution seen on hololens-000 "return"
    assert "above the ground" in ground.implausible(lowered, localizer.options.height_tolerance)
    # The same query against a map whose walk was a metre higher: the right pose is now an implausible one.
    ground.keyframe_heights = heights + 1.0
    refused = localizer.localize(image, name=HELD_OUT[3])
    assert not refused.localized and refused.world_from_cam is None and "above the ground" in refused.reason


def look_alike_scene(seed: int = 0):
    """A localizer over 200 points seen by a known camera, 185 of which have a look-alike point behind it
    (the same descriptor, as a repeated texture elsewhere in the site gives), and that camera's query features.

    Query feature extraction is replaced by the points' true projections and descriptors: this checks the
    matching logic, not SIFT."""
    from landmarks.types import MapCamera
    from mapper import sfm

    rng = np.random.default_rng(seed)
    camera = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360,
                       params=np.array([400.0, 400.0, 270.0, 180.0]))
    points_cam = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1.2, 1.2, 200), rng.uniform(3, 8, 200)])
    cam_from_world = np.hstack([np.eye(3), [[0.3], [-0.1], [0.5]]])
    world_from_cam = np.linalg.inv(np.vstack([cam_from_world, [0, 0, 0, 1]]))
    points = points_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    descriptors = rng.integers(0, 60, (200, 128)).astype(np.uint8)
    behind = points_cam[:185] * [1, 1, -1] @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    copies = np.clip(descriptors[:185].astype(int) + rng.integers(-1, 2, (185, 128)), 0, 255).astype(np.uint8)
    xyz = np.vstack([points, behind])
    localizer = Localizer(point_xyz=xyz, descriptors=np.vstack([descriptors, copies]),
                          descriptor_point=np.arange(len(xyz)), point_landmark=None, keyframes=[], camera=camera)
    query_xy = sfm.project_to_image(points_cam, camera) + rng.normal(0, 0.3, (200, 2))
    query_descriptors = np.clip(descriptors.astype(int) + rng.integers(-3, 4, (200, 128)), 0, 255).astype(np.uint8)
    # The same features at every SIFT pass (query_scales), in the full image's pixels as query_features gives.
    localizer.query_features = lambda gray, scale=1.0: (query_xy, query_descriptors)
    image = rng.integers(0, 256, (360, 540), dtype=np.uint8)
    return localizer, image, world_from_cam


def test_guided_matching_recovers_the_matches_a_look_alike_vetoed():
    localizer, image, world_from_cam = look_alike_scene()
    localizer.options.guided_radius_px = 0.0
    plain = localizer.localize(image, "q")
    # Only the 15 points without a look-alike pass the global ratio test: too few for a pose.
    assert not plain.localized and plain.matches == 15 and "too few matches" in plain.reason
    localizer.options.guided_radius_px = 8.0
    guided = localizer.localize(image, "q")
    assert guided.localized, guided.reason
    assert guided.inliers >= 190  # the first pose's projections found the vetoed points' features
    assert np.linalg.norm(guided.world_from_cam[:3, 3] - world_from_cam[:3, 3]) < 0.05
    # Not one look-alike behind the camera was matched: they are not in the image under the first pose.
    assert guided.matches <= 200


def test_guided_matching_cannot_rescue_a_pose_the_checks_refuse():
    from mapper.localize import GroundReference

    localizer, image, world_from_cam = look_alike_scene()
    # A floor under keyframes that were all 5 m higher than this camera: its right pose is implausible there.
    floor = world_from_cam[:3, 3] - [0.0, 1.5, 0.0]
    localizer.ground = GroundReference(landmark_id=0, point=floor, normal=np.array([0.0, 1.0, 0.0]),
                                       keyframe_heights=np.array([6.4, 6.5, 6.6]))
    result = localizer.localize(image, "q")
    assert not result.localized and result.world_from_cam is None and result.inliers >= 190
    assert result.reason.startswith("after guided matching: camera would be 1.50 above the ground")


def test_a_query_box_resembles_the_landmark_whose_patch_it_shows(sample_map, sample_dir):
    """The paper's patch test (HSV-histogram intersection + NCC) recognises a landmark from a query's box."""
    from landmarks.patches import crop
    from export.topomap import read_map

    landmark_map = read_map(sample_map / "out" / "map.lmap")
    localizer = Localizer.from_landmark_map(landmark_map)
    assert set(localizer.landmark_patches) == {p.landmark_id for p in landmark_map.patches}
    keyframes = {k.keyframe_id: k for k in landmark_map.keyframes}
    for patch in landmark_map.patches[:5]:
        name = keyframes[patch.keyframe_id].name
        image = cv2.imread(str(sample_map / name), cv2.IMREAD_COLOR)  # names as the frame list gave them
        assert image is not None, name
        assert patch.landmark_id in localizer._landmarks_resembling(crop(image, patch.box))
    flat = np.full((40, 60, 3), 128, dtype=np.uint8)  # no texture: NCC 0 with every patch
    assert localizer._landmarks_resembling(flat) == []


# ------------------------------------------------------------------------ a camera at another height (issue 12)

def test_the_height_check_moves_by_the_height_offset():
    from mapper.localize import GroundReference

    ground = GroundReference(landmark_id=0, point=np.zeros(3), normal=np.array([0.0, 1.0, 0.0]),
                             keyframe_heights=np.array([1.55, 1.60, 1.70]))  # a person's head-mounted camera
    robot = np.eye(4)
    robot[1, 3] = 0.50  # a robot's camera, 0.5 m above the floor
    assert "camera would be 0.50 above the ground" in ground.implausible(robot, 0.15)
    assert ground.implausible(robot, 0.15, offset=-1.1) is None  # 0.45-0.60 expected, +-0.24
    assert "height offset -0.30" in ground.implausible(robot, 0.15, offset=-0.3)  # 1.25-1.40 expected
    person = np.eye(4)
    person[1, 3] = 1.62
    assert ground.implausible(person, 0.15) is None
    assert "expected 0.45-0.60" in ground.implausible(person, 0.15, offset=-1.1)  # the offset is not a widening


def lifted_map(source, target, lift: float):
    """A copy of the map whose keyframes (the survey camera) sit ``lift`` higher above its ground: the sample's
    own frames are then queries from a camera ``lift`` lower than the survey's, with unchanged true poses."""
    shutil.copy(source, target)
    normal = Localizer.from_map(source).ground.normal
    with sqlite3.connect(target) as db:
        for keyframe_id, blob in db.execute("SELECT keyframe_id, world_from_cam FROM keyframes").fetchall():
            pose = np.frombuffer(blob, dtype="<f8").reshape(4, 4).copy()
            pose[:3, 3] += lift * normal
            db.execute("UPDATE keyframes SET world_from_cam = ? WHERE keyframe_id = ?",
                       (pose.astype("<f8").tobytes(), keyframe_id))
    return target


def test_a_camera_lower_than_the_survey_is_localized_with_its_height_offset(sample_map, sample_dir, tmp_path):
    lifted = lifted_map(sample_map / "out" / "map.lmap", tmp_path / "lifted.lmap", 1.0)
    query = sample_dir / "images" / HELD_OUT[3]
    truth = read_pose_file(sample_dir / "poses.txt")[query.name]

    def localize(*flags):
        results = tmp_path / "r.jsonl"
        result = run("localize", lifted, query, "-o", results, "--quiet", *flags)
        assert result.exit_code == 0, result.output
        return json.loads(results.read_text())

    refused = localize()  # by default the survey's height is expected: the right pose is refused
    assert not refused["localized"] and refused["world_from_cam"] is None
    assert "above the ground" in refused["reason"] and "--height-offset" in refused["reason"]
    assert not localize("--height-offset", "1.0")["localized"]  # the wrong sign: 2 m lower than expected
    for flags in (("--height-offset", "-1.0"), ("--no-height-check",)):
        record = localize(*flags)
        assert record["localized"], (flags, record["reason"])
        world_from_cam = np.array(record["world_from_cam"]).reshape(4, 4)
        assert np.linalg.norm(world_from_cam[:3, 3] - truth[:3, 3]) < 0.25, flags


def test_a_height_offset_on_an_unscaled_map_is_refused(sample_map, sample_dir, tmp_path):
    from mapper.errors import InputError
    from mapper.localize import LocalizeOptions

    unscaled = tmp_path / "unscaled.lmap"
    shutil.copy(sample_map / "out" / "map.lmap", unscaled)
    with sqlite3.connect(unscaled) as db:
        db.execute("UPDATE meta SET value = 'unscaled' WHERE key = 'units'")
    query = sample_dir / "images" / HELD_OUT[3]
    result = run("localize", unscaled, query, "-o", tmp_path / "r.jsonl", "--height-offset", "-1.1", "--quiet")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --height-offset -1.1 needs a metric map"), lines
    assert "unscaled" in lines[0] and "--no-height-check" in lines[0]
    assert not (tmp_path / "r.jsonl").exists()
    with pytest.raises(InputError, match="needs a metric map"):
        Localizer.from_map(unscaled, LocalizeOptions(height_offset=-1.1))
    # No offset, or no height check at all, is fine on an unscaled map.
    assert run("localize", unscaled, query, "-o", tmp_path / "r.jsonl", "--no-height-check",
               "--quiet").exit_code == 0
    # Not a number, and an offset for the point map (which has no height check): refused.
    with pytest.raises(InputError, match="height offset nan"):
        Localizer.from_map(sample_map / "out" / "map.lmap", LocalizeOptions(height_offset=float("nan")))
    full = run("localize", sample_map / "out" / "map.lmap", query, "-o", tmp_path / "r.jsonl", "--against", "full",
               "--height-offset", "-1.1")
    assert full.exit_code == 2 and "--against full has none" in full.output


def test_query_scales_from_the_command_line(sample_map, sample_dir, tmp_path):
    query, results_path = sample_dir / "images" / HELD_OUT[2], tmp_path / "results.jsonl"
    result = run("localize", sample_map / "out" / "map.lmap", query, "-o", results_path, "--query-scales", "1.0",
                 "--quiet")
    assert result.exit_code == 0, result.output
    assert json.loads(results_path.read_text())["localized"]
    bad = run("localize", sample_map / "out" / "map.lmap", query, "-o", results_path, "--query-scales", "0.6,x")
    assert bad.exit_code == 2 and "--query-scales" in bad.output
    out_of_range = run("localize", sample_map / "out" / "map.lmap", query, "-o", results_path, "--query-scales", "0")
    assert out_of_range.exit_code == 1 and "error: query scales 0.0: give one or more factors" in out_of_range.output


def test_the_in_front_check_judges_landmarks_but_not_a_ground_that_runs_behind_the_camera():
    """A poster behind the camera refuses the pose; a ground that spans the walk, half of it behind a camera past
    its middle (kitti00's road), does not (the height check judges the camera against the ground)."""
    from landmarks.types import MapCamera
    from mapper.localize import GroundReference

    camera = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360,
                       params=np.array([400.0, 400.0, 270.0, 180.0]))
    road = np.column_stack([np.zeros(60), np.full(60, 1.5), np.linspace(-40, 10, 60)])  # y down: 1.5 m below
    poster = np.column_stack([np.linspace(-1, 1, 20), np.zeros(20), np.full(20, -5.0)])  # 5 m behind
    xyz = np.vstack([road, poster])
    landmark = np.array([7] * 60 + [3] * 20)
    localizer = Localizer(point_xyz=xyz, descriptors=np.zeros((80, 128), np.uint8), descriptor_point=np.arange(80),
                          point_landmark=landmark, keyframes=[], camera=camera)
    cam_from_world = np.eye(4)  # the camera at the origin looking along +z: most of the road is behind it
    assert localizer._landmarks_inconsistent([7], cam_from_world) == "landmark 7 would be behind the camera"
    localizer.ground = GroundReference(landmark_id=7, point=np.array([0.0, 1.5, 0.0]),
                                       normal=np.array([0.0, -1.0, 0.0]), keyframe_heights=np.array([1.5]))
    assert localizer._landmarks_inconsistent([7], cam_from_world) is None
    assert localizer._landmarks_inconsistent([7, 3], cam_from_world) == "landmark 3 would be behind the camera"


def test_a_lone_landmark_may_be_farther_only_where_the_height_check_guards_the_pose():
    """One landmark seen from 1.4 x the farthest keyframe that saw it: too far for the lone-landmark rule on its
    own (1.25 x), trusted where the height check has judged the pose (1.5 x), and not with that check off."""
    from landmarks.types import MapCamera
    from mapper.localize import GroundReference, LocalizeOptions

    camera = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360,
                       params=np.array([400.0, 400.0, 270.0, 180.0]))
    localizer = Localizer(point_xyz=np.zeros((2, 3)), descriptors=np.zeros((2, 128), np.uint8),
                          descriptor_point=np.arange(2), point_landmark=np.array([3, 3]), keyframes=[], camera=camera,
                          landmark_range={3: (np.zeros(3), 2.0)})
    world_from_cam = np.eye(4)
    world_from_cam[:3, 3] = [0.0, 0.0, -2.8]  # 1.4 x the 2 m the map saw landmark 3 from
    assert not localizer._within_seen_range(3, world_from_cam)
    localizer.ground = GroundReference(landmark_id=7, point=np.array([0.0, 1.5, 0.0]),
                                       normal=np.array([0.0, -1.0, 0.0]), keyframe_heights=np.array([1.5]))
    assert localizer._within_seen_range(3, world_from_cam)
    localizer.options = LocalizeOptions(height_check=False)
    assert not localizer._within_seen_range(3, world_from_cam)
    world_from_cam[:3, 3] = [0.0, 0.0, -2.4]  # 1.2 x: within the rule's own range either way
    assert localizer._within_seen_range(3, world_from_cam)
