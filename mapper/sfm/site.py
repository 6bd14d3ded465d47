"""Many walks, one site map: the join of walks that were each built on their own.

Every walk is first mapped alone (features, keyframe matches, SfM, the other frames registered by PnP). The join:

1. :func:`site_database` — one COLMAP database over every part (a walk, or in an extend the earlier site model),
   images renamed to site names (``LABEL/IMAGE``), one camera per walk, ids in sorted site-name order (the same
   walks given in another order give the same ids), their keypoints, descriptors, matches and geometries;
2. :func:`match_across_walks` — retrieval over every part's keyframes (one vocabulary for the site), each keyframe's
   best keyframes of OTHER walks (non-maximum suppression along each walk's time), matched and verified;
3. :func:`join_walks` — each part's own model in site names and ids, placed greedily by a robust Sim3 from 3-D
   point correspondences through EVERY verified cross-walk match (:func:`mapper.sfm.bridging.place_fragments`,
   the fragments' own bridging): walks that see a place only from the other direction share no frame and few
   nearby views, so no subset of the matches is enough. Parts joined by accepted bridges are a component; the
   component with the most frames (an extend: the earlier site's) is the site model. Its parts' FULL models
   (points and tracks) are moved into the base's frame and combined, cross-walk tracks merged and extended from the site database's matches with
   every pose fixed (:func:`mapper.sfm.triangulate.triangulate_registered`); a joined walk's keyframes its own
   model lacks (a fragment its bridging left out) registered by PnP through their verified pairs with the site
   model (another walk's frames place them) when their own walk's matches agree; then one bounded global bundle
   adjustment with free poses (:func:`mapper.sfm.bridging.adjust_globally`; two frames of the base fixed, so an
   extend keeps the earlier map's frame). The earlier model is re-adjusted, never rebuilt. A new walk no bridge
   reaches, alone in its component, is never forced in whole: only its keyframes that the same PnP places one by
   one against the site model come in (``SiteOptions.place_unjoined``; it is then joined "piecewise"); with none
   placed, none of its frames is in the site model.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from mapper.console import native_log_to
from mapper.errors import LmapError
from mapper.inputs import natural_key
from mapper.retrieval import word_histograms
from mapper.sfm.bridging import adjust_globally, place_fragments
from mapper.sfm.matching import DatabaseDescriptors, match_pairs, read_pair_stats
from mapper.sfm.options import SfmOptions
from mapper.sfm.pose import estimate_absolute_pose
from mapper.sfm.register import _add_frame, _correspondences, _point_ids, _read_walk
from mapper.sfm.triangulate import triangulate_registered


@dataclass(kw_only=True)
class SiteOptions:
    """How walks are joined into one site model."""

    # Candidate keyframes of other walks per keyframe: a place seen from the other direction ranks below the
    # similar-looking places, so more than loop retrieval's 6; each costs one pair (~15-35 ms). hololens-000 split
    # in two (137 keyframes): 1,213 pairs, 58 verified; 5 would match 612 pairs holding 47 of those 58.
    neighbors: int = 10
    # A candidate closer than this (keyframe positions in its own walk) to a better candidate of the same walk is
    # dropped, so that the candidates are several places, not one place's neighbours (keyframes are a few frames
    # apart: 5 keyframes span about loop retrieval's nms_radius of 10 frames). 1 turns it off (hololens-000 split:
    # 1,072 pairs holding 45 of the 58).
    nms_frames: int = 5
    min_inliers: int = 20  # Sim3 inliers (3-D correspondences) a walk needs to join (as SfmOptions.bridge_min_inliers)
    # Ceres iterations of each of the global adjustment's two solves: the parts are adjusted already, the join
    # only settles the seams (SfmOptions.segment_ba_max_iterations: the same ATE at 20 as at Ceres' 100; the
    # hololens-000 split: 0.0396 m in 10 s, 50 iterations 0.0397 m in 17 s).
    ba_max_iterations: int = 20
    refine_intrinsics: bool = False  # each walk's camera is as its own build left it (calibrated or refined there)
    merge_max_error_px: float = 4.0  # reprojection error a merged or extended cross-walk track may have (as PnP's)
    merge_min_angle_deg: float = 1.5  # triangulation angle a new or changed point needs (COLMAP's mapper filter)
    # Match chains followed to find a keypoint's other views while merging tracks (as RegistrationOptions): through
    # a walk's own keyframe matches a cross-walk match reaches that walk's other views of the point.
    transitivity: int = 2
    # The site registration (mapper.site_steps): frames a joined walk's own model lacked, registered by PnP against
    # the walk's frames in the site model, in rounds (each round's frames are the next one's neighbours: a stretch
    # its walk could not map, e.g. hololens-000 B's turn at 175-187, is closed from both ends in 5 rounds). More
    # neighbours than a walk's registration (2): the frames next to such a stretch are few and weak.
    registration_neighbours: int = 8
    registration_frame_pairs: int = 3  # the next frames to register each frame is matched with (the walk's: 1)
    registration_rounds: int = 8  # at most; a round that registers nothing ends them
    # A keyframe of a joined walk that its own model lacks (a fragment its bridging left out) is registered by PnP
    # against the site model through its verified pairs (another walk's frames, its own walk's), and kept only if
    # its own walk's verified matches with registered frames agree with the pose (the median over those frames of
    # each pair's median Sampson distance). Without that check three hololens-000 keyframes were placed 0.5-2.9 m
    # off through a similar place 3 m away (ATE 0.19 m); with it none (ATE 0.0396 m, 17 keyframes placed).
    pnp_max_error_px: float = 4.0  # PnP inlier threshold and the agreement's, pixels (as RegistrationOptions)
    pnp_min_inliers: int = 25  # PnP inliers it needs (as RegistrationOptions; 40: 15 placed, ATE 0.0392 m)
    pnp_min_inlier_ratio: float = 0.2  # share of its 2-D/3-D correspondences (as RegistrationOptions)
    # PnP inliers a keyframe needs when none of its own walk's registered frames can check its pose (the first
    # keyframe placed of a fragment its walk left out): twice pnp_min_inliers, the agreement check's stand-in.
    pnp_min_inliers_unvouched: int = 50
    pnp_rounds: int = 10  # rounds of it (each round's new keyframes triangulated, so the next can use their points)
    # A walk whose own model does not join (no bridge, or one under min_inliers) still gets the keyframes the site
    # model can place one by one by the same PnP (the first through pnp_min_inliers_unvouched, the next checked
    # against those of its walk already placed); with one placed it is joined, and the site registration adds its
    # other frames. A walk whose own map broke where the other walks look (hololens-000 B with a landmark painted
    # out of it: 19 Sim3 inliers, under 20) is then in the map frame by frame instead of not at all.
    place_unjoined: bool = True


@dataclass(kw_only=True)
class SitePart:
    """One piece the join places: one walk's own model, or (lmap extend) the earlier site model holding several walks."""

    labels: list[str]  # the walks it holds (one for a walk part)
    model: Path  # its COLMAP model folder
    database: Path  # COLMAP database with its images' keypoints, descriptors, matches, two-view geometries
    prefix: str | None  # "LABEL/" put before every image name of model+database (a walk part); None: already site names
    keyframes: list[str]  # its keyframes' names as in `database` (bare for a walk part), recording order per walk
    # Folder the names (as in `database`) are relative to (for colours); for a part with prefix None (earlier
    # site) a folder holding LABEL/ subfolders or symlinks, unless walk_image_dirs names each walk's own folder.
    image_dir: Path | None
    walk_image_dirs: dict[str, Path] = field(default_factory=dict)  # label -> its frames' folder (prefix None)
    # False for the earlier site's part in an extend: no cross-walk pairs are matched between two parts that are
    # both not new (their pairs are in the database already).
    new: bool = True

    def site_name(self, name: str) -> str:
        return (self.prefix or "") + name

    def walk_of(self, site_name: str) -> str:
        """The walk label of one of this part's images (by site name)."""
        if self.prefix is not None:
            return self.labels[0]
        label = site_name.split("/", 1)[0]
        if "/" not in site_name or label not in self.labels:
            raise LmapError(f"{self.database}: image {site_name!r} is not named LABEL/IMAGE with one of the part's "
                            f"walks ({', '.join(self.labels)}); an earlier site's images carry their walk's label")
        return label


