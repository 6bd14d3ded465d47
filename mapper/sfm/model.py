"""A model's outputs: poses, the point map handed to the landmark step, Sim3, PLY, reading and writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from landmarks.types import Keyframe, MapCamera, PointMap



def world_from_cam_poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """4x4 world_from_cam of every registered image, by name."""
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            poses[image.name] = np.vstack([image.cam_from_world().inverse().matrix(), [0, 0, 0, 1]])
    return poses


def registered_keyframes(reconstruction: pycolmap.Reconstruction, names: list[str],
                          timestamps: dict[str, float | None] | None = None
                          ) -> tuple[list, list[Keyframe], MapCamera]:
    """The registered images in recording order (``names``), as Keyframes, and the model's camera."""
    order = {name: i for i, name in enumerate(names)}
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: order[im.name])
    map_camera = map_cameras(reconstruction)[0]
    keyframes = [Keyframe(keyframe_id=k, name=im.name, index=order[im.name], camera_id=int(im.camera_id),
                          world_from_cam=np.vstack([im.cam_from_world().inverse().matrix(), [0, 0, 0, 1]]),
                          timestamp=(timestamps or {}).get(im.name)) for k, im in enumerate(images)]
    return images, keyframes, map_camera


def map_cameras(reconstruction: pycolmap.Reconstruction) -> list[MapCamera]:
    """The model's cameras (one per walk in a site), by camera id."""
    return [MapCamera(camera_id=int(camera.camera_id), model=camera.model.name, width=int(camera.width),
                      height=int(camera.height), params=np.asarray(camera.params, dtype=np.float64))
            for _, camera in sorted(reconstruction.cameras.items())]


def point_map(reconstruction: pycolmap.Reconstruction, database_path: Path, names: list[str],
              timestamps: dict[str, float | None] | None = None, extra_descriptors_per_point: int = 0,
              extra_min_distance: float = 0.0) -> PointMap:
    """The model as plain arrays for the landmark steps: points, tracks, descriptors.

    ``names`` gives the recording order; keyframes are the registered frames in that order. Each point's
    descriptor is the medoid of its track's SIFT descriptors (the observation closest to all others); up to
    ``extra_descriptors_per_point`` more are the track's appearances the stored ones do not cover
    (:func:`distinct_descriptors`, farther than ``extra_min_distance``): what localization later matches query
    features against.
    """
    images, keyframes, map_camera = registered_keyframes(reconstruction, names, timestamps)
    point_ids = np.array(sorted(reconstruction.point3D_ids()), dtype=np.int64)
    index_of = {int(pid): i for i, pid in enumerate(point_ids)}
    obs_frame, obs_point, obs_xy, obs_keypoint = [], [], [], []
    for k, image in enumerate(images):
        for idx, point2D in enumerate(image.points2D):
            if point2D.has_point3D():
                obs_frame.append(k)
                obs_point.append(index_of[int(point2D.point3D_id)])
                obs_xy.append(np.asarray(point2D.xy) - 0.5)  # COLMAP -> OpenCV pixel origin
                obs_keypoint.append(idx)
    obs_frame_a = np.asarray(obs_frame, dtype=np.int32)
    obs_point_a = np.asarray(obs_point, dtype=np.int32)
    obs_keypoint_a = np.asarray(obs_keypoint, dtype=np.int64)
    # Only the observed rows of each image's descriptors are kept: all of them would be 0.5 MB a frame (15 GB
    # for 30,000 frames of 4,096 features), the observed ones are what the tracks hold.
    obs_descriptors = np.zeros((len(obs_frame_a), 128), dtype=np.uint8)
    frame_order = np.argsort(obs_frame_a, kind="stable")
    frame_bounds = np.searchsorted(obs_frame_a[frame_order], np.arange(len(images) + 1))
    db = pycolmap.Database.open(database_path)
    try:
        for k, image in enumerate(images):
            rows = frame_order[frame_bounds[k]:frame_bounds[k + 1]]
            if len(rows):
                obs_descriptors[rows] = np.asarray(db.read_descriptors(image.image_id).data)[obs_keypoint_a[rows]]
    finally:
        db.close()
    medoid_rows = track_medoids(obs_descriptors, obs_point_a, len(point_ids))
    descriptors = np.zeros((len(point_ids), 128), dtype=np.uint8)
    descriptors[medoid_rows >= 0] = obs_descriptors[medoid_rows[medoid_rows >= 0]]
    extra, extra_point = [], []
    if extra_descriptors_per_point > 0:
        order = np.argsort(obs_point_a, kind="stable")  # each track's observations, in image then keypoint order
        bounds = np.searchsorted(obs_point_a[order], np.arange(len(point_ids) + 1))
        position_of_row = np.empty(len(order), dtype=np.int64)
        position_of_row[order] = np.arange(len(order))
        for p in range(len(point_ids)):
            stack = obs_descriptors[order[bounds[p]:bounds[p + 1]]]
            medoid_position = int(position_of_row[medoid_rows[p]] - bounds[p])
            for i in distinct_descriptors(stack, medoid_position, extra_descriptors_per_point, extra_min_distance):
                extra.append(stack[i])
                extra_point.append(p)
    points = [reconstruction.points3D[int(pid)] for pid in point_ids]
    return PointMap(point_ids=point_ids,
                    xyz=np.array([pt.xyz for pt in points], dtype=np.float64).reshape(-1, 3),
                    rgb=np.array([pt.color for pt in points], dtype=np.uint8).reshape(-1, 3),
                    reprojection_error=np.array([pt.error for pt in points], dtype=np.float64),
                    descriptors=descriptors,
                    extra_descriptors=np.asarray(extra, dtype=np.uint8).reshape(-1, 128),
                    extra_descriptor_point=np.asarray(extra_point, dtype=np.int32),
                    obs_frame=obs_frame_a, obs_point=obs_point_a,
                    obs_xy=np.asarray(obs_xy, dtype=np.float32).reshape(-1, 2), keyframes=keyframes,
                    camera=map_camera, cameras=map_cameras(reconstruction))


