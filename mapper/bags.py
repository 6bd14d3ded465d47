"""ROS bags as traversals: ROS 1 ``.bag``, ROS 2 bags (a folder with ``metadata.yaml``, or its ``.db3`` /
``.mcap`` storage file alone), read with ``rosbags`` (pure Python, no ROS install).

One image topic (``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``) is the walk: the only one in the
bag, or the one ``--topic`` names. Messages are read one at a time, in the bag's order, and only the selected
ones are deserialised and written into ``frames_dir`` (a compressed JPEG/PNG as its own bytes, a raw image as
a lossless PNG), so a bag of several GB never sits in memory; pycolmap then reads the frames from files as it
does a video's. Frames are named from their header stamp, ``SEC.NANOSEC`` (nine digits) plus the file's
extension (``1700000000.100000000.jpg``; the extension keeps a name per frame where outputs change it).

The bag also carries what a folder does not: the ``sensor_msgs/CameraInfo`` beside the image topic (the
calibration, converted in :mod:`mapper.camera`), and odometry (``nav_msgs/Odometry``,
``geometry_msgs/PoseStamped``) with the camera's mounting in ``/tf_static``: :func:`pose_priors` turns them
into ``--align-to`` priors at each frame's stamp.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mapper.camera import CameraInfo
from mapper.errors import InputError
from mapper.inputs import ImageFileError, read_image_header

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"

# Raw encodings -> (channels, dtype, OpenCV conversion to BGR or None). Bayer codes use OpenCV's sensor-order
# names (COLOR_BayerRGGB2BGR is what cv_bridge uses for ROS's bayer_rggb8).
_ENCODINGS: dict[str, tuple[int, str, int | None]] = {
    "mono8": (1, "u1", None), "8uc1": (1, "u1", None),
    "bgr8": (3, "u1", None), "8uc3": (3, "u1", None),
    "rgb8": (3, "u1", cv2.COLOR_RGB2BGR),
    "rgba8": (4, "u1", cv2.COLOR_RGBA2BGR), "bgra8": (4, "u1", cv2.COLOR_BGRA2BGR),
    "mono16": (1, "u2", None), "16uc1": (1, "u2", None),
    "bayer_rggb8": (1, "u1", cv2.COLOR_BayerRGGB2BGR), "bayer_bggr8": (1, "u1", cv2.COLOR_BayerBGGR2BGR),
    "bayer_gbrg8": (1, "u1", cv2.COLOR_BayerGBRG2BGR), "bayer_grbg8": (1, "u1", cv2.COLOR_BayerGRBG2BGR),
    "bayer_rggb16": (1, "u2", cv2.COLOR_BayerRGGB2BGR), "bayer_bggr16": (1, "u2", cv2.COLOR_BayerBGGR2BGR),
    "bayer_gbrg16": (1, "u2", cv2.COLOR_BayerGBRG2BGR), "bayer_grbg16": (1, "u2", cv2.COLOR_BayerGRBG2BGR),
}


def is_bag(path: str | os.PathLike) -> bool:
    """A ROS 1 ``.bag``, a ROS 2 storage file (``.db3``, ``.mcap``), or a ROS 2 bag folder (``metadata.yaml``)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


@dataclass(frozen=True)
class TimeRange:
    """Half-open range ``[start, end)`` of seconds from the bag's first message."""

    start: float | None = None
    end: float | None = None

    @classmethod
    def parse(cls, text: str) -> "TimeRange":
        """``START:END`` in seconds from the bag's start (either side may be empty), e.g. ``10:70``, ``5.5:``."""
        if ":" not in text:
            raise InputError(f"--time {text!r}: expected START:END in seconds from the bag's start, e.g. 10:70 or 5:")
        start_text, end_text = text.split(":", 1)
        try:
            start = float(start_text) if start_text.strip() else None
            end = float(end_text) if end_text.strip() else None
        except ValueError:
            raise InputError(f"--time {text!r}: START and END must be numbers of seconds, e.g. 10:70") from None
        if any(v is not None and (not math.isfinite(v) or v < 0) for v in (start, end)):
            raise InputError(f"--time {text!r}: seconds count from the bag's start and cannot be negative")
        if start is not None and end is not None and end <= start:
            raise InputError(f"--time {text!r}: END must be greater than START")
        return cls(start, end)

    def __str__(self) -> str:
        return f"{'' if self.start is None else f'{self.start:g}'}:{'' if self.end is None else f'{self.end:g}'}"

    @property
    def everything(self) -> bool:
        return self.start is None and self.end is None