@dataclass
class SiteJoin:
    """What :func:`join_walks` made."""

    reconstruction: pycolmap.Reconstruction  # the site model: the largest component, site names, one camera per walk
    # Per walk: label, frames (registered in its own model), registered (in the site model), component (int id,
    # 0 = the site model's), joined (shares its component with another walk, or placed piecewise into component 0:
    # then also piecewise True), reason (why it is where it is).
    walks: list[dict]
    # id, labels, frames (registered in the walks' own models; a piecewise walk's: those placed at the join), base
    # (the part kept fixed)
    components: list[dict]
    bridges: list[dict]  # each attempted walk-to-walk Sim3: walk, to, correspondences, inliers, accepted
    seconds: dict = field(default_factory=dict)  # wall seconds: "load", "placement", "combine", "tracks", "adjustment"
    counts: dict = field(default_factory=dict)  # points before and after the track merge and the adjustment


def _sorted_parts(parts: list[SitePart]) -> list[SitePart]:
    """The parts by their smallest label (the order the join works in, whatever order they were given), checked."""
    if not parts:
        raise LmapError("a site join needs at least one walk")
    labels = [label for part in parts for label in part.labels]
    if len(set(labels)) != len(labels) or any(not part.labels for part in parts):
        raise LmapError(f"walk labels must be unique across the site and every part must hold one: {labels}")
    for part in parts:
        if part.prefix is not None and len(part.labels) != 1:
            raise LmapError(f"a walk part (prefix {part.prefix!r}) holds one walk, not {part.labels}")
    return sorted(parts, key=lambda part: min(part.labels))


def _site_order(name: str) -> tuple:
    return (natural_key(name), name)


