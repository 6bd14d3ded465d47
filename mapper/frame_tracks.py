"""The frames between keyframes, followed by optical flow from the keyframes' SIFT keypoints instead of SIFT of
their own (``SfmOptions.frame_matching = "tracks"``, docs/sfm.md "Keyframes"). OpenCV and numpy only: the database
side is :mod:`mapper.sfm.tracked`.

For each run of frames between two keyframes K0 and K1 (recording order):

* K0's keypoints are tracked forward, frame by frame, to K1's frame, and K1's keypoints backward to K0's, with
  pyramidal LK (``cv2.calcOpticalFlowPyrLK``, the live tracker's kind of tracking); a point survives a step when
  LK finds it, LK back from where it landed returns within ``max_forward_backward_px`` of where it started, it
  stays inside the image, and it is an inlier of that frame pair's fundamental matrix (RANSAC,
  ``ransac_px``). A lost point stays lost: a frame's tracked points are those that survived every step from
  their keyframe to it;
* in each frame between, a forward and a backward point that are each other's nearest within ``merge_px`` are
  one keypoint, seen in both keyframes: a track K0 - frames - K1 with the keyframes' parallax, which the
  registration's triangulation turns into points SIFT matching of K0 and K1 missed;
* each frame's keypoints are its surviving points; its matches are with K0 (the forward points), with K1 (the
  backward points) and with the next frame of the run (points of the same keyframe keypoint).

A frame where fewer than ``min_tracked`` points survive (a cut, a blur, a corrupted frame) is reported, not
tracked: the features step gives it SIFT of its own and the registration matches it as before.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree


@dataclass(kw_only=True)
class FrameTrackOptions:
    """How the frames between keyframes are tracked from the keyframes' keypoints."""

    window: int = 21  # LK window, pixels (OpenCV's default; the live tracker's 7 is for FAST corners, not SIFT blobs)
    levels: int = 3  # pyramid levels above the image (OpenCV's default): flow up to ~100 px between frames
    max_iterations: int = 30  # LK iterations per level (OpenCV's default)
    epsilon: float = 0.01  # LK's convergence, pixels (OpenCV's default)
    # Forward then backward LK must come back this close (pixels): the usual check against drift on edges and
    # occlusions; at 0.5 the tracked positions stay within the SIFT keypoints' own precision.
    max_forward_backward_px: float = 0.5
    ransac_px: float = 1.0  # fundamental-matrix RANSAC threshold per frame pair, pixels (as COLMAP's 4 px is for SIFT)
    ransac_confidence: float = 0.999
    merge_px: float = 1.0  # a forward and a backward point this close in one frame are one keypoint of both keyframes
    # Fewer surviving points than this: the frame gets SIFT of its own instead (the registration needs 100 keypoints
    # and 25 PnP inliers; a tracked frame between hololens-000 keyframes keeps thousands).
    min_tracked: int = 200
    seed: int = 0  # OpenCV's RNG before each RANSAC: the same frames give the same tracks


@dataclass
class TrackedFrame:
    """One frame between keyframes: its keypoints (the tracked positions, OpenCV pixels) and where each came from."""

    name: str
    xy: np.ndarray  # (n, 2) float64
    before: np.ndarray  # (n,) int64: the keypoint of the keyframe before it this point was tracked from, or -1
    after: np.ndarray  # (n,) int64: the keypoint of the keyframe after it, or -1
    keyframe_before: str
    keyframe_after: str

    def source(self) -> tuple[np.ndarray, np.ndarray]:
        """(keyframe 0 = before / 1 = after, its keypoint) each keypoint's descriptor is copied from: the keyframe
        before when it has one (forward points and merged ones), else the keyframe after."""
        from_before = self.before >= 0
        return np.where(from_before, 0, 1), np.where(from_before, self.before, self.after)


@dataclass
class FrameTracks:
    """Every run of frames between keyframes, tracked: the frames, their matches and the frames left to SIFT."""

    frames: dict[str, TrackedFrame] = field(default_factory=dict)
    # (name a, name b, (m, 2) int64 keypoint indices a -> b), a before b in recording order
    matches: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    untracked: dict[str, int] = field(default_factory=dict)  # frames left to SIFT: their surviving points

    def figures(self) -> dict:
        counts = [len(f.xy) for f in self.frames.values()]
        merged = [int(np.sum((f.before >= 0) & (f.after >= 0))) for f in self.frames.values()]
        return {"tracked_frames": len(self.frames), "untracked_frames": len(self.untracked),
                "median_tracked_points": int(np.median(counts)) if counts else 0,
                "median_points_of_both_keyframes": int(np.median(merged)) if merged else 0,
                "matched_pairs": len(self.matches)}


