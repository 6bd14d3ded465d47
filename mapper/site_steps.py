"""The site steps of a build of two or more walks (``lmap build A B``) or of ``lmap extend``: after every walk's own
steps (``mapper.build.walk_steps``), one site database with the walks' keyframes matched across walks, the walks
joined where they truly overlap (``mapper.sfm.site``), the site model aligned to whatever priors the walks have,
the landmarks of every walk together, and the site's outputs. Frames are named ``LABEL/IMAGE`` from here on.

GUIDE.md section 9: what depends on one walk alone stays in ``walks/LABEL/`` (reused walk by walk, also from the
earlier build an extend starts from); what needs all walks lives in ``site/`` and at the top of OUT.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapper import sfm
from mapper.build import (DATABASE, FRAME_TRACKS, LANDMARK_OUTPUTS, REGISTERED_MODEL, SFM_MATCHING_FIELDS,
                          BuildOptions, BuildProgress, LandmarksStep, StepContext, WalkBuilt, alignment_step,
                          finish_manifest, landmarks_step, make_manifest, priors_digest, read_frame_tracks,
                          sfm_fields, walk_entry, walk_outputs, write_outputs_step)
from mapper.console import native_log_to, warn
from mapper.detect import read_detections
from mapper.errors import InputError
from mapper.inputs import natural_key
from mapper.poses import read_pose_file
from mapper.steps import Content, Produced, Step, StepRunner, canonical_json, clone_or_copy, remove_path
from mapper.traversal import Frame, Traversal
from mapper.walks import site_name

SITE_DIR = Path("site")  # OUT/site/: the site database (every walk's frames, matches within and across walks), model/
SITE_DATABASE = "database.db"
SITE_MODEL = "model"  # the joined walks' model before any alignment (site names)
SITE_REGISTERED = "registered_model"  # the same with the frames the walks' own models lacked registered into it
SITE_MATCHING_FIELDS = ("neighbors", "nms_frames")  # the SiteOptions that decide the cross-walk matches
SITE_STAGES = ("site_matching", "join", "site_registration")  # after every walk's own; then alignment, landmarks...


@dataclass(kw_only=True)
class EarlierSite:
    """``lmap extend``'s earlier build: its map-frame model and database are one part of the join, its frame."""

    out: Path  # the earlier build's folder (read only: never written)
    build_id: str  # its id: what the site steps' fingerprints take of it
    model: Path  # its map-frame model (OUT/sparse)
    database: Path  # the database whose image names are the model's (OUT/site/database.db, or the one walk's)
    prefix: str | None  # "LABEL/" for a one-walk build (bare names), None: names are site names already
    joined_labels: list[str]  # the walks its model holds
    metric: bool  # aligned to metric priors: its poses are priors of the extended site
    map_path: Path  # its map.lmap: landmark ids are carried over from it
    frame_digests: dict[str, str] = field(default_factory=dict)  # label -> its walk's frames' sha256 (the manifest's)

    def describe(self) -> dict:
        return {"out": str(self.out), "build_id": self.build_id, "labels": self.joined_labels, "metric": self.metric}


class SiteTraversal(Traversal):
    """Every walk's frames as one traversal, named ``LABEL/IMAGE`` and read from the walk's own folder."""

    def __init__(self, walks: list[WalkBuilt]):
        frames, self._dirs = [], {}
        for walk in walks:
            label = walk.spec.label
            self._dirs[label] = walk.traversal
            for frame in walk.traversal.frames:
                frames.append(Frame(index=len(frames), name=site_name(label, frame.name),
                                    source_index=frame.source_index, timestamp=frame.timestamp))
        first = walks[0].traversal
        super().__init__(source=Path(first.source), kind="site", image_dir=first.image_dir, frames=frames,
                         width=first.width, height=first.height)

    def path(self, frame: Frame) -> Path:
        label, bare = frame.name.split("/", 1)
        walk = self._dirs[label]
        return walk.image_dir / bare