def site_database(parts: list[SitePart], site_db: Path) -> None:
    """A new COLMAP database at site_db holding every part's cameras (one per walk, new ids), images renamed to site names
    (prefix + name), keypoints, descriptors, matches and two-view geometries (image ids remapped). Order-independent:
    parts and images in sorted site-name order, so the same walks in another order give the same ids."""
    parts = _sorted_parts(parts)
    site_db = Path(site_db)
    for suffix in ("", "-wal", "-shm"):
        Path(f"{site_db}{suffix}").unlink(missing_ok=True)
    site_db.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        sources = []
        for part in parts:
            if not Path(part.database).is_file():
                raise LmapError(f"walk {', '.join(part.labels)}: no database at {part.database}; build the walk first")
            sources.append(stack.enter_context(contextlib.closing(pycolmap.Database.open(part.database))))
        entries = []  # (site name, part index, the part's image)
        for k, db in enumerate(sources):
            for image in db.read_all_images():
                name = parts[k].site_name(image.name)
                # An earlier site's database holds every walk it was built from; a walk it did not join is a part
                # of its own now (its walk's database), so only the walks the part holds are taken from it.
                if parts[k].prefix is None and name.split("/", 1)[0] not in parts[k].labels:
                    continue
                entries.append((name, k, image))
        entries.sort(key=lambda entry: _site_order(entry[0]))
        names = [entry[0] for entry in entries]
        if len(set(names)) != len(names):
            duplicate = next(n for n in names if names.count(n) > 1)
            raise LmapError(f"two walks give the site image name {duplicate!r}; give the walks distinct labels")
        # One camera per (part, camera), numbered by its first image in site-name order.
        camera_ids: dict[tuple[int, int], int] = {}
        for _, k, image in entries:
            camera_ids.setdefault((k, image.camera_id), len(camera_ids) + 1)
        image_ids = {(k, image.image_id): i + 1 for i, (_, k, image) in enumerate(entries)}
        out = stack.enter_context(contextlib.closing(pycolmap.Database.open(site_db)))
        for (k, old_id), new_id in camera_ids.items():
            camera = sources[k].read_camera(old_id)
            camera.camera_id = new_id
            out.write_camera(camera, use_camera_id=True)
            rig = pycolmap.Rig()
            rig.rig_id = new_id
            rig.add_ref_sensor(camera.sensor_id)
            out.write_rig(rig, use_rig_id=True)
        for site_name, k, image in entries:
            new_id = image_ids[(k, image.image_id)]
            site_image = pycolmap.Image(name=site_name, camera_id=camera_ids[(k, image.camera_id)], image_id=new_id)
            frame = pycolmap.Frame()
            frame.frame_id = new_id
            frame.rig_id = site_image.camera_id
            frame.add_data_id(site_image.data_id)
            out.write_frame(frame, use_frame_id=True)
            site_image.frame_id = new_id
            out.write_image(site_image, use_image_id=True)
            out.write_keypoints(new_id, sources[k].read_keypoints(image.image_id))
            out.write_descriptors(new_id, sources[k].read_descriptors(image.image_id))
        for k, db in enumerate(sources):
            # The database swaps a pair (and inverts its geometry) when the new ids reverse its order.
            pair_ids, matches = db.read_all_matches()
            for pair_id, pair_matches in zip(pair_ids, matches):
                id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
                if (k, id1) in image_ids and (k, id2) in image_ids:  # both images taken (above)
                    out.write_matches(image_ids[(k, id1)], image_ids[(k, id2)], pair_matches)
            pair_ids, geometries = db.read_two_view_geometries()
            for pair_id, geometry in zip(pair_ids, geometries):
                id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
                if (k, id1) in image_ids and (k, id2) in image_ids:
                    out.write_two_view_geometry(image_ids[(k, id1)], image_ids[(k, id2)], geometry)


def _keyframe_entries(parts: list[SitePart]) -> list[tuple[str, int, str, int]]:
    """Every part's keyframes: (site name, part index, walk label, position in its walk's keyframes)."""
    entries = []
    for k, part in enumerate(parts):
        positions: dict[str, int] = {}
        for name in part.keyframes:
            site_name = part.site_name(name)
            label = part.walk_of(site_name)
            entries.append((site_name, k, label, positions.get(label, 0)))
            positions[label] = positions.get(label, 0) + 1
    return entries