@dataclass
class BagSource:
    """What a bag traversal remembers of its bag, for the calibration and the pose priors."""

    path: Path
    topic: str  # the image topic
    frame_id: str  # the images' header frame (the camera's optical frame in tf)
    stamps_ns: dict[str, int] = field(default_factory=dict)  # frame name -> header stamp, nanoseconds
    camera_info: CameraInfo | None = None  # the CameraInfo beside the image topic, when the bag has one


def _open_reader(path: Path):
    """An open rosbags AnyReader, or an InputError that says the bag cannot be read."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ros1 = path.suffix.lower() == ".bag"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)  # for bags without definitions
    reader = AnyReader([path], default_typestore=store)
    try:
        reader.open()
    except Exception as error:  # rosbags raises its own errors, struct/KeyError/yaml ones on a cut file
        raise InputError(f"bag {path}: cannot read it ({_detail(error)}); is it a complete ROS 1 .bag, a ROS 2 "
                         "bag folder (metadata.yaml + .db3/.mcap) or its .db3/.mcap file?") from None
    return reader


def _detail(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) < 200 else text[:197] + "..."


def _topics_line(topics: dict) -> str:
    return ", ".join(f"{name} ({info.msgtype}, {info.msgcount} messages)" for name, info in sorted(topics.items()))


def choose_image_topic(path: Path, topics: dict, wanted: str | None) -> str:
    """The image topic: ``wanted`` when it is one, else the bag's only one; refuses naming the candidates."""
    images = {n: i for n, i in topics.items() if i.msgtype in (IMAGE, COMPRESSED)}
    if wanted is not None:
        if wanted not in topics:
            raise InputError(f"bag {path} has no topic {wanted}; its image topics: "
                             f"{_topics_line(images) or 'none'}")
        if wanted not in images:
            raise InputError(f"--topic {wanted} in bag {path} is {topics[wanted].msgtype}, not sensor_msgs/Image or "
                             f"sensor_msgs/CompressedImage; its image topics: {_topics_line(images) or 'none'}")
        return wanted
    if not images:
        raise InputError(f"bag {path} holds no image topic (sensor_msgs/Image or sensor_msgs/CompressedImage); "
                         f"its topics: {_topics_line(topics) or 'none'}")
    if len(images) > 1:
        raise InputError(f"bag {path} holds {len(images)} image topics: {_topics_line(images)}; choose one with --topic")
    return next(iter(images))


def camera_info_topic(image_topic: str, topics: dict) -> str | None:
    """The CameraInfo topic of the image topic's camera: ``NS/camera_info`` where the image topic is
    ``NS/IMAGE`` (or ``NS/IMAGE/compressed``); else the only CameraInfo topic in that namespace."""
    base = image_topic[:-len("/compressed")] if image_topic.endswith("/compressed") else image_topic
    namespace = base.rsplit("/", 1)[0]
    infos = [n for n, i in topics.items() if i.msgtype == CAMERA_INFO]
    if f"{namespace}/camera_info" in infos:
        return f"{namespace}/camera_info"
    same = [n for n in infos if n.rsplit("/", 1)[0] == namespace]
    return same[0] if len(same) == 1 else None


def _stamp_ns(message, log_time: int) -> int:
    stamp = message.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns > 0 else log_time  # drivers that leave the stamp at zero: the time the bag logged it