def site_into(runner: StepRunner, staging: Path, build_id: str, built: list[WalkBuilt], options: BuildOptions,
              progress: BuildProgress, started: float, earlier: EarlierSite | None,
              site_priors: tuple[dict[str, np.ndarray], str]) -> dict:
    """The site steps after every walk's own; the manifest (written last), returned. ``site_priors``: what
    :func:`site_priors_of` gave (checked before the walks' work)."""
    site = staging / SITE_DIR
    run = StepContext(log=staging / "logs" / "pycolmap.log", progress=options.progress, walk=site)
    labels = [w.spec.label for w in built]
    joined_before = set(earlier.joined_labels) if earlier else set()
    parts = site_parts(built, earlier)
    site_options = options.site
    traversal = SiteTraversal(built)
    frames = Content(traversal, canonical_json({w.spec.label: w.frames.digest for w in built}))
    progress.context["site_input"] = site_input(built, frames.digest)
    earlier_input = Content(earlier.describe(), earlier.build_id) if earlier else None

    walk_after = tuple(f"{label}/{name}" for label in labels for name in ("matching", "registration"))
    matching = runner.run(Step(
        name="site_matching", out_dir=site, run=site_matching_step, options=(options.sfm, site_options, run, parts),
        key=(sfm_fields(options.sfm, SFM_MATCHING_FIELDS),
             {name: getattr(site_options, name) for name in SITE_MATCHING_FIELDS}),
        inputs={"walks": labels, "earlier": earlier_input, "keyframes": {p.labels[0] if p.prefix else "earlier":
                                                                        p.keyframes for p in parts}},
        after=walk_after, outputs=(SITE_DATABASE,)))
    join = runner.run(Step(
        name="join", out_dir=site, run=join_step, options=(options.sfm, site_options, run, parts, built),
        key=(sfm_fields(options.sfm), site_options), inputs={"walks": labels, "earlier": earlier_input},
        after=walk_after + ("site_matching",), outputs=(SITE_MODEL,)))

    registration = runner.run(Step(
        name="site_registration", out_dir=site, run=site_registration_step,
        options=(options.sfm, options.registration, site_options, run, built),
        key=(sfm_fields(options.sfm), options.registration, site_options),
        inputs={"walks": labels, "joined": [w["label"] for w in join["walks"] if w["component"] == 0],
                "sfm": join["sfm"], "base": join["components"][0]["base"]},
        after=("join",), outputs=(SITE_REGISTERED,)))
    join["sfm"] = registration["sfm"]
    priors, priors_source = site_priors
    in_map = set(registration["registered_names"])
    if priors and len(in_map & set(priors)) < 3:  # priors of walks the map does not hold cannot scale it
        warn(f"the pose priors ({priors_source}) name {len(in_map & set(priors))} of the map's {len(in_map)} frames "
             "(at least 3 needed): the map stays unscaled; give priors of the joined walks' frames")
        priors = {}
    model_step, alignment = "site_registration", None
    if priors:
        alignment = runner.run(Step(
            name="alignment", out_dir=staging, run=alignment_step, options=priors_source,
            inputs={"model": Produced(site / SITE_REGISTERED), "priors": Content(priors, priors_digest(priors)),
                    "exact": True},
            after=("site_registration",), outputs=("sparse",)))["alignment"]
        model_step = "alignment"
    map_model = staging / "sparse" if priors else site / SITE_REGISTERED
    # An extend of a metric build without new priors stays metric: the join keeps the earlier model's frame and
    # scale (its first frames are the gauge), so the new walks are in metres through it.
    units = "metres" if priors or (earlier is not None and earlier.metric) else "unscaled"
    landmark_options = LandmarksStep(landmarks=options.landmarks, units=units,
                                     source=", ".join(str(w.traversal.source) for w in built),
                                     source_sha256=frames.digest, detector=options.detector,
                                     sift={"max_num_features": options.sfm.max_num_features,
                                           "sift_peak_threshold": options.sfm.sift_peak_threshold},
                                     changes=options.changes)
    walks_table = map_walks_table(built, join["walks"], earlier)
    landmarks = runner.run(Step(
        name="landmarks_and_map", out_dir=staging, run=landmarks_step, options=(landmark_options, run),
        key=landmark_options,
        inputs={"frames": frames, "model": Produced(map_model), "database": Produced(site / SITE_DATABASE),
                "detections": Content(site_detections(built), frames.digest),
                "timestamps": [f.timestamp for f in traversal.frames], "walks": walks_table,
                "earlier_map": Content(str(earlier.map_path), earlier.build_id) if earlier else None,
                "earlier_labels": earlier.joined_labels if earlier else None},
        after=(model_step, "site_matching") + tuple(f"{label}/detect_landmarks" for label in labels),
        outputs=LANDMARK_OUTPUTS))
    written = runner.run(Step(
        name="write_outputs", out_dir=staging, run=write_outputs_step, options=units,
        inputs={"frames": frames, "model": Produced(map_model)}, after=(model_step,),
        outputs=("keyframes.txt", "points.ply") + (() if priors else ("sparse",))))
    runner.finish()

    seconds = {s["stage"]: s["seconds"] for s in progress.stages}
    seconds["total"] = time.perf_counter() - started
    manifest = make_manifest(traversal, built[0].camera, options, frames.digest, join["sfm"], alignment, seconds,
                             written["registered_names"])
    manifest["input"] = progress.context["site_input"]
    if units == "metres":
        manifest["units"] = "metres"  # an extend of a metric build without new priors: the earlier frame's metres
    manifest["build_id"] = build_id
    manifest["steps"] = runner.entries
    registered = set(written["registered_names"])
    by_label = {w["label"]: w for w in join["walks"]}
    manifest["walks"] = []
    for walk in built:
        entry = by_label[walk.spec.label]
        count = sum(1 for n in walk.traversal.names() if site_name(walk.spec.label, n) in registered)
        manifest["walks"].append({**walk_entry(walk, count, component=entry["component"], joined=entry["joined"],
                                               reason=entry["reason"]),
                                  "earlier": walk.spec.label in joined_before})
    manifest["site"] = {"components": join["components"], "bridges": join["bridges"],
                        "cross_walk_matching": matching["counts"],
                        **({"extended_from": earlier.describe()} if earlier else {})}
    manifest["sfm"]["keyframes"] = combined_keyframes(built)
    manifest["sfm"]["registration"] = combined_registration(built)
    manifest["landmarks"] = landmarks["summary"]
    manifest["map_file"] = {"path": "map.lmap", **landmarks["map_file"]}
    manifest["detection"] = combined_detection(built, staging)
    manifest["outputs"].update({k: v for k, v in walk_outputs(built[0].spec.label).items() if k != "frames"})
    manifest["outputs"].update({"site_database": (SITE_DIR / SITE_DATABASE).as_posix(),
                                "site_model": (SITE_DIR / SITE_MODEL).as_posix() + "/",
                                "site_registered_model": (SITE_DIR / SITE_REGISTERED).as_posix() + "/"})
    return finish_manifest(staging, manifest, landmarks["navigation_outputs"])


