"""Step 1, features: frames imported in recording order (deterministic image ids), SIFT into the
database; the database's descriptors and keypoints read back; SIFT on a single query image."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to
from mapper.traversal import Traversal
from mapper.sfm.options import SfmOptions



def extract_features(database_path: Path, traversal: Traversal, camera: CameraModel, options: SfmOptions,
                     log_path: Path | None = None, progress: bool = True,
                     names: list[str] | None = None, append: bool = False) -> Stage:
    """Import the frames (one camera, ids in recording order) and extract SIFT into ``database_path``.
    ``names``: the frames to import, in recording order (None: every frame of the traversal). ``append``: add
    them to an existing database (its one camera, ids after its images': the frames registered after the
    keyframes' SfM) instead of starting a new one."""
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
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.peak_threshold = options.sift_peak_threshold
    with native_log_to(log_path):
        pycolmap.Database.open(database_path).close()
        pycolmap.import_images(database_path, traversal.image_dir, pycolmap.CameraMode.SINGLE, names, reader)
    chunk = 16
    with Stage("features (SIFT)", len(names), quiet=not progress) as stage:
        for start in range(0, len(names), chunk):
            with native_log_to(log_path):
                pycolmap.extract_features(database_path, traversal.image_dir, image_names=names[start:start + chunk],
                                          camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                          extraction_options=extraction, device=pycolmap.Device.cpu)
            stage.advance(len(names[start:start + chunk]))
    return stage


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