MEDOID_EXACT_LIMIT = 256  # a track this long or shorter gets its exact medoid (all pairs)
MEDOID_CHUNK_BYTES = 16 << 20  # working arrays of the medoid at once: bounds its memory at any track length
MEDOID_SEED = 0  # the sample a very long track's medoid is scored against: fixed, so maps are repeatable
# Rows whose fast (Gram matrix) sum is within this share of the smallest are re-scored the plain way (float32
# differences, as the medoid was always computed): the plain sums' own rounding is ~1e-6, so the row the plain
# computation picks is always among them, and ties are broken as it breaks them (lowest row).
MEDOID_RESCORE_SHARE = 1e-4


def plain_distance_sums(rows: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(len(rows),) float32 summed L2 distance of each row to every ``reference`` row, from float32 differences in
    chunks of ``MEDOID_CHUNK_BYTES`` (bit for bit the row sums of one (n, m, 128) difference array)."""
    rows, reference = np.asarray(rows, dtype=np.float32), np.asarray(reference, dtype=np.float32)
    step = max(1, MEDOID_CHUNK_BYTES // (len(reference) * rows.shape[1] * 4))
    sums = np.empty(len(rows), dtype=np.float32)
    for start in range(0, len(rows), step):
        block = rows[start:start + step]
        sums[start:start + step] = np.linalg.norm(block[:, None, :] - reference[None, :, :], axis=2).sum(1)
    return sums


def batch_medoids(stacks: np.ndarray, references: np.ndarray) -> np.ndarray:
    """(b,) row of each of the (b, L, d) ``stacks`` whose summed distance to its (b, S, d) ``references`` is smallest,
    as :func:`plain_distance_sums` would pick it (lowest row on a tie).

    Distances come from the Gram matrix (one batched float32 matrix product: exact for COLMAP's uint8 SIFT, whose
    squared norms stay below 2^24), then the near-best rows are re-scored the plain way: the plain float32
    differences cost ~4 passes over b x L x S x d floats; this, one matrix product plus a few rows.
    """
    x = np.asarray(stacks, dtype=np.float32)
    r = np.asarray(references, dtype=np.float32)
    squared = (x * x).sum(2)[:, :, None] + (r * r).sum(2)[:, None, :] - 2 * np.matmul(x, r.transpose(0, 2, 1))
    sums = np.sqrt(np.maximum(squared, 0.0)).sum(2, dtype=np.float64)  # (b, L)
    near = sums <= sums.min(1, keepdims=True) * (1 + MEDOID_RESCORE_SHARE) + 1e-9
    result = np.argmax(near, axis=1)
    for t in np.flatnonzero(near.sum(1) > 1).tolist():
        candidates = np.flatnonzero(near[t])
        result[t] = candidates[int(np.argmin(plain_distance_sums(stacks[t][candidates], references[t])))]
    return result


def track_medoid(stack: np.ndarray, exact_limit: int = MEDOID_EXACT_LIMIT, seed: int = MEDOID_SEED) -> int:
    """Row of the (L, 128) descriptors ``stack`` whose summed L2 distance to the others is smallest (0 for L <= 2).

    Up to ``exact_limit`` rows it is the exact medoid: the row one (L, L, 128) array of float32 differences would
    give (2 GB at L = 2,000), found in bounded memory (:func:`batch_medoids`, rows in chunks). A longer track
    scores every row against a seeded sample of ``exact_limit`` of its rows: O(L x exact_limit) time, the medoid
    of the whole track up to the sample's noise (any row can still win), repeatable for the same input.
    """
    length = len(stack)
    if length <= 2:
        return 0
    stack = np.asarray(stack)
    reference = stack
    if length > exact_limit:
        chosen = np.random.default_rng(seed).choice(length, size=exact_limit, replace=False)
        reference = stack[np.sort(chosen)]
    if length * len(reference) * 8 * 3 <= MEDOID_CHUNK_BYTES:
        return int(batch_medoids(stack[None], reference[None])[0])
    # Too long for one pass: the plain sums chunk by chunk (memory bounded by MEDOID_CHUNK_BYTES).
    return int(np.argmin(plain_distance_sums(stack, reference)))


def track_medoids(obs_descriptors: np.ndarray, obs_point: np.ndarray, n_points: int,
                  exact_limit: int = MEDOID_EXACT_LIMIT) -> np.ndarray:
    """(n_points,) row of ``obs_descriptors`` (M, 128) that is the medoid of each point's track (``obs_point``
    (M,) gives each row's point; a track's rows are taken in their order in the arrays): :func:`track_medoid` of
    every track, -1 for a point without observations.

    Tracks are grouped by length and done in batches of bounded memory (:func:`batch_medoids`), so the cost is
    linear in the observations (times the track length), not a Python call per point.
    """
    obs_point = np.asarray(obs_point, dtype=np.int64)
    order = np.argsort(obs_point, kind="stable")
    counts = np.bincount(obs_point, minlength=n_points)[:n_points]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    position = starts.copy()  # tracks of 1 or 2 observations: the first one (as track_medoid)
    for length in np.unique(counts[counts > 2]).tolist():
        tracks = np.flatnonzero(counts == length)
        batch = MEDOID_CHUNK_BYTES // (length * length * 8 * 3)
        if length > exact_limit or batch < 1:
            for p in tracks.tolist():
                rows = order[starts[p]:starts[p] + length]
                position[p] = starts[p] + track_medoid(obs_descriptors[rows], exact_limit)
            continue
        for first in range(0, len(tracks), batch):
            chosen = tracks[first:first + batch]
            stacks = obs_descriptors[order[starts[chosen][:, None] + np.arange(length)]]  # (b, L, 128)
            position[chosen] = starts[chosen] + batch_medoids(stacks, stacks)
    result = np.full(n_points, -1, dtype=np.int64)
    observed = counts > 0
    result[observed] = order[position[observed]]
    return result


def distinct_descriptors(stack: np.ndarray, first: int, count: int, min_distance: float) -> list[int]:
    """Up to ``count`` rows of ``stack`` besides ``first``: each the farthest from those already chosen, while
    that distance exceeds ``min_distance`` (L2, in the descriptors' own units).

    Farthest-first in descriptor space keeps the appearances a point's medoid does not cover (a floor patch seen
    walking out and walking back) and skips the near-copies that neighbouring frames give.
    """
    chosen: list[int] = []
    if count <= 0 or len(stack) < 2:
        return chosen
    stack = np.asarray(stack, dtype=np.float32)
    nearest = np.linalg.norm(stack - stack[first], axis=1)
    nearest[first] = -1.0
    while len(chosen) < count:
        i = int(np.argmax(nearest))
        if nearest[i] <= min_distance or nearest[i] <= 0:
            break
        chosen.append(i)
        nearest = np.minimum(nearest, np.linalg.norm(stack - stack[i], axis=1))
        nearest[chosen + [first]] = -1.0
    return chosen


def model_figures(reconstruction: pycolmap.Reconstruction) -> dict:
    """The SfM report's model figures (``SfmReport``'s names): points, mean track length, mean reprojection error."""
    points = reconstruction.num_points3D()
    return {"num_points": points,
            "mean_track_length": float(reconstruction.compute_mean_track_length()) if points else 0.0,
            "mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()) if points
            else float("nan")}


def apply_sim3(reconstruction: pycolmap.Reconstruction, new_from_old: np.ndarray) -> None:
    """Move the whole model (poses and points) by a 3x4 similarity ``s*R | t``."""
    reconstruction.transform(pycolmap.Sim3d(np.asarray(new_from_old, dtype=float)[:3]))


def export_ply(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """The model's points as a binary PLY with colours (opens in MeshLab, CloudCompare, Open3D)."""
    reconstruction.export_PLY(str(path))


def write_model(reconstruction: pycolmap.Reconstruction, sparse_dir: Path) -> None:
    sparse_dir.mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(sparse_dir))


def read_model(sparse_dir: Path) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(sparse_dir))


def versions() -> dict:
    return {"pycolmap": pycolmap.__version__, "colmap": getattr(pycolmap, "COLMAP_version", "unknown")}