def check_earlier_frames(earlier: EarlierSite, walks: list, digests: list[str]) -> None:
    """An extend's earlier walks must be the frames the earlier build read (its manifest's digest): else their
    steps would run again on other frames and the earlier model would not be theirs."""
    for spec, digest in zip(walks, digests):
        expected = earlier.frame_digests.get(spec.label)
        if expected is not None and expected != digest:
            raise InputError(f"walk {spec.label} of {earlier.out} ({spec.path}) is not what that build read: its frames "
                             "changed or were moved; restore them there, or build the site again with `lmap build`")


def map_walks_table(built: list[WalkBuilt], joined: list[dict], earlier: EarlierSite | None) -> list[dict]:
    """The map file's walks (``build_landmarks(walks=...)``): in label order, or for an extend the earlier map's
    walks first with their ids, then the new ones after them (a walk's id never changes over extends)."""
    from export.topomap import open_map

    component_of = {w["label"]: w["component"] for w in joined}
    table = {w.spec.label: {"label": w.spec.label, "source": str(w.traversal.source), "frames": len(w.traversal.frames),
                            "component": component_of[w.spec.label]} for w in built}
    if earlier is None:
        return list(table.values())
    with open_map(earlier.map_path) as reader:  # its walks only (the landmark step reads the whole map)
        old = reader.walks()
    if len(old) == 1 and len(earlier.joined_labels) == 1:  # a map before 1.4: its implicit walk is the build's walk
        old = [dataclasses.replace(old[0], label=earlier.joined_labels[0])]
    ordered, next_id = [], max((w.walk_id for w in old), default=0) + 1
    for walk in sorted(old, key=lambda w: w.walk_id):
        if walk.label in table:
            ordered.append({**table.pop(walk.label), "walk_id": walk.walk_id})
    for label in sorted(table):
        ordered.append({**table[label], "walk_id": next_id})
        next_id += 1
    return ordered