def _cross_candidates(histograms, entries: list[tuple[str, int, str, int]], parts: list[SitePart], k: int,
                      nms: int, min_similarity: float, max_block_elements: int) -> list[tuple[int, int, float]]:
    """For each keyframe i: up to ``k`` ``(i, j, cosine)``, the best keyframes j of other walks (never two parts
    that are both not new), above ``min_similarity``, each at least ``nms`` positions (in j's walk) from every better
    one kept of the same walk; ties go to the earlier keyframe. Similarities in blocks of query keyframes."""
    n = len(entries)
    dense = histograms.toarray()  # keyframes x words: small (3,000 keyframes x 512 words = 12 MB)
    walk = np.array([sorted({e[2] for e in entries}).index(e[2]) for e in entries])
    new = np.array([parts[e[1]].new for e in entries])
    position = np.array([e[3] for e in entries])
    block = max(1, min(n, max_block_elements // max(1, n)))
    radius = max(1, nms)
    found = []
    for start in range(0, n, block):
        similarity = dense[start:start + block] @ dense.T
        for row in range(similarity.shape[0]):
            i = start + row
            scores = similarity[row]
            allowed = (walk != walk[i]) & (new | new[i]) & (scores >= min_similarity)
            candidates = np.flatnonzero(allowed)
            order = candidates[np.lexsort((candidates, -scores[candidates]))]
            kept: list[int] = []
            for j in order.tolist():
                if len(kept) == k:
                    break
                if all(walk[other] != walk[j] or abs(position[other] - position[j]) >= radius for other in kept):
                    kept.append(j)
                    found.append((i, j, float(scores[j])))
    return found


def match_across_walks(site_db: Path, parts: list[SitePart], sfm_options: SfmOptions, options: SiteOptions,
                       work_dir: Path, log_path: Path | None, progress: bool) -> dict:
    """Retrieval over every part's keyframes (site names), each keyframe's top `neighbors` keyframes of OTHER walks
    (never its own walk; never between two non-new parts), matched and verified into site_db with match_pairs. Returns
    counts {"candidate_pairs", "verified_pairs", per-walk-pair verified counts ...}."""
    parts = _sorted_parts(parts)
    entries = _keyframe_entries(parts)
    names = [e[0] for e in entries]
    t0 = time.perf_counter()
    with native_log_to(log_path), contextlib.closing(pycolmap.Database.open(site_db)) as db:
        known = {image.name for image in db.read_all_images()}
        missing = [n for n in names if n not in known]
        if missing:
            raise LmapError(f"{site_db}: keyframe {missing[0]!r} (and {len(missing) - 1} more) is not in the site "
                            "database; make it with site_database from the same parts")
        histograms = word_histograms(DatabaseDescriptors(db, names), sfm_options.retrieval)
    found = _cross_candidates(histograms, entries, parts, options.neighbors, options.nms_frames,
                              sfm_options.retrieval.min_similarity, sfm_options.retrieval.max_block_elements)
    retrieval_seconds = time.perf_counter() - t0
    pairs = sorted({tuple(sorted((names[i], names[j]), key=_site_order)) for i, j, _ in found},
                   key=lambda p: (_site_order(p[0]), _site_order(p[1])))
    work_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if pairs:
        match_pairs(site_db, names, pairs, sfm_options, work_dir / "cross_pairs.txt", "matching (across walks)",
                    log_path, progress)
        (work_dir / "cross_pairs.txt").unlink(missing_ok=True)
    matching_seconds = time.perf_counter() - t0
    walk_of = {e[0]: e[2] for e in entries}
    candidates = set(pairs)
    walk_pairs: dict[str, dict[str, int]] = {}
    for a, b in pairs:
        key = "|".join(sorted((walk_of[a], walk_of[b])))
        walk_pairs.setdefault(key, {"candidate_pairs": 0, "verified_pairs": 0, "inlier_matches": 0})
        walk_pairs[key]["candidate_pairs"] += 1
    verified = 0
    for stat in read_pair_stats(site_db).values():
        pair = tuple(sorted((stat.name1, stat.name2), key=_site_order))
        if pair in candidates:
            verified += 1
            key = "|".join(sorted((walk_of[pair[0]], walk_of[pair[1]])))
            walk_pairs[key]["verified_pairs"] += 1
            walk_pairs[key]["inlier_matches"] += stat.num_inliers
    return {"keyframes": len(names), "candidate_pairs": len(pairs), "verified_pairs": verified,
            "walk_pairs": dict(sorted(walk_pairs.items())), "retrieval_seconds": round(retrieval_seconds, 2),
            "matching_seconds": round(matching_seconds, 2)}


def _site_model(part: SitePart, site_db: pycolmap.Database, site_ids: dict[str, int],
                keypoints_of: dict[int, np.ndarray]) -> pycolmap.Reconstruction:
    """``part``'s model with site names, the site database's image and camera ids, every registered image, point
    and track (points in the order of their old ids). ``keypoints_of`` gets each image's keypoints, by site id."""
    if not (Path(part.model) / "images.bin").is_file() and not (Path(part.model) / "images.txt").is_file():
        raise LmapError(f"walk {', '.join(part.labels)}: no COLMAP model at {part.model}; build the walk first")
    model = pycolmap.Reconstruction(str(part.model))
    site = pycolmap.Reconstruction()
    images = sorted((image for image in model.images.values() if image.has_pose),
                    key=lambda image: _site_order(part.site_name(image.name)))
    new_image_id: dict[int, int] = {}
    for image in images:
        name = part.site_name(image.name)
        if name not in site_ids:
            raise LmapError(f"walk {part.walk_of(name)}: image {name!r} of its model is not in the site database; "
                            "make it with site_database from the same parts")
        site_image = site_db.read_image(site_ids[name])
        if not site.exists_camera(site_image.camera_id):
            camera = model.cameras[image.camera_id]  # the model's camera: refined by its SfM when uncalibrated
            site.add_camera_with_trivial_rig(pycolmap.Camera(
                model=camera.model, width=camera.width, height=camera.height, params=camera.params,
                camera_id=site_image.camera_id))
        keypoints = np.asarray(site_db.read_keypoints(site_image.image_id))[:, :2].astype(np.float64)
        if len(keypoints) != image.num_points2D():
            raise LmapError(f"walk {part.walk_of(name)}: image {name!r} has {image.num_points2D()} keypoints in its "
                            f"model and {len(keypoints)} in its database; the walk's model and database disagree")
        site.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=keypoints, camera_id=site_image.camera_id,
                                                         image_id=site_image.image_id), image.cam_from_world())
        new_image_id[image.image_id] = site_image.image_id
        keypoints_of[site_image.image_id] = keypoints
    for point_id in sorted(model.point3D_ids()):
        point = model.points3D[point_id]
        track = pycolmap.Track()
        track.add_elements([pycolmap.TrackElement(new_image_id[e.image_id], e.point2D_idx)
                            for e in point.track.elements if e.image_id in new_image_id])
        if track.length() >= 2:
            site.add_point3D(point.xyz, track, point.color)
    return site


