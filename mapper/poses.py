"""Pose files and similarity alignment.

The pose-file format (``NAME + 16 numbers``, row-major 4x4 **world_from_cam**, the name everything before the
last 16 fields) is read and written by ``export.posefile``; here a user's pose file is read with the input
checks of ``mapper.inputs`` and its errors become InputErrors."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export import posefile
from export.posefile import PoseFileError, parse_pose_text
from mapper.errors import InputError
from mapper.inputs import read_text_input


def read_pose_file(path: str | Path) -> dict[str, np.ndarray]:
    """``{name: 4x4 world_from_cam}`` of a user's pose file; an InputError naming the line for any malformed one."""
    try:
        return parse_pose_text(read_text_input(path, "pose file"), str(path))
    except PoseFileError as error:
        raise InputError(str(error)) from None


def format_pose_lines(poses: dict[str, np.ndarray], names: list[str] | None = None) -> str:
    """``NAME + 16 numbers`` lines that :func:`read_pose_file` reads back (names may hold inner spaces)."""
    try:
        return posefile.format_pose_lines(poses, names)
    except PoseFileError as error:
        raise InputError(str(error)) from None


def match_priors(priors: dict[str, np.ndarray], names: list[str], source: str) -> dict[str, np.ndarray]:
    """The priors of ``names`` (exact names, else the file name alone, as :func:`by_frame_name`), checked before
    any work: at least 3 frames must have one and their centres must span a plane. Refuses with the counts and
    the first unmatched names; warns when only some frames have a prior."""
    matched = by_frame_name(priors, names)
    unmatched = [n for n in names if n not in matched]
    if len(matched) < 3:
        example = ", ".join(list(priors)[:3])
        raise InputError(f"--align-to {source}: only {len(matched)} of the {len(names)} frames have a pose there "
                         f"(it names {len(priors)} frames, e.g. {example}); first frames without one: "
                         f"{', '.join(unmatched[:3])}. The pose file must name the frames as the traversal does "
                         "(e.g. 00003.jpg)")
    check_prior_spread(np.array([pose[:3, 3] for pose in matched.values()]), source)
    if unmatched:
        from mapper.console import warn

        warn(f"--align-to {source}: {len(unmatched)} of the {len(names)} frames have no pose there (first: "
             f"{', '.join(unmatched[:3])}); the alignment uses the other {len(matched)}")
    return matched


def check_prior_spread(centres: np.ndarray, source: str) -> None:
    """An InputError when the prior camera centres (n, 3) lie on a line or a point: no similarity fits them."""
    if np.linalg.matrix_rank(centres - centres.mean(0), tol=1e-6) < 2:
        raise InputError(f"--align-to {source}: the prior camera centres of the frames lie on a line or a point; "
                         "a similarity needs a trajectory that spans at least a plane")


def ground_truth_names(names, reference: dict) -> dict[str, str]:
    """name -> the name of the same frame in ``reference`` (a ground truth): the name itself; else, when no name
    of the ground truth holds a '/', a site name ``LABEL/IMAGE``'s ``IMAGE`` (a build of several walks evaluated
    against one walk's own ground truth: A/00150.jpg and B/00150.jpg are both 00150.jpg). Names without a match
    are left out."""
    bare_truth = not any("/" in key for key in reference)
    found = {}
    for name in names:
        if name in reference:
            found[name] = name
        elif bare_truth and "/" in name and name.split("/", 1)[1] in reference:
            found[name] = name.split("/", 1)[1]
    return found


def by_frame_name(poses: dict[str, np.ndarray], names) -> dict[str, np.ndarray]:
    """``poses`` re-keyed by ``names``: exact names first, else by file name alone (a TUM-style list names
    frames ``rgb/0001.png`` while a pose file may say ``0001.png``), when that is unambiguous."""
    names = list(names)
    exact = {n: poses[n] for n in names if n in poses}
    if len(exact) == len(names):
        return exact
    by_base = {}
    for key, pose in poses.items():
        by_base.setdefault(Path(key).name, []).append(pose)
    for name in names:
        if name not in exact and len(by_base.get(Path(name).name, [])) == 1:
            exact[name] = by_base[Path(name).name][0]
    return exact