def site_input(built: list[WalkBuilt], digest: str) -> dict:
    """The manifest's ``input`` of a site: every walk's source, all frames by site name."""
    first = built[0].traversal
    return {"source": "; ".join(str(w.traversal.source) for w in built),
            "sources": [str(w.traversal.source) for w in built], "kind": "site", "walks": len(built),
            "frames": sum(len(w.traversal.frames) for w in built), "width": first.width, "height": first.height,
            "sha256": digest,
            "frame_names": [site_name(w.spec.label, n) for w in built for n in w.traversal.names()]}


def site_parts(built: list[WalkBuilt], earlier: EarlierSite | None) -> list[sfm.SitePart]:
    """What the join places: each walk's own registered model, or for an extend the earlier build's model (the walks
    it holds) and each other walk's own."""
    joined_before = set(earlier.joined_labels) if earlier else set()
    parts = []
    for walk in built:
        if walk.spec.label in joined_before:
            continue
        parts.append(sfm.SitePart(labels=[walk.spec.label], model=walk.folder / REGISTERED_MODEL,
                                  database=walk.folder / DATABASE, prefix=f"{walk.spec.label}/",
                                  keyframes=list(walk.keyframes["selection"]["names"]),
                                  image_dir=walk.traversal.image_dir, new=True))
    if earlier is not None:
        old = [w for w in built if w.spec.label in joined_before]
        if earlier.prefix:  # a one-walk build: bare names in its model and database
            (walk,) = old
            keyframes, image_dir = list(walk.keyframes["selection"]["names"]), walk.traversal.image_dir
        else:
            keyframes = [site_name(w.spec.label, n) for w in old for n in w.keyframes["selection"]["names"]]
            image_dir = None  # site names: each walk's frames in its own folder
        parts.append(sfm.SitePart(labels=sorted(joined_before), model=earlier.model, database=earlier.database,
                                  prefix=earlier.prefix, keyframes=keyframes, image_dir=image_dir, new=False,
                                  walk_image_dirs={w.spec.label: w.traversal.image_dir for w in old}))
    return parts


def site_matching_step(options, inputs: dict, out: Path) -> dict:
    """The site database (every part's frames, site names, their matches) and the keyframes matched across walks."""
    sfm_options, site_options, run, parts = options
    database = out / SITE_DATABASE
    (out / "work").mkdir(parents=True, exist_ok=True)
    read = []  # the parts as this step reads them: the earlier build's database from a copy (opening a COLMAP
    for k, part in enumerate(parts):  # database writes to it, and the earlier build is never written)
        if not part.new:
            clone_or_copy(part.database, out / "work" / f"earlier-{k}.db")
            part = dataclasses.replace(part, database=out / "work" / f"earlier-{k}.db")
        read.append(part)
    sfm.site_database(read, database)
    counts = sfm.match_across_walks(database, read, sfm_options, site_options, out / "work", run.log, run.progress)
    shutil.rmtree(out / "work", ignore_errors=True)
    return {"counts": counts, "figures": {k: v for k, v in counts.items() if isinstance(v, (int, float))}}