def _combine(models: list[pycolmap.Reconstruction], keypoints: dict[int, np.ndarray]) -> pycolmap.Reconstruction:
    """One model of several that share a frame and hold disjoint images: cameras, images with poses, points.
    ``keypoints``: every image's keypoints by id (as the site database holds them)."""
    combined = pycolmap.Reconstruction()
    for model in models:
        for camera_id in sorted(model.cameras):
            if not combined.exists_camera(camera_id):
                combined.add_camera_with_trivial_rig(model.cameras[camera_id])
        for image_id in sorted(model.reg_image_ids()):
            image = model.images[image_id]
            combined.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=keypoints[image_id],
                                                                 camera_id=image.camera_id, image_id=image_id),
                                                  image.cam_from_world())
    for model in models:
        for point_id in sorted(model.point3D_ids()):
            point = model.points3D[point_id]
            combined.add_point3D(point.xyz, point.track, point.color)
    return combined


def _register_keyframes(reconstruction: pycolmap.Reconstruction, parts: list[SitePart], site_db: Path, stats: dict,
                        sfm_options: SfmOptions, options: SiteOptions, log_path: Path | None,
                        cameras: dict[int, pycolmap.Camera] | None = None) -> list[str]:
    """The keyframes of ``parts`` that the site model lacks (their walk's own model could not hold them: a fragment
    its bridging left out, or the whole walk when its model did not join), registered by PnP through their verified
    pairs with the model's frames (any walk's: the other walk that sees the place is what places them) and
    triangulated, in rounds (changed in place). Their walk's frames between keyframes can then be registered
    against them. ``cameras``: by id, those of walks the model does not hold yet (added with their first frame).
    Returns their names."""
    cameras = cameras or {}
    candidates = sorted({part.site_name(name) for part in parts for name in part.keyframes}, key=_site_order)
    in_model = {image.name for image in reconstruction.images.values() if image.has_pose}
    with contextlib.closing(pycolmap.Database.open(site_db)) as db:
        site_images = {image.name: image for image in db.read_all_images()}
        keypoints = {name: np.asarray(db.read_keypoints(site_images[name].image_id))[:, :2].astype(np.float64)
                     for name in candidates if name in site_images and name not in in_model}
    if not keypoints:
        return []
    pairs_of: dict[str, list] = {}
    for stat in stats.values():
        pairs_of.setdefault(stat.name1, []).append(stat)
        pairs_of.setdefault(stat.name2, []).append(stat)
    recovered: list[str] = []
    for _ in range(options.pnp_rounds):
        model_ids = {image.name: image.image_id for image in reconstruction.images.values() if image.has_pose}
        pending = [name for name in candidates if name in keypoints and name not in model_ids]
        point_ids = _point_ids(reconstruction, set(model_ids.values()))
        added = []
        for name in pending:
            # Per registered partner: its inlier matches as (partner keypoint, this keypoint); most inliers first.
            matches = {}
            for stat in pairs_of.get(name, []):
                other = stat.name2 if stat.name1 == name else stat.name1
                if other in model_ids:
                    matches[other] = stat.inliers if stat.name1 == other else stat.inliers[:, ::-1]
            partners = sorted(matches, key=lambda other: (-len(matches[other]), _site_order(other)))
            frame_keypoints, frame_points = _correspondences(partners, matches, point_ids, model_ids)
            if len(frame_points) < options.pnp_min_inliers:
                continue
            camera_id = site_images[name].camera_id
            camera = (reconstruction.cameras[camera_id] if reconstruction.exists_camera(camera_id)
                      else cameras[camera_id])
            xyz = np.array([reconstruction.points3D[int(p)].xyz for p in frame_points])
            pose = estimate_absolute_pose(keypoints[name][frame_keypoints] - 0.5, xyz, camera, options.pnp_max_error_px,
                                          sfm_options.seed, options.pnp_min_inlier_ratio)
            if pose is None or pose.num_inliers < options.pnp_min_inliers:
                continue
            # Its own walk's verified matches must agree with the pose: a cross-walk PnP on a few wrong matches
            # (a similar place elsewhere) can pass its own inlier count. Most of its own walk's registered partners
            # must agree (one partner's pair or pose may be off).
            label = next(part for part in parts if _holds(part, name)).walk_of(name)
            errors = [_epipolar_error(pose.cam_from_world, reconstruction.images[model_ids[other]], camera,
                                      reconstruction.cameras[reconstruction.images[model_ids[other]].camera_id],
                                      keypoints[name], matches[other])
                      for other in partners if _holds_walk(parts, other, label)]
            if errors and np.median(errors) > options.pnp_max_error_px:
                continue
            if not errors and pose.num_inliers < options.pnp_min_inliers_unvouched:
                continue  # none of its own walk's frames can check it: only a pose far above chance
            image_id = site_images[name].image_id
            if not reconstruction.exists_camera(camera_id):
                reconstruction.add_camera_with_trivial_rig(camera)
            _add_frame(reconstruction, name, image_id, keypoints[name], camera, pycolmap.Rigid3d(pose.cam_from_world))
            for keypoint, point in zip(frame_keypoints[pose.inliers], frame_points[pose.inliers]):
                reconstruction.add_observation(int(point), pycolmap.TrackElement(image_id, int(keypoint)))
            added.append(image_id)
            recovered.append(name)
        if not added:
            break
        names = sorted((image.name for image in reconstruction.images.values()), key=_site_order)
        cache, _, _ = _read_walk(site_db, names, [], sfm_options.min_pair_inliers, log_path, load_all_images=True)
        triangulate_registered(reconstruction, cache, added, max_error_px=options.merge_max_error_px,
                               min_angle_deg=options.merge_min_angle_deg, ba_iterations=0,
                               transitivity=options.transitivity, seed=sfm_options.seed, log_path=log_path)
    return recovered


