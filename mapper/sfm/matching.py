"""Step 2, matching: a bounded number of pairs per frame (a sequential window, a few long links, loop candidates
from retrieval, :mod:`mapper.retrieval`), matched and geometrically verified in blocks; the verified pairs read
back with the triangulation angle of the candidates for an initial pair."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to
from mapper.errors import LmapError
from mapper.retrieval import loop_candidates
from mapper.sfm.options import CALIBRATED, UNCALIBRATED, SfmOptions



def sequential_pairs(num_frames: int, overlap: int, long_links: int) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of recording positions: the next ``overlap`` frames, plus the first ``long_links``
    of i + 2^k beyond them (i + 16, i + 32 for a window of 12). At most ``overlap + long_links`` pairs per frame."""
    pairs = set()
    for i in range(num_frames):
        for j in range(i + 1, min(num_frames, i + overlap + 1)):
            pairs.add((i, j))
        step, links = 1, 0
        while links < long_links and i + step < num_frames:
            if step > overlap:
                pairs.add((i, i + step))
                links += 1
            step *= 2
    return sorted(pairs)


def pair_budget(options: SfmOptions) -> tuple[int, int]:
    """(pairs per frame in all, loop candidates per frame): retrieval gets what the window and the long links leave
    of ``pairs_per_frame``, at most ``retrieval.num_neighbors``."""
    fixed = options.sequential_overlap + options.long_links
    if options.sequential_overlap < 1 or options.long_links < 0 or fixed > options.pairs_per_frame:
        raise LmapError(f"matching budget: pairs_per_frame {options.pairs_per_frame} must hold the sequential window "
                        f"({options.sequential_overlap}, at least 1) and the long links ({options.long_links}, at "
                        f"least 0); raise pairs_per_frame or shrink the window")
    return options.pairs_per_frame, min(options.retrieval.num_neighbors, options.pairs_per_frame - fixed)


class DatabaseDescriptors(Sequence):
    """The frames' SIFT descriptors (uint8, n x 128), read from the database one frame at a time on indexing, so
    that retrieval never holds the whole walk's descriptors (4096 x 128 bytes a frame: 1.5 GB at 3,000 frames)."""

    def __init__(self, db: pycolmap.Database, names: list[str]):
        ids = {image.name: image.image_id for image in db.read_all_images()}
        self._db = db
        self._ids = [ids[name] for name in names]

    def __len__(self) -> int:
        return len(self._ids)

    def __getitem__(self, i):
        return np.asarray(self._db.read_descriptors(self._ids[i]).data)


def match_walk(database_path: Path, names: list[str], options: SfmOptions, work_dir: Path,
               log_path: Path | None = None, progress: bool = True) -> tuple[Stage, dict]:
    """Sequential + loop-closure pairs of ``names`` (in recording order), at most ``pairs_per_frame`` per frame,
    matched and verified. Returns the stage and pair counts."""
    budget, num_loops = pair_budget(options)
    sequential = sequential_pairs(len(names), options.sequential_overlap, options.long_links)
    t0 = time.perf_counter()
    with native_log_to(log_path), contextlib.closing(pycolmap.Database.open(database_path)) as db:
        loops = loop_candidates(DatabaseDescriptors(db, names), options.retrieval, num_neighbors=num_loops)
    retrieval_seconds = time.perf_counter() - t0
    pairs = sorted(set(sequential) | {(i, j) for i, j, _ in loops})
    if len(pairs) > budget * len(names):  # each frame owns its window, its links and its own candidates
        raise LmapError(f"internal: {len(pairs)} pairs exceed the budget of {budget} x {len(names)} frames")
    work_dir.mkdir(parents=True, exist_ok=True)
    pairs_file = work_dir / "pairs.txt"
    stage = match_pairs(database_path, names, [(names[i], names[j]) for i, j in pairs], options, pairs_file,
                        "matching", log_path, progress)
    pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs), encoding="utf-8")
    verified = read_pair_stats(database_path)
    position = {name: i for i, name in enumerate(names)}
    loop_set = {(i, j) for i, j, _ in loops}
    verified_loops = sum(1 for p in verified.values()
                         if (position[p.name1], position[p.name2]) in loop_set
                         or (position[p.name2], position[p.name1]) in loop_set)
    counts = {"sequential_pairs": len(sequential), "loop_candidates": len(loops), "pairs_matched": len(pairs),
              "pair_budget": budget * len(names), "verified_pairs": len(verified),
              "verified_loop_pairs": verified_loops, "retrieval_seconds": round(retrieval_seconds, 2)}
    return stage, counts