def frame_stem(ns: int) -> str:
    """``SEC.NANOSEC`` (nine digits) of a stamp in nanoseconds."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def decode_raw(message, where: str, max_pixels: int | None) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an 8-bit image OpenCV writes (grey or BGR); refuses an unknown encoding, a
    size above ``max_pixels`` or a buffer that does not hold ``height x step`` bytes, before any conversion."""
    encoding = str(message.encoding).lower()
    if encoding not in _ENCODINGS:
        raise InputError(f"{where}: image encoding {message.encoding!r} is not supported (supported: "
                         f"{', '.join(sorted(k for k in _ENCODINGS if not k[0].isdigit()))})")
    width, height, step = int(message.width), int(message.height), int(message.step)
    if width <= 0 or height <= 0:
        raise InputError(f"{where}: the image message says {width}x{height} pixels")
    if max_pixels is not None and width * height > max_pixels:
        raise InputError(f"{where}: {width}x{height} = {width * height / 1e6:.1f} megapixels, over the limit of "
                         f"{max_pixels / 1e6:g} megapixels")
    channels, kind, conversion = _ENCODINGS[encoding]
    itemsize = 2 if kind == "u2" else 1
    data = np.asarray(message.data, dtype=np.uint8)
    if step < width * channels * itemsize or data.size < step * height:
        raise InputError(f"{where}: {data.size} bytes of pixels for a {width}x{height} {encoding} image with rows of "
                         f"{step} bytes: the message is damaged")
    rows = data[:step * height].reshape(height, step)[:, :width * channels * itemsize]
    dtype = np.dtype((">" if message.is_bigendian else "<") + kind)
    image = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels) if channels > 1 else \
        np.ascontiguousarray(rows).view(dtype).reshape(height, width)
    if itemsize == 2:
        image = (image.astype(np.uint16) >> 8).astype(np.uint8)  # 16-bit to the 8 bits feature extraction reads
    if conversion is not None:
        image = cv2.cvtColor(image, conversion)
    return image


def open_bag(path: Path, options, frames_dir: Path | None):
    """The selected frames of a bag's image topic, written into ``frames_dir``, as a Traversal (not yet
    checked: :func:`mapper.traversal.open_traversal` checks every frame's header and size)."""
    from mapper.traversal import Frame, Traversal

    if frames_dir is None:
        raise InputError("reading a bag needs a folder for its frames (frames_dir)")
    time_range: TimeRange = getattr(options, "time", None) or TimeRange()
    reader = _open_reader(path)
    try:
        topics = reader.topics
        topic = choose_image_topic(path, topics, getattr(options, "topic", None))
        info_topic = camera_info_topic(topic, topics)
        camera_info = _read_camera_info(reader, path, info_topic) if info_topic else None
        connections = [c for c in reader.connections if c.topic == topic]
        start_ns = reader.start_time
        start = None if time_range.start is None else start_ns + round(time_range.start * 1e9)
        stop = None if time_range.end is None else start_ns + round(time_range.end * 1e9)
        frames_dir.mkdir(parents=True, exist_ok=True)
        first, end = options.frames.start or 0, options.frames.end
        frames, stamps, frame_id, position = [], {}, "", -1
        try:
            for connection, log_time, raw in reader.messages(connections=connections, start=start, stop=stop):
                position += 1
                if end is not None and position >= end:
                    break
                if position < first or (position - first) % options.every:
                    continue  # not deserialised: a skipped frame costs its read only
                message = reader.deserialize(raw, connection.msgtype)
                ns = _stamp_ns(message, log_time)
                where = f"bag {path}, {topic} message {position} (stamp {frame_stem(ns)})"
                name = _write_frame(message, connection.msgtype, frame_stem(ns), frames_dir, where,
                                    options.max_pixels)
                if name in stamps:
                    raise InputError(f"{where}: a second image with the same stamp; one topic must hold one "
                                     "camera's frames, each stamped once")
                frame_id = frame_id or str(message.header.frame_id)
                stamps[name] = ns
                frames.append(Frame(index=len(frames), name=name, source_index=position, timestamp=ns / 1e9))
                if options.max_frames is not None and len(frames) >= options.max_frames:
                    break
        except InputError:
            raise
        except OSError as error:
            if error.filename is not None and str(error.filename) != str(path):
                raise  # writing a frame failed (a full disk, no permission): the CLI names that path, not the bag
            raise InputError(f"bag {path}: reading {topic} failed after {len(frames)} frames ({_detail(error)}); "
                             "the bag is damaged or cut short (an interrupted recording or copy?)") from None
        except Exception as error:  # a chunk or row cut short surfaces from rosbags or the deserialiser
            raise InputError(f"bag {path}: reading {topic} failed after {len(frames)} frames ({_detail(error)}); "
                             "the bag is damaged or cut short (an interrupted recording or copy?)") from None
    finally:
        reader.close()
    if not frames:
        window = "" if time_range.everything else f" within --time {time_range}"
        raise InputError(f"bag {path}: the selection keeps none of the {position + 1} {topic} messages{window}")
    traversal = Traversal(source=path, kind="bag", image_dir=frames_dir, frames=frames, width=0, height=0)
    traversal.bag = BagSource(path=path, topic=topic, frame_id=frame_id, stamps_ns=stamps, camera_info=camera_info)
    return traversal