def lk_step(previous: np.ndarray, current: np.ndarray, xy: np.ndarray, options: FrameTrackOptions
            ) -> tuple[np.ndarray, np.ndarray]:
    """``xy`` (n, 2, OpenCV pixels) of ``previous`` tracked into ``current``: (positions (n, 2), survived (n,)):
    LK forward, back, the forward-backward check, inside the image, the fundamental matrix's inliers."""
    n = len(xy)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    params = dict(winSize=(options.window, options.window), maxLevel=options.levels,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, options.max_iterations, options.epsilon))
    start = np.ascontiguousarray(xy, np.float32).reshape(-1, 1, 2)
    forward, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, start, None, **params)
    forward = forward.reshape(-1, 2).astype(np.float64)
    height, width = current.shape[:2]
    alive = ((status.ravel() == 1) & (forward[:, 0] >= 0) & (forward[:, 1] >= 0) & (forward[:, 0] <= width - 1)
             & (forward[:, 1] <= height - 1))
    index = np.flatnonzero(alive)
    if len(index):  # back only from where LK found a point (a third to a half of SIFT's blobs are not)
        back, back_status, _ = cv2.calcOpticalFlowPyrLK(
            current, previous, np.ascontiguousarray(forward[index], np.float32).reshape(-1, 1, 2), None, **params)
        returned = (back_status.ravel() == 1) & (
            np.linalg.norm(back.reshape(-1, 2).astype(np.float64) - xy[index], axis=1)
            <= options.max_forward_backward_px)
        alive[index[~returned]] = False
    index = np.flatnonzero(alive)
    if len(index) >= 8:
        cv2.setRNGSeed(options.seed)
        _, inlier = cv2.findFundamentalMat(xy[index], forward[index], cv2.FM_RANSAC, options.ransac_px,
                                           options.ransac_confidence)
        if inlier is None:  # RANSAC found no model: nothing of this pair is trusted
            alive[:] = False
        else:
            alive[index[inlier.ravel() == 0]] = False
    else:
        alive[:] = False  # too few to check their geometry: a lost view
    return forward, alive


