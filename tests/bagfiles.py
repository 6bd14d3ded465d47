"""Write ROS bags for tests and benchmarks with rosbags' own writers (ROS 1 .bag, ROS 2 sqlite3, ROS 2 MCAP)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(kw_only=True)
class BagSpec:
    """What to put into a bag."""

    storage: str  # "ros1" (.bag) | "sqlite3" (ROS 2 folder) | "mcap" (ROS 2 folder)
    images: list[tuple[int, np.ndarray | bytes]]  # (stamp ns, BGR image for raw / encoded bytes for compressed)
    topic: str = "/cam/image_raw"  # image topic
    compressed: bool = False  # CompressedImage (images are bytes) instead of Image
    encoding: str = "bgr8"  # raw encoding: the BGR image is converted to it
    frame_id: str = "camera_optical"  # the images' header frame
    camera_info: dict | None = None  # {"K": 3x3, "D": list, "model": str, "width": int, "height": int}
    odometry: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (stamp ns, 4x4 odom_from_base)
    odometry_topic: str = "/odom"
    pose_stamped: bool = False  # geometry_msgs/PoseStamped instead of nav_msgs/Odometry
    tf_static: list[tuple[str, str, np.ndarray]] = field(default_factory=list)  # (parent, child, parent_from_child)
    tf: list[tuple[int, str, str, np.ndarray]] = field(default_factory=list)  # /tf: (ns, parent, child, matrix)
    extra_image_topics: list[str] = field(default_factory=list)  # more raw image topics with the same frames


def _raw_bytes(image: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """The image's pixels in ``encoding``, and the number of channels."""
    if encoding == "bgr8":
        return image, 3
    if encoding == "rgb8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), 3
    if encoding == "rgba8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGBA), 4
    if encoding == "bgra8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2BGRA), 4
    if encoding == "mono8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), 1
    if encoding == "mono16":
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 256, 1
    if encoding == "bayer_rggb8":  # sample the BGR image on an RGGB mosaic
        mosaic = np.empty(image.shape[:2], np.uint8)
        mosaic[0::2, 0::2] = image[0::2, 0::2, 2]
        mosaic[0::2, 1::2] = image[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = image[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = image[1::2, 1::2, 0]
        return mosaic, 1
    return image, 3  # any other name: bgr8 pixels under that name (an unknown encoding for the reader)


def write_bag(path: Path, spec: BagSpec) -> Path:
    """Write the bag; returns the path a user gives lmap (the .bag file, or the ROS 2 bag folder)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    ros1 = spec.storage == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.types:  # rosbags' Noetic store lacks tf2_msgs
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr

    def header(ns: int, frame: str):
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    if ros1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    writes: list[tuple[int, object, bytes]] = []
    with writer:
        image_type = "sensor_msgs/msg/CompressedImage" if spec.compressed else "sensor_msgs/msg/Image"
        topics = [spec.topic] + spec.extra_image_topics
        connections = {t: writer.add_connection(t, image_type if t == spec.topic else "sensor_msgs/msg/Image",
                                                typestore=store) for t in topics}
        for ns, image in spec.images:
            for topic in topics:
                if topic == spec.topic and spec.compressed:
                    fmt = "png" if bytes(image[:4]) == b"\x89PNG" else "jpeg"
                    msg = T[image_type](header=header(ns, spec.frame_id), format=fmt,
                                        data=np.frombuffer(bytes(image), np.uint8))
                    writes.append((ns, connections[topic], serialize(msg, image_type)))
                    continue
                pixels, channels = _raw_bytes(image, spec.encoding if topic == spec.topic else "bgr8")
                data = np.ascontiguousarray(pixels).view(np.uint8).ravel()
                itemsize = pixels.dtype.itemsize
                msg = T["sensor_msgs/msg/Image"](
                    header=header(ns, spec.frame_id), height=pixels.shape[0], width=pixels.shape[1],
                    encoding=spec.encoding if topic == spec.topic else "bgr8", is_bigendian=0,
                    step=pixels.shape[1] * channels * itemsize, data=data)
                writes.append((ns, connections[topic], serialize(msg, "sensor_msgs/msg/Image")))
        if spec.camera_info is not None:
            info = spec.camera_info
            topic = spec.topic.removesuffix("/compressed").rsplit("/", 1)[0] + "/camera_info"
            connection = writer.add_connection(topic, "sensor_msgs/msg/CameraInfo", typestore=store)
            K = np.asarray(info["K"], float).ravel()
            D = np.asarray(info.get("D", []), float)
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            P = np.zeros(12)
            P[[0, 1, 2, 4, 5, 6, 10]] = [K[0], K[1], K[2], K[3], K[4], K[5], 1.0]
            fields = dict(header=header(spec.images[0][0], spec.frame_id), height=info["height"],
                          width=info["width"], distortion_model=info.get("model", "plumb_bob"), binning_x=0,
                          binning_y=0, roi=roi)
            if ros1:
                fields.update(D=D, K=K, R=np.eye(3).ravel(), P=P)
            else:
                fields.update(d=D, k=K, r=np.eye(3).ravel(), p=P)
            msg = T["sensor_msgs/msg/CameraInfo"](**fields)
            writes.append((spec.images[0][0], connection, serialize(msg, "sensor_msgs/msg/CameraInfo")))
        if spec.odometry:
            kind = "geometry_msgs/msg/PoseStamped" if spec.pose_stamped else "nav_msgs/msg/Odometry"
            connection = writer.add_connection(spec.odometry_topic, kind, typestore=store)
            for ns, matrix in spec.odometry:
                x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=matrix[0, 3], y=matrix[1, 3], z=matrix[2, 3]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
                if spec.pose_stamped:
                    msg = T[kind](header=header(ns, "odom"), pose=pose)
                else:
                    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                    msg = T[kind](header=header(ns, "odom"), child_frame_id="base_link",
                                  pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                  twist=T["geometry_msgs/msg/TwistWithCovariance"](
                                      twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                      covariance=np.zeros(36)))
                writes.append((ns, connection, serialize(msg, kind)))
        def transform(ns, parent, child, matrix):
            x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
            return T["geometry_msgs/msg/TransformStamped"](
                header=header(ns, parent), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=matrix[0, 3], y=matrix[1, 3], z=matrix[2, 3]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)))

        if spec.tf_static:
            connection = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
            msg = T["tf2_msgs/msg/TFMessage"](transforms=[transform(spec.images[0][0], parent, child, matrix)
                                                          for parent, child, matrix in spec.tf_static])
            writes.append((spec.images[0][0], connection, serialize(msg, "tf2_msgs/msg/TFMessage")))
        if spec.tf:
            connection = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
            for ns, parent, child, matrix in spec.tf:
                msg = T["tf2_msgs/msg/TFMessage"](transforms=[transform(ns, parent, child, matrix)])
                writes.append((ns, connection, serialize(msg, "tf2_msgs/msg/TFMessage")))
        for ns, connection, data in sorted(writes, key=lambda w: w[0]):
            writer.write(connection, ns, data)
    return path