def _write_frame(message, msgtype: str, stem: str, frames_dir: Path, where: str, max_pixels: int | None) -> str:
    """Write one image message into ``frames_dir``; its file name."""
    if msgtype == COMPRESSED:
        data = bytes(message.data)
        if data.startswith(b"\xff\xd8"):
            name = f"{stem}.jpg"
        elif data.startswith(b"\x89PNG\r\n\x1a\n"):
            name = f"{stem}.png"
        else:
            raise InputError(f"{where}: compressed image format {message.format!r} is not JPEG or PNG (its bytes do "
                             "not start like either); lmap reads jpeg and png CompressedImage topics")
        target = frames_dir / name
        target.write_bytes(data)
        try:  # the same header checks as any frame file (size, pixel limit, cut short), before any decode
            read_image_header(target, max_pixels)
        except ImageFileError as error:
            raise InputError(f"{where}: {error.detail}") from None
        return name
    image = decode_raw(message, where, max_pixels)
    name = f"{stem}.png"
    if not cv2.imwrite(str(frames_dir / name), image):
        raise InputError(f"{where}: cannot write {frames_dir / name}")
    return name


def _read_camera_info(reader, path: Path, topic: str) -> CameraInfo:
    """The first CameraInfo message of ``topic``."""
    connections = [c for c in reader.connections if c.topic == topic]
    try:
        for connection, _, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            return CameraInfo(K=np.asarray(message.k if hasattr(message, "k") else message.K, dtype=float),
                              D=np.asarray(message.d if hasattr(message, "d") else message.D, dtype=float),
                              distortion_model=str(message.distortion_model), width=int(message.width),
                              height=int(message.height), source=f"{path.name}:{topic}")
    except Exception as error:
        raise InputError(f"bag {path}: reading {topic} failed ({_detail(error)}); the bag is damaged") from None
    raise InputError(f"bag {path}: {topic} holds no message")


# ------------------------------------------------------------------------------------------ pose priors