def _holds(part: SitePart, site_name: str) -> bool:
    """Whether ``site_name`` is one of ``part``'s images' site names (by its prefix or its walk label)."""
    if part.prefix is not None:
        return site_name.startswith(part.prefix)
    return site_name.split("/", 1)[0] in part.labels


def _holds_walk(parts: list[SitePart], site_name: str, label: str) -> bool:
    """Whether ``site_name`` is an image of walk ``label``."""
    return any(_holds(part, site_name) and part.walk_of(site_name) == label for part in parts)


def _epipolar_error(cam_from_world: np.ndarray, other: pycolmap.Image, camera: pycolmap.Camera,
                    other_camera: pycolmap.Camera, keypoints: np.ndarray, matches: np.ndarray) -> float:
    """Median Sampson distance (pixels, at the camera's focal length) of verified ``matches`` (other keypoint, this
    keypoint) under a pose ``cam_from_world`` (3 x 4) of this image and the other image's pose."""
    this = np.vstack([cam_from_world, [0, 0, 0, 1]])
    other_from_world = np.vstack([other.cam_from_world().matrix(), [0, 0, 0, 1]])
    relative = this @ np.linalg.inv(other_from_world)  # this_from_other
    rotation, translation = relative[:3, :3], relative[:3, 3]
    essential = np.array([[0, -translation[2], translation[1]], [translation[2], 0, -translation[0]],
                          [-translation[1], translation[0], 0]]) @ rotation
    other_xy = np.asarray(other_camera.cam_from_img(np.array([other.points2D[int(i)].xy for i in matches[:, 0]])))
    this_xy = np.asarray(camera.cam_from_img(keypoints[matches[:, 1]]))
    x1 = np.hstack([other_xy, np.ones((len(other_xy), 1))])
    x2 = np.hstack([this_xy, np.ones((len(this_xy), 1))])
    ex1, etx2 = x1 @ essential.T, x2 @ essential
    numerator = np.sum(x2 * ex1, axis=1) ** 2
    denominator = ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + etx2[:, 0] ** 2 + etx2[:, 1] ** 2
    sampson = np.sqrt(numerator / np.maximum(denominator, 1e-18))
    return float(np.median(sampson) * camera.mean_focal_length())


def _image_root(parts: list[SitePart], work_dir: Path) -> Path:
    """A folder where every site name is a path: LABEL/ links to each walk's own folder (for the colours)."""
    root = work_dir / "images"
    root.mkdir(parents=True, exist_ok=True)
    for part in parts:
        links = ([(part.prefix.rstrip("/"), Path(part.image_dir))] if part.prefix is not None
                 else [(label, Path(part.walk_image_dirs.get(label) or Path(part.image_dir) / label))
                       for label in part.labels])
        for relative, target in links:
            link = root / relative
            if not relative:
                continue
            if link.is_symlink():  # an earlier join's link in the same work folder: this part's folder now
                link.unlink()
            link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(os.path.abspath(target), link, target_is_directory=True)
    return root


def _bridge_text(inliers: int, correspondences: int) -> str:
    return f"{inliers} Sim3 inliers of {correspondences} correspondences"