def join_step(options, inputs: dict, out: Path) -> dict:
    """The walks placed by robust Sim3s where they share verified matches, re-adjusted together: ``model/``; the
    record holds each walk's component and why."""
    sfm_options, site_options, run, parts, built = options
    join = sfm.join_walks(parts, out / SITE_DATABASE, sfm_options, site_options, out / "work", run.log, run.progress)
    shutil.rmtree(out / "work", ignore_errors=True)
    sfm.write_model(join.reconstruction, out / SITE_MODEL)
    report = site_report(join, built)
    for walk in join.walks:
        if not walk["joined"] and walk["reason"] != "only walk":
            warn(f"walk {walk['label']} is not joined to the others (component {walk['component']}): {walk['reason']}")
    figures = {"components": len(join.components), "registered_frames": report["registered"],
               "points": report["num_points"]}
    return {"walks": join.walks, "components": join.components, "bridges": join.bridges, "sfm": report,
            "figures": figures}


def site_registration_step(options, inputs: dict, out: Path) -> dict:
    """Every frame of a joined walk that the site model lacks (its walk's own model could not hold it: a fragment
    the walk's bridging left out, now placed through another walk, or a frame between keyframes there) registered
    by PnP against its walk's neighbouring frames in the site model (``sfm.register_frames``, walk by walk), its
    matches triangulated: ``registered_model/``. The matches go into a scratch copy of the site database. With
    ``frame_matching`` "tracks", a tracked frame whose keyframe before or after is in the site model is registered
    through its walk's tracked matches (``frame_tracks.npz``, as the walk's registration step does:
    :func:`site_tracked_matches`), not by matching its copied descriptors again."""
    sfm_options, registration, site_options, run, built = options
    registration = dataclasses.replace(registration, neighbours=site_options.registration_neighbours,
                                       frame_pairs=site_options.registration_frame_pairs)
    reconstruction = sfm.read_model(out / SITE_MODEL)
    before = set(sfm.world_from_cam_poses(reconstruction))  # the join's frames (its gauge is among them)
    joined = set(inputs["joined"])
    scratch = out / "registration.db"
    clone_or_copy(out / SITE_DATABASE, scratch)
    results = {}
    try:
        for walk in built:
            label = walk.spec.label
            if label not in joined:
                continue
            traversal = SiteTraversal([walk])
            tracks = walk.folder / FRAME_TRACKS
            has_tracks = sfm_options.tracked_frames() and tracks.is_file()
            registered = set(sfm.world_from_cam_poses(reconstruction))
            matched, tracked_pairs = [], 0
            if has_tracks and not set(traversal.names()) <= registered:
                matched, pairs = site_tracked_matches(label, *read_frame_tracks(tracks), registered)
                tracked_pairs = sfm.write_tracked_matches(scratch, pairs, sfm_options.min_pair_inliers)
            rounds = []
            for _ in range(site_options.registration_rounds):
                registered = set(sfm.world_from_cam_poses(reconstruction))
                if all(name in registered for name in traversal.names()):
                    break
                # Its neighbours: every frame of the walk the site model holds (keyframes or not), recording order.
                anchors = [name for name in traversal.names() if name in registered]
                result = sfm.register_frames(scratch, reconstruction, traversal, walk.camera, anchors, sfm_options,
                                             registration, out / "work", run.log, run.progress,
                                             matched_frames=matched)
                rounds.append(result.to_dict())
                if not result.registered:
                    break
            if rounds:
                results[label] = {"frames": rounds[0]["frames"], "registered": sum(r["registered"] for r in rounds),
                                  "rounds": rounds,
                                  **({"tracked_frames": len(matched), "tracked_pairs": tracked_pairs}
                                     if has_tracks else {})}
    finally:
        remove_path(scratch)  # with SQLite's side files
        shutil.rmtree(out / "work", ignore_errors=True)
    if any(r["registered"] for r in results.values()):
        # The frames registered here were placed by PnP against points they could not move: one more bounded
        # adjustment settles them with the rest (hololens-000 A+B: ATE 0.052 -> 0.043 m over 297 frames, 20 s), in
        # the join's gauge (its base walks' first two frames fixed: an extend keeps the earlier map's frame).
        base = set(inputs["base"].split("+"))
        fixed = sorted((image for image in reconstruction.images.values() if image.has_pose
                        and image.name.split("/", 1)[0] in base and image.name in before),
                       key=lambda image: (natural_key(image.name), image.name))[:2]
        with native_log_to(run.log):
            sfm.adjust_globally(reconstruction, sfm_options, site_options.refine_intrinsics,
                                site_options.ba_max_iterations, constant_frames=[image.frame_id for image in fixed])
    sfm.write_model(reconstruction, out / SITE_REGISTERED)
    report = dict(inputs["sfm"])  # the join's report, updated to the frames now registered
    names = set(sfm.world_from_cam_poses(reconstruction))
    report.update(sfm.model_figures(reconstruction))
    report["registered"] = len(names)
    report["unregistered"] = [u for u in report.get("unregistered", []) if u["name"] not in names]
    figures = {"frames": sum(r["frames"] for r in results.values()),
               "registered": sum(r["registered"] for r in results.values()), "points": report.get("num_points", 0)}
    return {"registration": results, "sfm": report, "registered_names": sorted(names), "figures": figures}