@dataclass
class Similarity:
    """``target = scale * rotation @ source + translation``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def matrix(self) -> np.ndarray:
        """3x4 ``[s*R | t]``."""
        return np.hstack([self.scale * self.rotation, self.translation[:, None]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * points @ self.rotation.T + self.translation

    def apply_pose(self, world_from_cam: np.ndarray) -> np.ndarray:
        """A camera pose moved into the target frame (rotation composed, centre transformed, no scale in R)."""
        moved = np.eye(4)
        moved[:3, :3] = self.rotation @ world_from_cam[:3, :3]
        moved[:3, 3] = self.apply(world_from_cam[:3, 3][None])[0]
        return moved


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity (Umeyama 1991) taking ``source`` points onto ``target`` points."""
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if len(source) < 3:
        raise InputError(f"aligning needs at least 3 common frames, found {len(source)}")
    mu_s, mu_t = source.mean(0), target.mean(0)
    s0, t0 = source - mu_s, target - mu_t
    covariance = t0.T @ s0 / len(source)
    U, S, Vt = np.linalg.svd(covariance)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    rotation = U @ D @ Vt
    variance = (s0 ** 2).sum() / len(source)
    if variance <= 1e-18:
        raise InputError("aligning needs frames that moved: all the camera centres coincide")
    scale = float(np.trace(np.diag(S) @ D) / variance) if with_scale else 1.0
    translation = mu_t - scale * rotation @ mu_s
    return Similarity(scale, rotation, translation)


def robust_umeyama(source: np.ndarray, target: np.ndarray, threshold: float | None = None,
                   iterations: int = 3, samples: int = 200, seed: int = 0) -> tuple[Similarity, np.ndarray]:
    """Umeyama, then refit on the centres within ``threshold``.

    Default threshold: 3x the median residual, but never under 2 % of the target trajectory's extent, so
    that a well-fitting map does not lose frames to noise-level residuals.

    The start is the fit of every centre unless a fit of three of them (``samples`` seeded draws, least median
    residual) has a smaller median residual: a few frames far off (a fragment's tail mapped at another scale)
    pull the fit of all of them to a scale near 0, where every residual is the trajectory's radius and none
    stands out (a synthetic 1,000-frame walk: 17 keyframes at 8e5 units collapsed 942 frames into 5e-5 m).
    """
    inliers = np.ones(len(source), dtype=bool)
    sim = umeyama(source, target)
    least_median, its_median = _least_median_fit(source, target, samples, seed)
    if least_median is not None and its_median < _median_residual(sim, source, target):
        sim = least_median
        inliers = np.zeros(len(source), dtype=bool)  # not fitted on any set yet: the first round refits
    extent = float(np.linalg.norm(target.max(0) - target.min(0)))
    for _ in range(iterations):
        residuals = np.linalg.norm(sim.apply(source) - target, axis=1)
        limit = threshold if threshold is not None else max(3.0 * float(np.median(residuals)), 0.02 * extent)
        new = residuals <= limit
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        sim = umeyama(source[inliers], target[inliers])
    return sim, inliers


def _median_residual(sim: Similarity, source: np.ndarray, target: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(sim.apply(source) - target, axis=1)))


def _least_median_fit(source: np.ndarray, target: np.ndarray, samples: int,
                      seed: int) -> tuple[Similarity | None, float]:
    """The similarity of three centres with the least median residual over all (seeded draws), and that median;
    (None, inf) with fewer than 4 centres (then the fit of all is the only one)."""
    if len(source) < 4 or samples < 1:
        return None, np.inf
    rng = np.random.default_rng(seed)
    best, best_median = None, np.inf
    for _ in range(samples):
        pick = rng.choice(len(source), 3, replace=False)
        spread = np.linalg.norm(np.cross(source[pick[1]] - source[pick[0]], source[pick[2]] - source[pick[0]]))
        if spread <= 1e-12:  # three centres on a line fix no rotation about it
            continue
        try:
            sim = umeyama(source[pick], target[pick])
        except InputError:
            continue
        median = _median_residual(sim, source, target)
        if median < best_median:
            best, best_median = sim, median
    return best, best_median


@dataclass
class TrajectoryError:
    """Absolute trajectory error after a Sim3 alignment of estimated onto reference camera centres."""

    rmse: float
    median: float
    max: float
    num_frames: int
    alignment: Similarity
    per_frame: dict[str, float]


def common_centres(estimated: dict[str, np.ndarray], reference: dict[str, np.ndarray], exact: bool = False
                   ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The frames in both (by name, else by file name; ``exact``: by name only, as a site's ``LABEL/IMAGE`` priors
    must be) and their camera centres in each, (n, 3) arrays."""
    reference = reference if exact else by_frame_name(reference, estimated)
    names = sorted(set(estimated) & set(reference))
    return (names, np.array([estimated[n][:3, 3] for n in names]).reshape(-1, 3),
            np.array([reference[n][:3, 3] for n in names]).reshape(-1, 3))


def trajectory_error(estimated: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> TrajectoryError:
    names, source, target = common_centres(estimated, reference)
    if len(names) < 3:
        raise InputError(f"only {len(names)} frames are in both the map and the ground truth; "
                         "check that the pose file names the same frames (e.g. 00003.jpg)")
    sim = umeyama(source, target)
    errors = np.linalg.norm(sim.apply(source) - target, axis=1)
    return TrajectoryError(rmse=float(np.sqrt(np.mean(errors ** 2))), median=float(np.median(errors)),
                           max=float(errors.max()), num_frames=len(names), alignment=sim,
                           per_frame=dict(zip(names, errors.tolist())))