def join_walks(parts: list[SitePart], site_db: Path, sfm_options: SfmOptions, options: SiteOptions,
               work_dir: Path, log_path: Path | None, progress: bool) -> SiteJoin:
    """The walks of ``parts`` (each built alone; ``site_db`` from :func:`site_database` and
    :func:`match_across_walks`) joined where they truly overlap, as the module says. ``progress`` is accepted for
    the callers' symmetry; the join's steps are short."""
    del progress
    parts = _sorted_parts(parts)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    with contextlib.closing(pycolmap.Database.open(site_db)) as db:
        site_ids = {image.name: image.image_id for image in db.read_all_images()}
        keypoints: dict[int, np.ndarray] = {}
        models = [_site_model(part, db, site_ids, keypoints) for part in parts]
    stats = read_pair_stats(site_db)
    seconds["load"] = time.perf_counter() - t0

    # Which part each site image belongs to, and which parts share a verified pair at all.
    part_of = {image.name: k for k, model in enumerate(models) for image in model.images.values()}
    linked: set[tuple[int, int]] = set()
    for stat in stats.values():
        a, b = part_of.get(stat.name1), part_of.get(stat.name2)
        if a is not None and b is not None and a != b:
            linked.add((min(a, b), max(a, b)))
    frames = [model.num_reg_images() for model in models]

    # Components: from each base (an earlier site first, then the most frames, then the smallest label) the parts
    # its bridges reach; every bridge tried is kept, each tried once.
    t0 = time.perf_counter()
    attempts: dict = {}
    remaining = sorted(range(len(parts)), key=lambda k: (parts[k].new, -frames[k], min(parts[k].labels)))
    groups = []
    with native_log_to(log_path):
        while remaining:
            placement = place_fragments(models, remaining, stats, options.min_inliers, sfm_options.seed, attempts)
            groups.append(placement)
            remaining = [k for k in remaining if k not in placement.world_from_fragment]
    seconds["placement"] = time.perf_counter() - t0
    # The site model: an extend's earlier site's component (its map stays the map, in its frame, whatever the new
    # walks do), else the component with the most frames (ties: the smallest label).
    groups.sort(key=lambda g: (all(parts[k].new for k in g.world_from_fragment),
                               -sum(frames[k] for k in g.world_from_fragment),
                               min(min(parts[k].labels) for k in g.world_from_fragment)))
    site_group = groups[0]

    # The site model: every placed part's full model in the base's frame, cross-walk tracks merged, adjusted.
    t0 = time.perf_counter()
    members = sorted(site_group.world_from_fragment)
    for k in members:
        models[k].transform(site_group.world_from_fragment[k])
    base = next(iter(site_group.world_from_fragment))
    counts: dict = {}
    # The walks outside the site model (new ones: an earlier site is never placed piecewise) whose keyframes may
    # still be placed one by one (SiteOptions.place_unjoined).
    # Only walks alone in their component: a group of walks joined to each other but not to the map stays one.
    alone = {k for group in groups if len(group.world_from_fragment) == 1 for k in group.world_from_fragment}
    outside = [k for k in range(len(parts)) if k not in site_group.world_from_fragment and k in alone
               and parts[k].new and options.place_unjoined]
    placed_outside: list[str] = []
    if len(members) == 1:
        # A copy when frames of other walks may come in: models[base] stays the base walk's own (its records).
        reconstruction = pycolmap.Reconstruction(models[base]) if outside else models[base]
        t0 = time.perf_counter()
    else:
        reconstruction = _combine([models[k] for k in members], keypoints)
        counts["points_combined"] = reconstruction.num_points3D()
        seconds["combine"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        names = sorted((image.name for image in reconstruction.images.values()), key=_site_order)
        # Every model image in the graph (pycolmap's ObservationManager looks each one up there), also the frames
        # whose own matches were their walk's registration's and are not kept.
        cache, image_ids, _ = _read_walk(Path(site_db), names, [], sfm_options.min_pair_inliers, log_path,
                                         load_all_images=True)
        crossing = sorted({image_ids[name] for stat in stats.values() for name in (stat.name1, stat.name2)
                           if part_of.get(stat.name1) in members and part_of.get(stat.name2) in members
                           and part_of[stat.name1] != part_of[stat.name2]})
        triangulation = triangulate_registered(
            reconstruction, cache, crossing, max_error_px=options.merge_max_error_px,
            min_angle_deg=options.merge_min_angle_deg, ba_iterations=0, transitivity=options.transitivity,
            seed=sfm_options.seed, log_path=log_path)
        counts["points_after_track_merge"] = reconstruction.num_points3D()
        counts["track_merge"] = {k: v for k, v in triangulation.__dict__.items() if k != "seconds"}
        seconds["tracks"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        recovered = _register_keyframes(reconstruction, [parts[k] for k in members], Path(site_db), stats,
                                        sfm_options, options, log_path)
        counts["recovered_keyframes"] = len(recovered)
    if outside:
        cameras = {camera_id: camera for k in outside for camera_id, camera in models[k].cameras.items()}
        placed_outside = _register_keyframes(reconstruction, [parts[k] for k in outside], Path(site_db), stats,
                                             sfm_options, options, log_path, cameras)
        counts["placed_unjoined_keyframes"] = len(placed_outside)
    if len(members) > 1 or outside:
        seconds["keyframe_pnp"] = time.perf_counter() - t0
    if len(members) > 1 or placed_outside:
        _settle(reconstruction, models[base], parts, members + outside, sfm_options, options, work_dir, log_path,
                seconds)
    if len(members) > 1 or placed_outside:
        counts["points_after_adjustment"] = reconstruction.num_points3D()
    counts["mean_reprojection_error_px"] = float(reconstruction.compute_mean_reprojection_error())

    return _records(parts, models, frames, groups, attempts, linked, reconstruction, options.min_inliers, seconds,
                    counts, placed_outside)


def _settle(reconstruction: pycolmap.Reconstruction, base_model: pycolmap.Reconstruction, parts: list[SitePart],
            holding: list[int], sfm_options: SfmOptions, options: SiteOptions, work_dir: Path,
            log_path: Path | None, seconds: dict) -> None:
    """The site model's bounded global adjustment and colours (changed in place), in the base's gauge: the base's
    first two frames (site-name order) keep their poses, so the base's frame (an earlier site's map frame) is the
    site model's. ``holding``: the parts with frames in it (for the colours' image folders)."""
    t0 = time.perf_counter()
    frame_of = {image.name: image.frame_id for image in reconstruction.images.values() if image.has_pose}
    base_frames = sorted((image.name for image in base_model.images.values() if image.name in frame_of),
                         key=_site_order)[:2]
    with native_log_to(log_path):
        adjust_globally(reconstruction, sfm_options, options.refine_intrinsics, options.ba_max_iterations,
                        constant_frames=[frame_of[name] for name in base_frames])
    seconds["adjustment"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with native_log_to(log_path):
        reconstruction.extract_colors_for_all_images(str(_image_root([parts[k] for k in holding], Path(work_dir))))
    seconds["colours"] = time.perf_counter() - t0


def _records(parts: list[SitePart], models: list[pycolmap.Reconstruction], frames: list[int], groups: list,
             attempts: dict, linked: set[tuple[int, int]], reconstruction: pycolmap.Reconstruction,
             min_inliers: int, seconds: dict, counts: dict, placed_outside: list[str]) -> SiteJoin:
    """The walks', components' and bridges' records of a join. ``placed_outside``: the keyframes of walks outside
    the site model placed one by one (their walks are joined, in component 0)."""
    def name_of(k: int) -> str:
        return "+".join(parts[k].labels)

    def unjoined_reason(k: int) -> str:
        tried = [(attempts[key][1], attempts[key][2], name_of(key[1] if key[0] == k else key[0]))
                 for key in sorted(attempts) if k in key and (min(key), max(key)) in linked]
        if not tried:
            return "no verified pair with another walk"
        inliers, correspondences, other = max(tried, key=lambda t: (t[0], t[1]))
        return f"{_bridge_text(inliers, correspondences)} with {other}, under min_inliers {min_inliers}"

    component_of = {k: c for c, group in enumerate(groups) for k in group.world_from_fragment}
    registered_names = {image.name for image in reconstruction.images.values() if image.has_pose}
    how: dict[int, str] = {}
    for group in groups:
        for i, j, inliers, correspondences in group.accepted:
            how[i] = f"joined to {name_of(j)}: {_bridge_text(inliers, correspondences)}"
            how.setdefault(j, f"joined to {name_of(i)}: {_bridge_text(inliers, correspondences)}")
    total_walks = sum(len(part.labels) for part in parts)
    placed_of: dict[str, int] = {}  # walk label -> its keyframes placed one by one
    for name in placed_outside:
        label = next(part.walk_of(name) for part in parts if _holds(part, name))
        placed_of[label] = placed_of.get(label, 0) + 1
    walks = []
    for k, part in enumerate(parts):
        group = groups[component_of[k]]
        for label in sorted(part.labels):
            own = [image.name for image in models[k].images.values() if part.walk_of(image.name) == label]
            in_site = [name for name in registered_names if _holds(part, name) and part.walk_of(name) == label]
            placed = placed_of.get(label, 0)
            registered = len(in_site)
            record = {"label": label, "frames": len(own), "registered": registered,
                      # frames its own model lacks, registered in the site model (by the join's keyframe PnP)
                      "recovered": registered - sum(1 for n in own if n in registered_names),
                      "component": 0 if placed else component_of[k]}
            if total_walks == 1:
                record.update(joined=False, reason="only walk")
            elif placed:
                record.update(joined=True, piecewise=True,
                              reason=f"{placed} keyframe{'s' if placed > 1 else ''} placed one by one by PnP "
                                     f"against the site model; its own model did not join: {unjoined_reason(k)}")
            elif len(group.world_from_fragment) > 1:
                record.update(joined=True, reason=how[k])
            elif len(part.labels) > 1:
                record.update(joined=True, reason="joined in the earlier site map")
            elif component_of[k] == 0 and placed_of:
                record.update(joined=True, reason=f"{', '.join(sorted(placed_of))} placed one by one against it")
            else:
                record.update(joined=False, reason=unjoined_reason(k))
            walks.append(record)
    # A walk placed piecewise is in component 0 (the map) with its placed frames, not in a component of its own.
    piecewise = {w["label"]: w["registered"] for w in walks if w.get("piecewise")}
    components, renumbered = [], {}
    for c, group in enumerate(groups):
        labels = [label for k in group.world_from_fragment for label in parts[k].labels]
        kept = [label for label in labels if label not in piecewise]
        if not kept and c != 0:
            continue
        renumbered[c] = len(components)
        components.append({"id": len(components), "labels": sorted(kept + (list(piecewise) if c == 0 else [])),
                           "frames": sum(frames[k] for k in group.world_from_fragment if parts[k].labels[0] in kept)
                           + (sum(piecewise.values()) if c == 0 else 0),
                           "base": name_of(next(iter(group.world_from_fragment)))})
    for record in walks:  # the components' ids stay 0, 1, ... without the ones left empty
        record["component"] = renumbered[record["component"]]
    accepted = {(i, j) for group in groups for i, j, _, _ in group.accepted}
    bridges = [{"walk": name_of(i), "to": name_of(j), "correspondences": correspondences, "inliers": inliers,
                "accepted": (i, j) in accepted} for (i, j), (_, inliers, correspondences) in sorted(attempts.items())]
    return SiteJoin(reconstruction=reconstruction, walks=walks, components=components, bridges=bridges,
                    seconds={k: round(v, 3) for k, v in seconds.items()}, counts=counts)
