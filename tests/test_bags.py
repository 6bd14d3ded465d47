"""ROS bags as input: bags the tests write with rosbags' own writers (ROS 1, ROS 2 sqlite3, ROS 2 MCAP)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mapper.bags import TimeRange, is_bag, pose_priors
from mapper.camera import resolve_camera
from mapper.cli import main
from mapper.errors import InputError
from mapper.localize import query_images
from mapper.traversal import FrameRange, TraversalOptions, open_traversal
from tests.bagfiles import BagSpec, write_bag
from tests.test_bad_inputs import assert_one_error

T0 = 1_700_000_000_000_000_000
STEP = 100_000_000  # 10 Hz


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def sample_frames(sample_dir: Path, count: int) -> list[Path]:
    return sorted((sample_dir / "images").iterdir())[:count]


def noise_images(count: int, size=(64, 48), seed=0) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(T0 + i * STEP, rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)) for i in range(count)]


def bag_path(tmp_path: Path, storage: str, name: str = "walk") -> Path:
    return tmp_path / (f"{name}.bag" if storage == "ros1" else f"{name}-{storage}")


def k_info(width=540, height=360, model="plumb_bob", D=(0.0,) * 5):
    return {"K": np.array([[495.5, 0, 269.5], [0, 495.4, 169.2], [0, 0, 1]]), "D": list(D), "model": model,
            "width": width, "height": height}


def stem(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


# ----------------------------------------------------------------------------------------- formats

@pytest.mark.parametrize("storage,compressed,storage_file", [
    ("ros1", False, False), ("sqlite3", True, False), ("mcap", True, False), ("sqlite3", False, True),
    ("mcap", False, True)])
def test_detect_reads_every_storage(tmp_path, sample_dir, storage, compressed, storage_file):
    """`lmap detect BAG` on each storage (a ROS 2 bag as its folder and as its storage file alone), raw and
    compressed images: frames named SEC.NANOSEC from the header stamp, in stamp order, the pixels unchanged."""
    paths = sample_frames(sample_dir, 4)
    images = [(T0 + i * STEP + 7, p.read_bytes() if compressed else cv2.imread(str(p))) for i, p in enumerate(paths)]
    bag = write_bag(bag_path(tmp_path, storage), BagSpec(storage=storage, images=images, compressed=compressed))
    if storage_file:
        bag = next(bag.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    result = run("detect", bag, "-o", tmp_path / "out", "--quiet")
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in (tmp_path / "out" / "detections.jsonl").read_text().splitlines()]
    suffix = ".jpg" if compressed else ".png"
    assert [r["frame"] for r in records] == [f"{stem(ns)}{suffix}" for ns, _ in images]
    assert records[1]["frame"] == "1700000000.100000007" + suffix  # nine-digit nanoseconds
    traversal = open_traversal(bag, frames_dir=tmp_path / "frames")
    assert traversal.kind == "bag" and (traversal.width, traversal.height) == (540, 360)
    assert [f.timestamp for f in traversal.frames] == pytest.approx([ns / 1e9 for ns, _ in images], abs=1e-6)
    for frame, path in zip(traversal.frames, paths):
        if compressed:  # the JPEG's own bytes, never re-encoded
            assert traversal.path(frame).read_bytes() == path.read_bytes()
        else:
            assert np.array_equal(traversal.read(frame), cv2.imread(str(path)))


@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8", "rgba8", "bgra8", "mono16", "bayer_rggb8"])
def test_raw_encodings(tmp_path, encoding):
    images = noise_images(2)
    bag = write_bag(tmp_path / "enc.bag", BagSpec(storage="ros1", images=images, encoding=encoding))
    traversal = open_traversal(bag, frames_dir=tmp_path / "frames")
    got = cv2.imread(str(traversal.path(traversal.frames[0])), cv2.IMREAD_UNCHANGED)
    source = images[0][1]
    if encoding in ("mono8", "mono16"):
        assert np.array_equal(got, cv2.cvtColor(source, cv2.COLOR_BGR2GRAY))
    elif encoding == "bayer_rggb8":  # demosaiced: the colour of a flat patch comes back in the right channels
        flat = np.zeros_like(source)
        flat[:] = (30, 120, 220)  # B, G, R
        bag = write_bag(tmp_path / "flat.bag", BagSpec(storage="ros1", images=[(T0, flat)], encoding=encoding))
        back = open_traversal(bag, frames_dir=tmp_path / "flat").read(open_traversal(
            bag, frames_dir=tmp_path / "flat").frames[0])
        assert np.abs(back[8:-8, 8:-8].astype(int) - (30, 120, 220)).max() <= 2
    else:
        assert np.array_equal(got, source)


def test_png_compressed_and_ros2_folder_is_never_an_image_folder(tmp_path):
    images = [(ns, cv2.imencode(".png", image)[1].tobytes()) for ns, image in noise_images(3)]
    bag = write_bag(tmp_path / "walk-mcap", BagSpec(storage="mcap", images=images, compressed=True))
    (bag / "stray.png").write_bytes(images[0][1])  # an image file inside the bag folder: still a bag
    assert is_bag(bag) and is_bag(next(bag.glob("*.mcap")))
    traversal = open_traversal(bag, frames_dir=tmp_path / "frames")
    assert traversal.kind == "bag" and traversal.names() == [f"{stem(ns)}.png" for ns, _ in images]


def test_selection_time_frames_every_max(tmp_path):
    bag = write_bag(tmp_path / "sel.bag", BagSpec(storage="ros1", images=noise_images(20)))

    def names(**kw):
        return [f.source_index for f in open_traversal(bag, TraversalOptions(**kw), frames_dir=tmp_path / "f").frames]

    assert names(every=3) == [0, 3, 6, 9, 12, 15, 18]
    assert names(frames=FrameRange(2, 12), every=4) == [2, 6, 10]
    assert names(every=2, max_frames=3) == [0, 2, 4]
    time_sel = open_traversal(bag, TraversalOptions(time=TimeRange.parse("0.5:1.2"), every=2),
                              frames_dir=tmp_path / "t").frames
    assert [f.name for f in time_sel] == [f"{stem(T0 + i * STEP)}.png" for i in (5, 7, 9, 11)]
    with pytest.raises(InputError, match="keeps none"):
        open_traversal(bag, TraversalOptions(time=TimeRange.parse("50:")), frames_dir=tmp_path / "n")
    for text in ("5", "3:1", "-1:2", "a:b"):
        with pytest.raises(InputError, match="--time"):
            TimeRange.parse(text)


def test_several_topics_choose_with_topic_and_localize_lists_bag_frames(tmp_path):
    bag = write_bag(tmp_path / "two.bag", BagSpec(storage="ros1", images=noise_images(3),
                                                  extra_image_topics=["/right/image_raw"]))
    traversal = open_traversal(bag, TraversalOptions(topic="/right/image_raw"), frames_dir=tmp_path / "f")
    assert traversal.bag.topic == "/right/image_raw" and len(traversal.frames) == 3
    queries = query_images([str(bag)], tmp_path / "q", topic="/cam/image_raw")
    assert [name for name, _ in queries] == [f"{stem(T0 + i * STEP)}.png" for i in range(3)]
    assert all(path.is_file() for _, path in queries)


# ----------------------------------------------------------------------------------------- calibration

@pytest.mark.parametrize("model,D,colmap", [
    ("plumb_bob", [0.0] * 5, "PINHOLE"), ("plumb_bob", [-0.1, 0.01, 0.001, -0.002, 0.0], "OPENCV"),
    ("rational_polynomial", [-0.1, 0.01, 0.001, -0.002, 0.003, 0.1, 0.02, 0.001], "FULL_OPENCV"),
    ("equidistant", [0.01, -0.02, 0.003, -0.001], "OPENCV_FISHEYE")])
def test_camera_info_is_the_calibration(tmp_path, model, D, colmap):
    images = noise_images(2, size=(540, 360))
    bag = write_bag(tmp_path / "cal-sqlite3", BagSpec(storage="sqlite3", images=images,
                                                      camera_info=k_info(model=model, D=D)))
    traversal = open_traversal(bag, frames_dir=tmp_path / "f")
    camera = resolve_camera(None, None, traversal.width, traversal.height, traversal.carried_camera)
    assert camera.model == colmap and camera.calibrated and camera.source.endswith(":/cam/camera_info")
    assert camera.params[:4] == pytest.approx((495.5, 495.4, 270.0, 169.7))  # ROS principal point + 0.5
    assert camera.params[4:] == pytest.approx(D[:len(camera.params) - 4])
    given = resolve_camera(None, "PINHOLE 540 360 400,400,270,180", 540, 360, traversal.carried_camera)
    assert given.source == "--camera"  # an explicit calibration wins over the bag's


# ----------------------------------------------------------------------------------------- pose priors

def walk_poses(count: int) -> list[np.ndarray]:
    """world_from_cam of a camera moving along a curve and turning (known exactly)."""
    poses = []
    for i in range(count):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("zyx", [0.05 * i, 0.02 * i, 0.01]).as_matrix()
        pose[:3, 3] = [0.3 * i, 0.1 * i * i / count, 0.02 * i]
        poses.append(pose)
    return poses


def mount() -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    matrix[:3, 3] = [0.2, 0.0, 0.5]
    return matrix


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_odometry_with_tf_static_mount_gives_camera_poses(tmp_path, storage):
    """Odometry of base_link at 5 Hz with the camera mounting in /tf_static: the priors at the 10 Hz frames are
    the camera poses (odometry samples at even frames, slerp/linear half-way on a pose whose motion is
    linear in between)."""
    count = 9
    cams = walk_poses(count)
    odom = [(T0 + i * STEP, cams[i] @ np.linalg.inv(mount())) for i in range(0, count, 2)]
    bag = write_bag(bag_path(tmp_path, storage), BagSpec(storage=storage, images=noise_images(count), odometry=odom,
                                                         tf_static=[("base_link", "camera_optical", mount())]))
    traversal = open_traversal(bag, frames_dir=tmp_path / "f")
    priors = pose_priors(traversal.bag, "/odom")
    assert priors.mounting == "/tf_static base_link -> camera_optical"
    assert sorted(priors.poses) == traversal.names()
    for frame in traversal.frames[::2]:
        assert np.allclose(priors.poses[frame.name], cams[frame.source_index], atol=1e-9)
    base_mid = odom[1][1].copy()  # half-way between samples 0 and 1: interpolated, then mounted
    rot = Rotation.from_matrix([odom[0][1][:3, :3], odom[1][1][:3, :3]])
    from scipy.spatial.transform import Slerp

    base_mid[:3, :3] = Slerp([0, 1], rot)(0.5).as_matrix()
    base_mid[:3, 3] = (odom[0][1][:3, 3] + odom[1][1][:3, 3]) / 2
    assert np.allclose(priors.poses[traversal.frames[1].name], base_mid @ mount(), atol=1e-9)


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_tf_chain_to_a_named_frame(tmp_path, storage):
    """``/tf:base_link``: map -> odom (static) -> base_link (/tf at 5 Hz) -> camera_optical (static) gives the
    camera poses; a frame /tf never names is refused with the frames it has."""
    count = 9
    cams = walk_poses(count)
    map_from_odom = np.eye(4)
    map_from_odom[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    map_from_odom[:3, 3] = [5.0, -2.0, 0.0]
    tf = [(T0 + i * STEP, "odom", "base_link", np.linalg.inv(map_from_odom) @ cams[i] @ np.linalg.inv(mount()))
          for i in range(0, count, 2)]
    bag = write_bag(bag_path(tmp_path, storage), BagSpec(
        storage=storage, images=noise_images(count), tf=tf,
        tf_static=[("base_link", "camera_optical", mount()), ("map", "odom", map_from_odom)]))
    traversal = open_traversal(bag, frames_dir=tmp_path / "f")
    priors = pose_priors(traversal.bag, "/tf:base_link")
    assert priors.mounting == "/tf_static base_link -> camera_optical" and priors.source.startswith("/tf map")
    for frame in traversal.frames[::2]:
        assert np.allclose(priors.poses[frame.name], cams[frame.source_index], atol=1e-9)
    camera = pose_priors(traversal.bag, "/tf:camera_optical")  # the camera frame itself: no mounting on top
    assert np.allclose(camera.poses[traversal.frames[4].name], cams[4], atol=1e-9)
    with pytest.raises(InputError, match="no /tf or /tf_static transform has child frame gripper"):
        pose_priors(traversal.bag, "/tf:gripper")


def test_pose_stamped_without_mount_is_the_camera_pose_or_takes_camera_mount(tmp_path):
    count = 5
    cams = walk_poses(count)
    odom = [(T0 + i * STEP, cams[i]) for i in range(count)]
    bag = write_bag(tmp_path / "ps.bag", BagSpec(storage="ros1", images=noise_images(count + 2), odometry=odom,
                                                 odometry_topic="/pose", pose_stamped=True))
    traversal = open_traversal(bag, frames_dir=tmp_path / "f")
    priors = pose_priors(traversal.bag, "/pose")
    assert priors.mounting == "none" and "taken as the camera's own pose" in priors.source
    assert len(priors.poses) == count  # the last two frames are after the last pose: no prior, no extrapolation
    assert np.allclose(priors.poses[traversal.frames[3].name], cams[3], atol=1e-9)
    mounted = pose_priors(traversal.bag, "/pose", mount())
    assert np.allclose(mounted.poses[traversal.frames[3].name], cams[3] @ mount(), atol=1e-9)
    with pytest.raises(InputError, match="sensor_msgs/msg/Image"):
        pose_priors(traversal.bag, "/cam/image_raw")


# ----------------------------------------------------------------------------------------- bad bags

def test_bad_bags_one_error_line(tmp_path):
    good = write_bag(tmp_path / "good.bag", BagSpec(storage="ros1", images=noise_images(6)))
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[:good.stat().st_size // 2])
    assert_one_error(run("detect", cut, "-o", tmp_path / "o1"), "cut.bag", "cannot read it")

    assert_one_error(run("detect", write_odometry_only(tmp_path / "odom.bag"), "-o", tmp_path / "o2"),
                     "holds no image topic", "/odom (nav_msgs/msg/Odometry, 3 messages)")

    two = write_bag(tmp_path / "two.bag", BagSpec(storage="ros1", images=noise_images(3),
                                                  extra_image_topics=["/right/image_raw"]))
    assert_one_error(run("detect", two, "-o", tmp_path / "o3"), "2 image topics",
                     "/cam/image_raw (sensor_msgs/msg/Image, 3 messages)", "/right/image_raw", "--topic")
    assert_one_error(run("detect", two, "--topic", "/nope", "-o", tmp_path / "o3b"), "no topic /nope")

    odd = write_bag(tmp_path / "odd-mcap", BagSpec(storage="mcap", images=noise_images(2), encoding="yuv422"))
    assert_one_error(run("detect", odd, "-o", tmp_path / "o4"), "encoding 'yuv422' is not supported", "mono8")

    wrong = write_bag(tmp_path / "wrong.bag", BagSpec(storage="ros1", images=noise_images(2, size=(64, 48)),
                                                      camera_info=k_info(640, 480)))
    assert_one_error(run("detect", wrong, "-o", tmp_path / "o5"), "camera_info", "640x480", "64x48")

    assert_one_error(run("detect", tmp_path / "odd-mcap", "--time", "9", "-o", tmp_path / "o6"), "--time")
    folder = tmp_path / "plain"
    folder.mkdir()
    cv2.imwrite(str(folder / "1.png"), noise_images(1)[0][1])
    assert_one_error(run("detect", folder, "--topic", "/cam", "-o", tmp_path / "o7"), "not one")
    for out in ("o1", "o2", "o3", "o4", "o5"):
        assert not (tmp_path / out).exists()


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_truncated_bag_one_error_line(tmp_path, storage):
    """A bag cut short (an interrupted copy), given as the bag and as its storage file; a file named .bag that
    is not one."""
    good = write_bag(bag_path(tmp_path, storage), BagSpec(storage=storage, images=noise_images(8, size=(160, 120))))
    storage_file = good if good.is_file() else next(p for p in good.iterdir() if p.suffix in (".db3", ".mcap"))
    storage_file.write_bytes(storage_file.read_bytes()[:storage_file.stat().st_size * 2 // 3])
    for target in {good, storage_file}:
        assert_one_error(run("detect", target, "-o", tmp_path / "out"), str(target), "cannot read it")
        assert not (tmp_path / "out").exists()
    fake = tmp_path / "notes.bag"
    fake.write_text("not a bag\n")
    assert_one_error(run("detect", fake, "-o", tmp_path / "out"), "notes.bag", "cannot read it")


def write_odometry_only(path: Path) -> Path:
    """A ROS 1 bag with an Odometry topic and no image topic."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    with Writer(path) as writer:
        connection = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        for i in range(3):
            zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=0.0),
                                               orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            msg = T["nav_msgs/msg/Odometry"](
                header=T["std_msgs/msg/Header"](seq=i, stamp=T["builtin_interfaces/msg/Time"](sec=1 + i, nanosec=0),
                                                frame_id="odom"),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))
            writer.write(connection, (1 + i) * 1_000_000_000, store.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
    return path


# ----------------------------------------------------------------------------------------- one real build

def test_build_from_mcap_with_camera_info_and_odometry(tmp_path, sample_dir):
    """12 hololens frames in an MCAP bag (JPEG CompressedImage, CameraInfo from K.txt, odometry of base_link with
    the mounting in /tf_static): `lmap build BAG --align-to-topic /odom` with no --calibration is calibrated from
    the bag and metric in the odometry frame."""
    from mapper.poses import read_pose_file

    gt = read_pose_file(sample_dir / "poses.txt")
    paths = sample_frames(sample_dir, 12)
    stamps = [T0 + i * STEP for i in range(len(paths))]
    K = np.loadtxt(sample_dir / "K.txt")
    odom = [(ns, gt[p.name] @ np.linalg.inv(mount())) for ns, p in zip(stamps, paths)]
    bag = write_bag(tmp_path / "walk-mcap", BagSpec(
        storage="mcap", images=[(ns, p.read_bytes()) for ns, p in zip(stamps, paths)], compressed=True,
        topic="/camera/image_raw/compressed", camera_info={"K": K, "D": [0.0] * 5, "model": "plumb_bob",
                                                           "width": 540, "height": 360},
        odometry=odom, tf_static=[("base_link", "camera_optical", mount())]))
    result = run("build", bag, "--align-to-topic", "/odom", "--quiet", "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["input"]["kind"] == "bag"
    assert manifest["camera"]["source"] == "walk-mcap:/camera/camera_info" and manifest["camera"]["calibrated"]
    assert manifest["camera"]["params"][2] == pytest.approx(K[0, 2] + 0.5)
    assert manifest["units"] == "metres" and manifest["alignment"]["frames_used"] >= 8
    assert manifest["alignment"]["residual_rmse"] < 0.05
    keyframes = read_pose_file(tmp_path / "out" / "keyframes.txt")
    by_stamp = {f"{stem(ns)}.jpg": p.name for ns, p in zip(stamps, paths)}
    errors = [np.linalg.norm(pose[:3, 3] - gt[by_stamp[name]][:3, 3]) for name, pose in keyframes.items()]
    assert len(errors) >= 8 and np.median(errors) < 0.05  # the map sits in the odometry (= ground truth) frame
    located = run("localize", tmp_path / "out" / "map.lmap", bag, "--quiet", "-o", tmp_path / "results.jsonl")
    assert located.exit_code == 0, located.output
    results = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [r["image"] for r in results] == list(by_stamp)
    assert sum(r["localized"] for r in results) >= 8
    refused = run("build", bag, "--align-to-topic", "/nope", "--quiet", "-o", tmp_path / "out2")
    assert_one_error(refused, "--align-to-topic /nope", "no such topic", "/odom")
    assert not (tmp_path / "out2").exists()