def site_tracked_matches(label: str, tracked: list[str], matches: list[tuple[str, str, np.ndarray]],
                         in_model: set[str]) -> tuple[list[str], list[tuple[str, str, np.ndarray]]]:
    """Walk ``label``'s tracked frames (``mapper.build.read_frame_tracks``: bare names) that the site model lacks
    while it holds the keyframe before or after them, by site name, and the tracked matches of those frames (site
    names), for ``sfm.write_tracked_matches``. A run of frames between two keyframes the model both lacks (a walk
    placed keyframe by keyframe that did not place them) is left out: its frames' copied descriptors are matched
    with the frames the model holds, as SIFT-matched frames are."""
    tracked_set = set(tracked)
    keyframes_of: dict[str, set[str]] = {}
    for a, b, _ in matches:
        for frame, other in ((a, b), (b, a)):
            if frame in tracked_set and other not in tracked_set:
                keyframes_of.setdefault(frame, set()).add(other)
    chosen = {name for name in tracked if site_name(label, name) not in in_model
              and any(site_name(label, k) in in_model for k in keyframes_of.get(name, ()))}
    pairs = [(site_name(label, a), site_name(label, b), m) for a, b, m in matches if a in chosen or b in chosen]
    return sorted(site_name(label, name) for name in chosen), pairs


def site_report(join, built: list[WalkBuilt]) -> dict:
    """An SfM report of the site (what ``SfmReport.to_dict`` holds for one walk): each walk's fragments and
    unregistered frames by site name, and every frame of a walk outside the site model with the walk's reason."""
    reconstruction = join.reconstruction
    figures = sfm.model_figures(reconstruction)
    registered = set(sfm.world_from_cam_poses(reconstruction))
    component = {w["label"]: w for w in join.walks}
    fragments, unregistered = [], []
    for walk in built:
        label = walk.spec.label
        walk_report = walk.registration["sfm"]
        for fragment in walk_report.get("fragments", []):
            fragments.append({**fragment, "walk": label})
        missing = {u["name"]: u for u in walk_report.get("unregistered", [])}
        for name in walk.traversal.names():
            full = site_name(label, name)
            if full in registered:
                continue
            if name in missing:
                unregistered.append({**missing[name], "name": full})
            else:
                if not component[label]["joined"]:
                    reason = component[label]["reason"]
                elif component[label].get("piecewise"):  # its frames were placed one by one: not this one
                    reason = (f"no pose against the site model (walk {label} is placed frame by frame: its own "
                              "model did not join)")
                else:
                    reason = "left out by the site's adjustment"
                unregistered.append({"name": full, "features": 0, "verified_pairs": 0, "best_inliers": 0,
                                     "reason": f"walk {label} is not in the site model: {reason}"
                                     if component[label]["component"] != 0 else reason})
    return {"num_frames": sum(len(w.traversal.frames) for w in built), "registered": len(registered),
            "fragments": fragments, "bridges": [{**b, "joined_to": b.get("joined_to")} for b in join.bridges],
            "unregistered": unregistered, "counts": {}, "seconds": {}, "fallback": None, **figures}