def _matrix(translation, rotation_xyzw) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(rotation_xyzw).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def parse_mount(text: str) -> np.ndarray:
    """``X,Y,Z,QX,QY,QZ,QW`` (metres, a unit quaternion, ROS order): base_from_camera as a 4x4 matrix."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) != 7 or not all(math.isfinite(v) for v in values):
        raise InputError(f"--camera-mount {text!r}: expected 7 numbers X,Y,Z,QX,QY,QZ,QW (the camera's pose in the "
                         "odometry's child frame, metres and a quaternion)")
    norm = math.sqrt(sum(v * v for v in values[3:]))
    if abs(norm - 1.0) > 1e-3:
        raise InputError(f"--camera-mount {text!r}: the quaternion QX,QY,QZ,QW has norm {norm:.4f}, not 1")
    return _matrix(values[:3], np.array(values[3:]) / norm)


def _static_transforms(reader) -> dict[tuple[str, str], np.ndarray]:
    """``(parent, child) -> parent_from_child`` of every ``/tf_static`` transform."""
    edges = {}
    connections = [c for c in reader.connections if c.topic == "/tf_static" and c.msgtype == TF]
    if not connections:  # (rosbags reads every message when given no connection)
        return edges
    for connection, _, raw in reader.messages(connections=connections):
        for t in reader.deserialize(raw, connection.msgtype).transforms:
            tr, q = t.transform.translation, t.transform.rotation
            edges[(t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"))] = _matrix(
                [tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w])
    return edges


def chain(edges: dict[tuple[str, str], np.ndarray], source: str, target: str) -> np.ndarray | None:
    """``source_from_target`` through the static tree (either direction along each edge), or None."""
    links: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), parent_from_child in edges.items():
        links.setdefault(parent, []).append((child, parent_from_child))
        links.setdefault(child, []).append((parent, np.linalg.inv(parent_from_child)))
    seen, queue = {source: np.eye(4)}, deque([source])
    while queue:
        frame = queue.popleft()
        if frame == target:
            return seen[frame]
        for other, frame_from_other in links.get(frame, []):
            if other not in seen:
                seen[other] = seen[frame] @ frame_from_other
                queue.append(other)
    return None


@dataclass
class PosePriors:
    """World_from_camera priors from a pose topic, with how they were made."""

    poses: dict[str, np.ndarray]  # frame name -> 4x4 world_from_cam
    source: str  # what the manifest and summary call them
    mounting: str  # where base_from_camera came from ("/tf_static base_link -> cam", "--camera-mount", "none")


class _Track:
    """Timed poses of one frame in another (a pose topic, or one dynamic /tf edge), interpolated on demand."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.stamps: list[int] = []
        self.values: list[list[float]] = []  # x y z qx qy qz qw

    def add(self, ns: int, position, orientation) -> None:
        self.stamps.append(ns)
        self.values.append([position.x, position.y, position.z, orientation.x, orientation.y, orientation.z,
                            orientation.w])

    def at(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """4x4 poses at the ``query`` stamps (ns) and which stamps lie within the track (no extrapolation):
        linear in position, slerp in rotation."""
        from scipy.spatial.transform import Rotation, Slerp

        if len(self.stamps) < 2:
            raise InputError(f"{self.what}: only {len(self.stamps)} pose(s) to interpolate between; 2 or more "
                             "are needed")
        order = np.argsort(self.stamps, kind="stable")
        times = np.array(self.stamps, dtype=np.int64)[order]
        values = np.array(self.values, dtype=float)[order]
        keep = np.concatenate([[True], np.diff(times) > 0])  # one pose per stamp
        times, values = times[keep], values[keep]
        norms = np.linalg.norm(values[:, 3:], axis=1)
        if not np.all(np.isfinite(values)) or np.any(norms < 1e-6):
            raise InputError(f"{self.what}: a pose holds a non-finite number or a zero quaternion")
        valid = (query >= times[0]) & (query <= times[-1])
        t0 = times[0]  # relative seconds: float64 keeps nanoseconds over days from here
        seconds = (np.clip(query, times[0], times[-1]) - t0) / 1e9
        poses = np.tile(np.eye(4), (len(query), 1, 1))
        poses[:, :3, :3] = Slerp((times - t0) / 1e9, Rotation.from_quat(values[:, 3:] / norms[:, None]))(
            seconds).as_matrix()
        for axis in range(3):
            poses[:, axis, 3] = np.interp(seconds, (times - t0) / 1e9, values[:, axis])
        return poses, valid


def _tf_chain(reader, target: str, window: tuple[int, int], static: dict) -> tuple[list, str]:
    """The edges from the root of ``target``'s tf tree down to ``target`` (each a _Track or a static matrix),
    read from ``/tf`` within ``window`` (ns, by log time), and the root's name."""
    tracks: dict[tuple[str, str], _Track] = {}
    connections = [c for c in reader.connections if c.topic == "/tf" and c.msgtype == TF]
    if connections:
        for connection, _, raw in reader.messages(connections=connections, start=window[0], stop=window[1]):
            for t in reader.deserialize(raw, connection.msgtype).transforms:
                key = (t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"))
                ns = int(t.header.stamp.sec) * 1_000_000_000 + int(t.header.stamp.nanosec)
                tracks.setdefault(key, _Track(f"/tf {key[0]} -> {key[1]}")).add(
                    ns, t.transform.translation, t.transform.rotation)
    parent_of = {child: (parent, matrix) for (parent, child), matrix in static.items()}
    parent_of.update({child: (parent, track) for (parent, child), track in tracks.items()})
    if target not in parent_of:
        frames = sorted({f for edge in list(tracks) + list(static) for f in edge})
        raise InputError(f"--align-to-topic /tf:{target}: no /tf or /tf_static transform has child frame {target} "
                         f"within the walk's time span; frames there: {', '.join(frames[:12]) or 'none'}")
    edges, frame = [], target
    while frame in parent_of and len(edges) < 64:
        parent, edge = parent_of[frame]
        edges.insert(0, edge)
        frame = parent
    return edges, frame


def pose_priors(bag: BagSource, topic: str, mount: np.ndarray | None = None) -> PosePriors:
    """``--align-to-topic``: the pose topic (``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped``), or
    ``/tf:FRAME`` (FRAME's pose in the root of its tf tree, through /tf and /tf_static), interpolated at each
    frame's stamp (linear position, slerp rotation; frames outside the poses' time span get none), times the
    camera's mounting: ``mount`` when given, else ``/tf_static`` from the odometry's child frame (or FRAME) to the
    images' frame, else none (the poses are taken as the camera's own)."""
    names = list(bag.stamps_ns)
    query = np.array([bag.stamps_ns[n] for n in names], dtype=np.int64)
    reader = _open_reader(bag.path)
    try:
        topics = reader.topics
        static = _static_transforms(reader)
        if topic.startswith("/tf:"):
            child = topic.split(":", 1)[1].lstrip("/")
            margin = 2_000_000_000  # poses this far around the walk bracket its first and last frames
            edges, root = _tf_chain(reader, child, (int(query.min()) - margin, int(query.max()) + margin), static)
            world_from_base, valid = np.tile(np.eye(4), (len(query), 1, 1)), np.ones(len(query), bool)
            for edge in edges:
                if isinstance(edge, _Track):
                    poses, inside = edge.at(query)
                    world_from_base, valid = world_from_base @ poses, valid & inside
                else:
                    world_from_base = world_from_base @ edge
            described = f"/tf {root} -> {child}"
        else:
            if topic not in topics:
                poses_like = {n: i for n, i in topics.items() if i.msgtype in (ODOMETRY, POSE_STAMPED)}
                raise InputError(f"--align-to-topic {topic}: bag {bag.path} has no such topic; its pose topics: "
                                 f"{_topics_line(poses_like) or 'none'} (or /tf:FRAME for a frame in /tf)")
            msgtype = topics[topic].msgtype
            if msgtype not in (ODOMETRY, POSE_STAMPED):
                raise InputError(f"--align-to-topic {topic} is {msgtype}; lmap reads nav_msgs/Odometry, "
                                 "geometry_msgs/PoseStamped or /tf:FRAME (a frame's pose through /tf)")
            track, child = _Track(f"--align-to-topic {topic}"), ""
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, log_time, raw in reader.messages(connections=connections):
                message = reader.deserialize(raw, connection.msgtype)
                pose = message.pose.pose if msgtype == ODOMETRY else message.pose
                child = child or (str(message.child_frame_id).lstrip("/") if msgtype == ODOMETRY else "")
                track.add(_stamp_ns(message, log_time), pose.position, pose.orientation)
            world_from_base, valid = track.at(query)
            described = f"{topic} in {bag.path.name}"
    except InputError:
        raise
    except Exception as error:
        raise InputError(f"bag {bag.path}: reading {topic} failed ({_detail(error)}); the bag is damaged") from None
    finally:
        reader.close()

    camera_frame = bag.frame_id.lstrip("/")
    if mount is not None:
        base_from_cam, mounting = mount, "--camera-mount"
    else:
        found = chain(static, child, camera_frame) if child and camera_frame else None
        base_from_cam = found if found is not None else np.eye(4)
        mounting = "none" if found is None else (
            f"/tf_static {child} -> {camera_frame}" if child != camera_frame else f"{child} is the camera's frame")
    poses = {name: world_from_base[i] @ base_from_cam for i, name in enumerate(names) if valid[i]}
    source = described + ("" if mounting != "none" else
                          " (taken as the camera's own pose: no /tf_static path from the odometry's child frame to "
                          "the camera frame, no --camera-mount)")
    return PosePriors(poses=poses, source=source, mounting=mounting)