def match_pairs(database_path: Path, names: list[str], pairs: list[tuple[str, str]], options: SfmOptions,
                pairs_file: Path, label: str, log_path: Path | None = None, progress: bool = True) -> Stage:
    """Match and verify ``pairs`` of frame names (all in ``names``) in blocks of ``match_block_size``, one progress
    bar called ``label``; the pairs go to COLMAP through ``pairs_file`` (names with spaces aliased)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = options.min_pair_inliers
    verification.ransac.random_seed = options.seed
    pycolmap.set_random_seed(options.seed)
    with Stage(label, len(pairs), quiet=not progress) as stage, _pair_file_names(database_path, names) as listed:
        alias = dict(zip(names, listed))
        for start in range(0, len(pairs), options.match_block_size):
            block = pairs[start:start + options.match_block_size]
            pairs_file.write_text("".join(f"{alias[a]} {alias[b]}\n" for a, b in block), encoding="utf-8")
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_file)
            with native_log_to(log_path):
                pycolmap.match_image_pairs(database_path, matching_options=matching, pairing_options=pairing,
                                           verification_options=verification, device=pycolmap.Device.cpu)
            stage.advance(len(block))
    return stage


def _needs_pair_alias(name: str) -> bool:
    """COLMAP's pairs file splits each line at spaces and skips lines that start with '#'."""
    return name.startswith("#") or any(c.isspace() for c in name)


@contextlib.contextmanager
def _pair_file_names(database_path: Path, names: list[str]) -> Iterator[list[str]]:
    """The names to write in COLMAP's pairs file for ``names``, in their order.

    COLMAP reads that file as ``NAME1 NAME2`` split at spaces (colmap/feature/pairing.cc), so a frame named
    ``frame 1.png`` would match nothing and the build would end with "no verified pairs". While the block runs,
    such a frame's image in the database is renamed to an alias without spaces (``lmap-pair-alias-ID``); its
    real name is restored afterwards, also when matching fails. Names without spaces are used as they are.
    """
    if not any(_needs_pair_alias(n) for n in names):
        yield names
        return
    db = pycolmap.Database.open(database_path)
    try:
        images = {image.name: image for image in db.read_all_images()}
        taken = set(images)
        aliases: dict[str, str] = {}
        for name in names:
            if _needs_pair_alias(name):
                alias = f"lmap-pair-alias-{images[name].image_id}"
                while alias in taken:
                    alias += "_"
                taken.add(alias)
                aliases[name] = alias
                images[name].name = alias
                db.update_image(images[name])
    finally:
        db.close()
    try:
        yield [aliases.get(n, n) for n in names]
    finally:
        db = pycolmap.Database.open(database_path)
        try:
            for name, alias in aliases.items():
                image = db.read_image_with_name(alias)
                image.name = name
                db.update_image(image)
        finally:
            db.close()


@dataclass
class PairStat:
    """A geometrically verified pair from the database."""

    image_id1: int
    image_id2: int
    name1: str
    name2: str
    inliers: np.ndarray  # (n, 2) keypoint indices
    config: int  # pycolmap.TwoViewGeometryConfiguration
    tri_angle_deg: float | None  # median triangulation angle of the verified relative pose (None: not measured)

    @property
    def num_inliers(self) -> int:
        return len(self.inliers)


def read_pair_stats(database_path: Path) -> dict[tuple[int, int], PairStat]:
    """Every verified pair; the triangulation angle is filled in later, only for initial-pair candidates."""
    db = pycolmap.Database.open(database_path)
    try:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    stats = {}
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        inliers = np.asarray(geometry.inlier_matches)
        if len(inliers) == 0:
            continue
        stats[(id1, id2)] = PairStat(id1, id2, names[id1], names[id2], inliers, int(geometry.config), None)
    return stats


def measure_triangulation_angles(stats: dict[tuple[int, int], PairStat], database_path: Path,
                                 camera: CameraModel, min_inliers: int) -> None:
    """Median triangulation angle (degrees) of each general pair with ``min_inliers``, from its relative pose.

    COLMAP does not store the angle in the database, so it is measured here with OpenCV's essential
    matrix + cheirality check on the verified inliers (the camera's intrinsics; a guess when uncalibrated).
    """
    import cv2  # only this measurement needs OpenCV

    K = camera.opencv_K()
    candidates = [p for p in stats.values() if p.config in (CALIBRATED, UNCALIBRATED) and p.num_inliers >= min_inliers
                  and p.tri_angle_deg is None]
    db = pycolmap.Database.open(database_path)
    try:
        keypoints: dict[int, np.ndarray] = {}
        for pair in candidates:
            for image_id in (pair.image_id1, pair.image_id2):
                if image_id not in keypoints:
                    keypoints[image_id] = np.asarray(db.read_keypoints(image_id))[:, :2] - 0.5  # to OpenCV pixels
            p1 = keypoints[pair.image_id1][pair.inliers[:, 0]]
            p2 = keypoints[pair.image_id2][pair.inliers[:, 1]]
            E, mask = cv2.findEssentialMat(p1, p2, K, cv2.RANSAC, 0.999, 1.0)
            if E is None or E.shape != (3, 3):
                continue
            _, R, t, good, X = cv2.recoverPose(E, p1, p2, K, distanceThresh=1e4, mask=mask.copy())
            front = good.ravel() > 0
            if front.sum() < 10:
                continue
            X = (X[:3] / X[3]).T[front]
            center2 = -R.T @ t.ravel()
            ray1 = X / np.linalg.norm(X, axis=1, keepdims=True)
            ray2 = X - center2
            ray2 /= np.linalg.norm(ray2, axis=1, keepdims=True)
            pair.tri_angle_deg = float(np.degrees(np.median(np.arccos(np.clip((ray1 * ray2).sum(1), -1, 1)))))
    finally:
        db.close()