def site_priors_of(walks: list, traversals: list[Traversal], topic_priors: list, options: BuildOptions,
                   earlier: EarlierSite | None) -> tuple[dict[str, np.ndarray], str]:
    """Every pose prior of the site by site name: each walk's own (site file, bag topic), the build's --align-to
    (bare names apply to every walk with that frame), and an extend's earlier metric poses. ``walks``: the
    WalkSpecs, with their ``traversals`` and the bag topics' priors (``read_input``'s, by bare names, or None)."""
    from mapper.walks import priors_of_walk, site_priors

    priors: dict[str, np.ndarray] = {}
    sources = []
    names = {spec.label: traversal.names() for spec, traversal in zip(walks, traversals)}
    for spec, own in zip(walks, topic_priors):  # a bag topic's (read_input)
        if own:
            priors.update({site_name(spec.label, n): pose for n, pose in own.items()})
            sources.append(f"{spec.label}: {options.align_to_topic}")
    files: dict[str, dict[str, np.ndarray]] = {}
    for spec in walks:  # each walk's own pose file (a site file's align_to), read once per file
        if spec.align_to:
            source = str(spec.align_to)
            if source not in files:
                files[source] = read_pose_file(source)
                sources.append(source)
            label = spec.label
            own = priors_of_walk(files[source], label, names[label])
            if not own:
                raise InputError(f"align_to {source} of walk {label}: none of its {len(files[source])} poses names "
                                 f"a frame of the walk (e.g. {label}/{names[label][0]} or {names[label][0]})")
            priors.update({site_name(label, n): pose for n, pose in own.items()})
    if options.align_to:  # the build's --align-to: bare names apply to every walk with that frame
        priors.update(site_priors(read_pose_file(options.align_to), names, str(options.align_to)))
        sources.append(str(options.align_to))
    if earlier is not None and earlier.metric and priors:
        for name, pose in read_pose_file(earlier.out / "keyframes.txt").items():
            full = earlier.prefix + name if earlier.prefix else name  # a one-walk build's names are bare
            priors.setdefault(full, pose)
        sources.append(f"{earlier.out}/keyframes.txt")
    return priors, "; ".join(sources)


def site_detections(built: list[WalkBuilt]) -> list[dict]:
    """Every walk's detection records, frames by site name, indices over the site traversal."""
    records, index = [], 0
    for walk in built:
        for record in read_detections(walk.folder):
            records.append({**record, "frame": site_name(walk.spec.label, record["frame"]), "index": index})
            index += 1
    return records


def combined_keyframes(built: list[WalkBuilt]) -> dict:
    """The keyframe selections of every walk, in the manifest's one-walk shape (names by site name, gaps over all)."""
    names, reasons, gaps = [], {}, []
    for walk in built:
        selection = walk.keyframes["selection"]
        names += [site_name(walk.spec.label, n) for n in selection["names"]]
        for key, value in selection.get("reasons", {}).items():
            reasons[site_name(walk.spec.label, key)] = value
        gaps.append(selection["gaps"])
    first = built[0].keyframes["selection"]
    return {**first, "names": names, "keyframes": len(names), "reasons": reasons,
            "gaps": {"min": min(g["min"] for g in gaps), "median": float(np.median([g["median"] for g in gaps])),
                     "max": max(g["max"] for g in gaps)},
            "per_walk": {w.spec.label: {k: v for k, v in w.keyframes["selection"].items() if k not in ("names",
                                                                                                     "reasons")}
                         for w in built}}


def combined_registration(built: list[WalkBuilt]) -> dict:
    records = {w.spec.label: w.registration["registration"] for w in built}
    return {"frames": sum(r.get("frames", 0) for r in records.values()),
            "registered": sum(r.get("registered", 0) for r in records.values()), "per_walk": records}


def combined_detection(built: list[WalkBuilt], staging: Path) -> dict:
    """The detector's summary over every walk (the first walk's files for the report's figures)."""
    first = dict(built[0].detection["summary"])
    frames = sum(w.detection["summary"].get("frames", 0) for w in built)
    boxes = sum(w.detection["summary"].get("boxes", 0) for w in built)
    first.update(frames=frames, boxes=boxes, mean_boxes_per_frame=boxes / frames if frames else 0.0,
                 per_walk={w.spec.label: w.detection["summary"] for w in built})
    return first