def _track_chain(images: Sequence[np.ndarray], xy: np.ndarray, options: FrameTrackOptions
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``xy`` of ``images[0]`` tracked through ``images[1:]``: per later image, (the indices of ``xy`` that
    survived every step so far, their positions). Identical positions (SIFT's orientations of one blob) are
    tracked once."""
    unique, inverse = np.unique(np.asarray(xy, np.float64).reshape(-1, 2), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    alive = np.arange(len(unique))
    position = unique
    out = []
    for previous, current in zip(images[:-1], images[1:]):
        moved, survived = lk_step(previous, current, position, options)
        alive, position = alive[survived], moved[survived]
        # back to every keypoint of each surviving position
        of_unique = np.full(len(unique), -1, np.int64)
        of_unique[alive] = np.arange(len(alive))
        rows = of_unique[inverse]
        keep = np.flatnonzero(rows >= 0)
        out.append((keep, position[rows[keep]]))
    return out


def _merge(forward: tuple[np.ndarray, np.ndarray], backward: tuple[np.ndarray, np.ndarray], merge_px: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame's keypoints from its forward points (keyframe-before keypoints, positions) and backward points:
    mutual nearest pairs within ``merge_px`` become one keypoint (their mean position). (xy, before, after)."""
    (f_ids, f_xy), (b_ids, b_xy) = forward, backward
    f_match = np.full(len(f_ids), -1, np.int64)
    if len(f_ids) and len(b_ids):
        to_b, b_of_f = cKDTree(b_xy).query(f_xy, distance_upper_bound=merge_px)
        _, f_of_b = cKDTree(f_xy).query(b_xy)
        found = np.flatnonzero(np.isfinite(to_b))
        mutual = found[f_of_b[b_of_f[found]] == found]
        f_match[mutual] = b_of_f[mutual]
    merged = f_match >= 0
    merged_b = np.zeros(len(b_ids), bool)
    merged_b[f_match[merged]] = True
    f_xy = np.array(f_xy, np.float64).reshape(-1, 2)
    f_xy[merged] = (f_xy[merged] + b_xy[f_match[merged]]) / 2
    f_after = np.full(len(f_ids), -1, np.int64)
    f_after[merged] = b_ids[f_match[merged]]
    xy = np.vstack([f_xy, np.asarray(b_xy, np.float64).reshape(-1, 2)[~merged_b]])
    before = np.concatenate([f_ids, np.full(int((~merged_b).sum()), -1)]).astype(np.int64)
    after = np.concatenate([f_after, b_ids[~merged_b]]).astype(np.int64)
    return xy, before, after


def _pair_matches(ids_a: np.ndarray, ids_b: np.ndarray) -> np.ndarray:
    """(m, 2) keypoint indices of a and b that hold the same keyframe keypoint (ids >= 0)."""
    rows_a, rows_b = np.flatnonzero(ids_a >= 0), np.flatnonzero(ids_b >= 0)
    _, at_a, at_b = np.intersect1d(ids_a[rows_a], ids_b[rows_b], assume_unique=False, return_indices=True)
    return np.column_stack([rows_a[at_a], rows_b[at_b]]).astype(np.int64)


def _unique_pairs(pairs: np.ndarray) -> np.ndarray:
    """One match per keypoint on each side (the first wins): a keypoint's track must not fork."""
    if not len(pairs):
        return pairs.reshape(0, 2)
    _, first_a = np.unique(pairs[:, 0], return_index=True)
    pairs = pairs[np.sort(first_a)]
    _, first_b = np.unique(pairs[:, 1], return_index=True)
    return pairs[np.sort(first_b)]


def track_run(images: Sequence[np.ndarray], names: Sequence[str], keypoints_before: np.ndarray,
              keypoints_after: np.ndarray, options: FrameTrackOptions) -> FrameTracks:
    """One run: ``images``/``names`` from the keyframe before to the keyframe after (both included, at least three),
    grey uint8; the two keyframes' keypoints (OpenCV pixels). The frames between, tracked, with their matches."""
    result = FrameTracks()
    # per frame between, in order: from the keyframe before, and from the keyframe after
    forward = _track_chain(images[:-1], keypoints_before, options)
    backward = _track_chain(images[:0:-1], keypoints_after, options)[::-1]
    inner = list(range(1, len(images) - 1))
    frames: dict[int, TrackedFrame] = {}
    for i in inner:
        xy, before, after = _merge(forward[i - 1], backward[i - 1], options.merge_px)
        if len(xy) < options.min_tracked:
            result.untracked[names[i]] = len(xy)
            continue
        frames[i] = TrackedFrame(name=names[i], xy=xy, before=before, after=after, keyframe_before=names[0],
                                 keyframe_after=names[-1])
    for i, frame in frames.items():
        result.frames[frame.name] = frame
        result.matches.append((names[0], frame.name, _unique_pairs(_pair_matches_keyframe(frame.before))))
        following = frames.get(i + 1)
        if following is not None:
            pairs = np.vstack([_pair_matches(frame.before, following.before),
                               _pair_matches(frame.after, following.after)])
            result.matches.append((frame.name, following.name, _unique_pairs(pairs)))
        result.matches.append((frame.name, names[-1], _unique_pairs(_pair_matches_keyframe(frame.after)[:, ::-1])))
    return result


def _pair_matches_keyframe(ids: np.ndarray) -> np.ndarray:
    """(m, 2): (keyframe keypoint, frame keypoint) of a frame's points tracked from that keyframe."""
    rows = np.flatnonzero(ids >= 0)
    return np.column_stack([ids[rows], rows]).astype(np.int64)


def track_between_keyframes(names: Sequence[str], keyframes: Sequence[str], read_gray: Callable[[str], np.ndarray],
                            keyframe_keypoints: Callable[[str], np.ndarray],
                            options: FrameTrackOptions | None = None,
                            advance: Callable[[int], None] | None = None) -> FrameTracks:
    """Every run of frames between two keyframes of ``names`` (recording order) tracked (:func:`track_run`).
    ``read_gray(name)``: the frame's grey pixels; ``keyframe_keypoints(name)``: a keyframe's keypoints (n, 2,
    OpenCV pixels). Frames before the first keyframe or after the last (none in a build: both ends are keyframes)
    are left untracked. ``advance(count)``: called with the frames each run covered (a progress bar)."""
    options = options or FrameTrackOptions()
    chosen = set(keyframes)
    positions = [i for i, n in enumerate(names) if n in chosen]
    result = FrameTracks()
    for i, name in enumerate(names):
        if name not in chosen and (not positions or i < positions[0] or i > positions[-1]):
            result.untracked[name] = 0
    for start, end in zip(positions[:-1], positions[1:]):
        if end - start < 2:
            continue
        run_names = list(names[start:end + 1])
        run = track_run([read_gray(n) for n in run_names], run_names, keyframe_keypoints(run_names[0]),
                        keyframe_keypoints(run_names[-1]), options)
        result.frames.update(run.frames)
        result.matches.extend(run.matches)
        result.untracked.update(run.untracked)
        if advance is not None:
            advance(end - start - 1)
    return result
