"""Synthetic point maps with known objects, for the landmark steps (labeling, grouping, patches, description).

A scene is a floor (y = 0, world y up), a back wall, and objects: compact blobs and flat posters at known
places. A camera walks along x at eye height looking roughly along +z; every point in front of the camera and
inside the frame is observed (the PointMap's tracks), with a little pixel noise. Boxes are each visible object's
projected bounding box, grown a little so that they also hold background points, as real detector boxes do.
Images (for the patch step) paint each object's box with its own texture and colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from landmarks.types import Keyframe, MapCamera, PointMap

WIDTH, HEIGHT = 540, 360
FOCAL = 450.0


@dataclass
class SceneObject:
    name: str
    kind: str  # "blob" or "plane"
    centre: np.ndarray
    size: float  # blob: standard deviation; plane: side length
    normal: np.ndarray | None = None  # plane: unit normal (towards the cameras)
    num_points: int = 200
    colour: tuple[int, int, int] = (0, 0, 255)  # BGR of its texture


@dataclass
class Scene:
    point_map: PointMap
    object_of_point: np.ndarray  # (N,) index into objects, -1 = floor, -2 = wall
    objects: list[SceneObject]
    boxes: dict[str, list[tuple[float, float, float, float]]]  # frame name -> boxes
    box_objects: dict[str, list[list[int]]] = field(default_factory=dict)  # frame name -> objects under each box
    scale: float = 1.0  # map units per metre

    def detections(self) -> list[dict]:
        """The boxes as ``mapper.detect.read_detections`` records."""
        return [{"frame": name, "index": i, "detected": True, "points": 0, "boxes": [list(b) for b in boxes]}
                for i, (name, boxes) in enumerate(self.boxes.items())]


def default_objects() -> list[SceneObject]:
    return [
        SceneObject("crate", "blob", np.array([-1.6, 0.7, 4.0]), 0.10, colour=(30, 30, 200)),
        SceneObject("poster", "plane", np.array([0.4, 1.4, 4.6]), 0.9, normal=np.array([0.25, 0.0, -1.0]),
                    num_points=300, colour=(200, 60, 30)),
        SceneObject("plant", "blob", np.array([1.9, 0.6, 3.6]), 0.12, colour=(40, 180, 40)),
        SceneObject("lamp", "blob", np.array([-0.4, 1.9, 5.0]), 0.08, num_points=150, colour=(40, 200, 230)),
    ]


def object_points(obj: SceneObject, rng: np.random.Generator) -> np.ndarray:
    if obj.kind == "blob":
        return obj.centre + rng.normal(0, obj.size, (obj.num_points, 3))
    normal = obj.normal / np.linalg.norm(obj.normal)
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-0.5, 0.5, (2, obj.num_points)) * obj.size
    return obj.centre + np.outer(a, u) + np.outer(b, v) + rng.normal(0, 0.004, (obj.num_points, 3))


def walk(num_frames: int, length: float = 2.4, eye_height: float = 1.5, yaw_deg: float = 12.0) -> list[np.ndarray]:
    """world_from_cam poses along x at eye height, yawing left to right; camera y points down (world -y)."""
    poses = []
    for t in np.linspace(0, 1, num_frames):
        yaw = np.radians(yaw_deg * (2 * t - 1))
        forward = np.array([np.sin(yaw), -0.15, np.cos(yaw)])
        forward /= np.linalg.norm(forward)
        right = np.cross([0.0, -1.0, 0.0], forward)  # x_cam = y_cam x z_cam with y_cam ~ world down
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.eye(4)
        pose[:3, :3] = np.column_stack([right, down, forward])
        pose[:3, 3] = [-length / 2 + length * t, eye_height, 0.0]
        poses.append(pose)
    return poses


def project(world_from_cam: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixels OpenCV convention, in front and inside the frame mask)."""
    cam = (xyz - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.column_stack([FOCAL * cam[:, 0] / z + WIDTH / 2, FOCAL * cam[:, 1] / z + HEIGHT / 2])
    visible = (z > 0.2) & (xy[:, 0] >= 0) & (xy[:, 0] < WIDTH - 1) & (xy[:, 1] >= 0) & (xy[:, 1] < HEIGHT - 1)
    return xy, visible


def make_scene(objects: list[SceneObject] | None = None, num_frames: int = 24, seed: int = 0,
               scale: float = 1.0, floor_points: int = 1500, wall_points: int = 300,
               merged_boxes: dict[int, tuple[int, int]] | None = None, box_margin: float = 6.0) -> Scene:
    """The scene as a PointMap (positions multiplied by ``scale``) and per-frame boxes.

    ``merged_boxes``: frame index -> (object a, object b): in that frame one box covers both objects instead of
    one box each (the TLD weakness: a box over two objects far apart).
    """
    rng = np.random.default_rng(seed)
    objects = default_objects() if objects is None else objects
    parts, owner = [], []
    for i, obj in enumerate(objects):
        parts.append(object_points(obj, rng))
        owner += [i] * obj.num_points
    floor = np.column_stack([rng.uniform(-4, 4, floor_points), rng.normal(0, 0.004, floor_points),
                             rng.uniform(1, 7, floor_points)])
    wall = np.column_stack([rng.uniform(-4, 4, wall_points), rng.uniform(0, 3, wall_points),
                            7.0 + rng.normal(0, 0.004, wall_points)])
    parts += [floor, wall]
    owner += [-1] * floor_points + [-2] * wall_points
    xyz = np.vstack(parts)
    owner_a = np.array(owner)
    poses = walk(num_frames)
    obs_frame, obs_point, obs_xy = [], [], []
    boxes: dict[str, list] = {}
    box_objects: dict[str, list] = {}
    keyframes = []
    for k, pose in enumerate(poses):
        name = f"{k:05d}.png"
        xy, visible = project(pose, xyz)
        idx = np.flatnonzero(visible)
        obs_frame += [k] * len(idx)
        obs_point += idx.tolist()
        noisy = xy[idx] + rng.normal(0, 0.3, (len(idx), 2))
        obs_xy.append(np.clip(noisy, 0, [WIDTH - 1, HEIGHT - 1]))  # observations stay in the frame
        frame_boxes, frame_objects = [], []
        covered = {}
        for i in range(len(objects)):
            mine = visible & (owner_a == i)
            if mine.sum() >= 10:
                covered[i] = xy[mine]
        merge = (merged_boxes or {}).get(k)
        groups = [[i] for i in covered]
        if merge and merge[0] in covered and merge[1] in covered:
            groups = [g for g in groups if g[0] not in merge] + [list(merge)]
        for group in groups:
            pts = np.vstack([covered[i] for i in group])
            box = (max(0.0, pts[:, 0].min() - box_margin), max(0.0, pts[:, 1].min() - box_margin),
                   min(WIDTH - 0.5, pts[:, 0].max() + box_margin), min(HEIGHT - 0.5, pts[:, 1].max() + box_margin))
            frame_boxes.append(box)
            frame_objects.append(sorted(group))
        boxes[name] = frame_boxes
        box_objects[name] = frame_objects
        pose_scaled = pose.copy()
        pose_scaled[:3, 3] *= scale
        keyframes.append(Keyframe(keyframe_id=k, name=name, index=k, camera_id=1, world_from_cam=pose_scaled))
    n = len(xyz)
    camera = MapCamera(camera_id=1, model="PINHOLE", width=WIDTH, height=HEIGHT,
                       params=np.array([FOCAL, FOCAL, WIDTH / 2 + 0.5, HEIGHT / 2 + 0.5]))
    point_map = PointMap(point_ids=np.arange(1, n + 1, dtype=np.int64) * 10, xyz=xyz * scale,
                         rgb=np.full((n, 3), 128, np.uint8), reprojection_error=np.full(n, 0.5),
                         descriptors=rng.integers(0, 255, (n, 128), dtype=np.uint8),
                         obs_frame=np.array(obs_frame, np.int32), obs_point=np.array(obs_point, np.int32),
                         obs_xy=np.vstack(obs_xy).astype(np.float32), keyframes=keyframes, camera=camera)
    return Scene(point_map=point_map, object_of_point=owner_a, objects=objects, boxes=boxes, box_objects=box_objects,
                 scale=scale)


def render_frames(scene: Scene, folder, seed: int = 0) -> None:
    """One PNG per keyframe: grey noise, each object's projected box painted with its colour and a texture."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    textures = {}
    for i, obj in enumerate(scene.objects):
        pattern = cv2.resize(rng.uniform(0.5, 1.0, (6, 6)), (64, 64), interpolation=cv2.INTER_NEAREST)
        textures[i] = (pattern[..., None] * np.array(obj.colour)[None, None, :]).astype(np.uint8)
    for keyframe in scene.point_map.keyframes:
        image = rng.integers(100, 140, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        pose = keyframe.world_from_cam.copy()
        pose[:3, 3] /= scene.scale
        for i in range(len(scene.objects)):
            xy, visible = project(pose, scene.point_map.xyz[scene.object_of_point == i] / scene.scale)
            if visible.sum() < 10:
                continue
            x0, y0 = np.floor(xy[visible].min(0)).astype(int)
            x1, y1 = np.ceil(xy[visible].max(0)).astype(int)
            if x1 - x0 < 2 or y1 - y0 < 2:
                continue
            image[y0:y1, x0:x1] = cv2.resize(textures[i], (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(folder / keyframe.name), image)

