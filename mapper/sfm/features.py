"""Step 1, features: frames imported in recording order (deterministic image ids), SIFT into the
database; the database's descriptors and keypoints read back; SIFT on a single query image."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Collection
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to
from mapper.traversal import Traversal
from mapper.sfm.options import SfmOptions



def extract_features(database_path: Path, traversal: Traversal, camera: CameraModel, options: SfmOptions,
                     log_path: Path | None = None, progress: bool = True,
                     names: list[str] | None = None, append: bool = False,
                     keyframes: Collection[str] | None = None, without_sift: Collection[str] = ()) -> Stage:
    """Import the frames (one camera, ids in recording order) and extract SIFT into ``database_path``.
    ``names``: the frames to import, in recording order (None: every frame of the traversal). ``append``: add
    them to an existing database (its one camera, ids after its images': the frames registered after the
    keyframes' SfM) instead of starting a new one. ``keyframes``: the frames SfM maps; the others (registered by
    PnP only) get the cheaper SIFT of ``frame_first_octave`` / ``frame_max_num_features``. None: every frame is
    extracted as a keyframe. ``without_sift``: frames imported but not extracted (``frame_matching`` "tracks":
    their keypoints are tracked from the keyframes', :mod:`mapper.sfm.tracked`; :func:`sift_frames` for those
    that could not be)."""
    names = traversal.names() if names is None else list(names)
    existing_camera = None
    if append:
        db = pycolmap.Database.open(database_path)
        try:
            existing_camera = [c.camera_id for c in db.read_all_cameras()]
            taken = {image.name for image in db.read_all_images()}
        finally:
            db.close()
        if len(existing_camera) != 1 or any(n in taken for n in names):
            raise ValueError(f"appending to {database_path}: it must hold one camera and none of the frames "
                             f"(cameras {len(existing_camera)}, frames already there "
                             f"{sum(n in taken for n in names)})")
    elif database_path.exists():
        database_path.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    if camera.calibrated:
        reader.camera_params = camera.colmap_params_text()
    if existing_camera:
        reader.existing_camera_id = existing_camera[0]
    with native_log_to(log_path):
        pycolmap.Database.open(database_path).close()
        pycolmap.import_images(database_path, traversal.image_dir, pycolmap.CameraMode.SINGLE, names, reader)
    mapped = set(names if keyframes is None else keyframes)
    skipped = set(without_sift)
    groups = [([n for n in names if n in mapped and n not in skipped], sift_extraction(options, keyframe=True)),
              ([n for n in names if n not in mapped and n not in skipped], sift_extraction(options, keyframe=False))]
    chunk = 16
    with Stage("features (SIFT)", sum(len(group) for group, _ in groups), quiet=not progress) as stage:
        for group, extraction in groups:
            for start in range(0, len(group), chunk):
                with native_log_to(log_path):
                    pycolmap.extract_features(database_path, traversal.image_dir,
                                              image_names=group[start:start + chunk],
                                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                              extraction_options=extraction, device=pycolmap.Device.cpu)
                stage.advance(len(group[start:start + chunk]))
        # A frame that gave too few features without the upsampled octave (blur, a plain wall) is extracted again
        # as a keyframe: the registration needs features to match (hololens-000: 6 of 162 under 200; one at 85).
        sparse = [n for n, count in zip(groups[1][0], feature_counts(database_path, groups[1][0]))
                  if count < options.frame_min_features]
        if sparse and options.cheaper_frame_sift():
            _forget_features(database_path, sparse)
            with native_log_to(log_path):
                pycolmap.extract_features(database_path, traversal.image_dir, image_names=sparse,
                                          camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                          extraction_options=groups[0][1], device=pycolmap.Device.cpu)
    return stage


def sift_frames(database_path: Path, traversal: Traversal, camera: CameraModel, options: SfmOptions,
                names: list[str], log_path: Path | None = None) -> None:
    """Keyframe SIFT of ``names``, frames the database holds without features (tracked frames whose tracking
    failed)."""
    if not names:
        return
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    if camera.calibrated:
        reader.camera_params = camera.colmap_params_text()
    with native_log_to(log_path):
        pycolmap.extract_features(database_path, traversal.image_dir, image_names=list(names),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=sift_extraction(options, keyframe=True),
                                  device=pycolmap.Device.cpu)


def _forget_features(database_path: Path, names: list[str]) -> None:
    """Remove the keypoints and descriptors of ``names`` from the database (pycolmap has no call for one image's),
    so that COLMAP's extraction, which skips an image that has them, extracts those frames again."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = [(image.image_id,) for image in db.read_all_images() if image.name in set(names)]
    finally:
        db.close()
    with contextlib.closing(sqlite3.connect(database_path)) as connection, connection:
        connection.executemany("DELETE FROM keypoints WHERE image_id = ?", ids)
        connection.executemany("DELETE FROM descriptors WHERE image_id = ?", ids)


def sift_extraction(options: SfmOptions, keyframe: bool = True) -> pycolmap.FeatureExtractionOptions:
    """pycolmap's SIFT options for a keyframe (SfM) or for a frame that is only registered by PnP afterwards."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.sift.peak_threshold = options.sift_peak_threshold
    extraction.sift.max_num_features = options.max_num_features if keyframe else options.frame_max_num_features
    if not keyframe:
        extraction.sift.first_octave = options.frame_first_octave
    return extraction


def read_descriptors(database_path: Path, names: list[str]) -> list[np.ndarray]:
    """SIFT descriptors (uint8, n x 128) of each frame, in the order of ``names``."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        return [np.asarray(db.read_descriptors(ids[name]).data) for name in names]
    finally:
        db.close()


def read_keypoints(database_path: Path, names: list[str]) -> list[np.ndarray]:
    """Keypoint positions (n x 2, COLMAP pixels: top-left pixel centre at 0.5, 0.5), in the order of ``names``."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        return [np.asarray(db.read_keypoints(ids[name]))[:, :2].copy() for name in names]
    finally:
        db.close()


def feature_counts(database_path: Path, names: list[str]) -> list[int]:
    """SIFT features of each frame, in the order of ``names``."""
    return [len(k) for k in read_keypoints(database_path, names)]


class QueryFeatureExtractor:
    """SIFT on a query image, with the map's descriptor (pycolmap's, uint8) for localization.

    ``first_octave=0`` skips the 2x upsampled octave the map was built with: 5x faster on one core
    (60 vs 300 ms at 540x360), losing only the smallest-scale features.
    """

    def __init__(self, max_num_features: int = 4096, peak_threshold: float = 0.002, first_octave: int = 0,
                 num_threads: int = 1) -> None:
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = num_threads
        options.sift.max_num_features = max_num_features
        options.sift.peak_threshold = peak_threshold
        options.sift.first_octave = first_octave
        with native_log_to(Path(os.devnull)):  # glog's "Creating SIFT CPU feature extractor" is not for the console
            self._extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)

    def extract(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints (n, 2) float64 in OpenCV pixels, descriptors (n, 128) uint8)."""
        keypoints, descriptors = self._extractor.extract_from_uint8_array(np.ascontiguousarray(gray))
        xy = pycolmap.keypoints_to_matrix(keypoints)[:, :2].astype(np.float64) - 0.5  # COLMAP -> OpenCV origin
        return xy, np.asarray(descriptors.data, dtype=np.uint8).reshape(-1, 128)
