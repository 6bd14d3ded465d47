"""The build report: ``OUT/report.html``, one self-contained page about one ``lmap build``.

People look before they read: is the trajectory whole, where are the landmarks and what do they look like, which
stage took the time, where did SfM struggle. The page shows, from the files of a finished (or staged) build:

* the trajectory and the landmarks from above, coloured by kind (the paper's Fig. 2 and 4), with unregistered gaps;
* the landmark gallery: one row of representative patches per landmark (the paper's Fig. 7);
* for a map of two or more walks, what changed: the latest walk's statuses (``landmarks.changes``), a plot from above
  with the changes marked, and each changed landmark's patches from the earlier walks beside a crop of the latest
  walk's frame at its place (from the walk's recording, where the build read it);
* seconds per stage (bar chart and table);
* detector statistics: boxes and tracked points per frame over the walk, repeatability;
* SfM diagnostics: registered frames along the recording, fragments and bridges, unregistered runs and why,
  reprojection error, alignment residual;
* the map file's figures: counts, bytes by table, size against the COLMAP model and database.

Every figure is a matplotlib PNG (Agg, no display) embedded as a base64 data URI, the CSS is inline and there is no
script: the page opens offline, from anywhere, alone. A part the build lacks (no landmark map, no alignment, no
detections, ...) is said on the page; a file that is there but damaged is an error naming the file.

Reads only files (and the manifest dict a build passes in before publishing); never imports ``mapper``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import re
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection

from export.buildfiles import (DETECTIONS_FILE, NotABuildError, build_output, check_manifest,
                               read_detections, read_manifest)
from export.figures import figure_png, new_figure
from export.files import write_text_atomic
from export.posefile import PoseFileError, parse_pose_text
from export.style import format_bytes, kind_hex
from export.topomap import MapSummary, open_map
from landmarks.grouping import walk_down
from landmarks.types import (CHANGE_GONE, CHANGE_MOVED, CHANGE_NEW, CHANGE_STABLE, CHANGE_STATUSES, CHANGE_UNKNOWN,
                             KIND_COMPACT, KIND_PLANAR, LandmarkMap, Patch)

REPORT_FILE = "report.html"
REGISTERED_COLOUR = "#2ca02c"
UNREGISTERED_COLOUR = "#d62728"
MAX_BACKGROUND_POINTS = 40_000  # SfM points drawn under the top-down view: a random subset keeps the PNG small
PATCH_HEIGHT_PX = 72  # gallery patches are shown this tall (the PNGs keep their own resolution)
PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
             "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
             "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8"}


# ----------------------------------------------------------------------------------------------- reading

@dataclass
class BuildFolder:
    """What the report reads from a build folder. ``None`` / empty = the build does not have that part."""

    folder: Path
    manifest: dict
    frame_names: list[str]  # the traversal's frames in recording order
    world_from_cam: dict[str, np.ndarray]  # keyframes.txt: registered frames, 4x4 world_from_cam
    has_keyframes: bool
    detections: list[dict] | None  # detections.jsonl, one record per frame
    landmark_map: LandmarkMap | None  # map.lmap
    map_summary: MapSummary | None
    points_xyz: np.ndarray  # (N, 3) SfM points from points.ply; (0, 3) when absent
    notes: list[str] = field(default_factory=list)  # optional files this build lacks

    @cached_property
    def registered(self) -> set[str]:
        """The registered frames' names; worked out once (a set per frame would make the report quadratic)."""
        if self.has_keyframes:
            return set(self.world_from_cam)
        unregistered = {u.get("name") for u in (self.manifest.get("sfm") or {}).get("unregistered", [])}
        return set(self.frame_names) - unregistered


def read_keyframes(path: Path) -> dict[str, np.ndarray]:
    """keyframes.txt: ``NAME + 16 numbers`` per line (export.posefile), order kept."""
    try:
        return parse_pose_text(path.read_text(encoding="utf-8"), str(path), require_poses=False)
    except (OSError, UnicodeDecodeError) as error:
        raise NotABuildError(f"{path}: not a readable keyframes file ({error}); rebuild with `lmap build`") from None
    except PoseFileError as error:
        raise NotABuildError(f"{error}; rebuild with `lmap build`") from None


def read_ply_xyz(path: Path) -> np.ndarray:
    """The vertices' x y z of a binary little-endian or ASCII PLY (what pycolmap's export_PLY writes)."""
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise NotABuildError(f"{path}: not a PLY file")
    try:
        fmt, count, properties = ply_vertex_layout(data[:end].decode("ascii", "replace").splitlines())
        names = [name for name, _ in properties]
        body = data[data.index(b"\n", end) + 1:]
        if fmt == "ascii":
            table = np.loadtxt(io.BytesIO(body), max_rows=count, ndmin=2)
            return table[:, [names.index(axis) for axis in "xyz"]].astype(np.float64)
        vertices = np.frombuffer(body, dtype=np.dtype(properties), count=count)
    except (ValueError, IndexError) as error:  # a truncated file, a bad count, an unknown property type
        raise NotABuildError(f"{path}: damaged PLY ({error})") from None
    return np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float64)


def ply_vertex_layout(header: list[str]) -> tuple[str, int, list[tuple[str, str]]]:
    """(format, vertex count, [(property, numpy type)]) of a PLY header whose first element is the vertices."""
    fmt, count, properties, element = "", 0, [], None
    for words in (line.split() for line in header):
        if words[:1] == ["format"]:
            fmt = words[1]
        elif words[:1] == ["element"]:
            element = words[1]
            count = int(words[2]) if element == "vertex" else count
        elif words[:1] == ["property"] and element == "vertex":
            if len(words) != 3 or words[1] not in PLY_TYPES:
                raise ValueError(f"vertex property {' '.join(words[1:])!r} is not a plain number")
            properties.append((words[2], PLY_TYPES[words[1]]))
    if fmt not in ("binary_little_endian", "ascii") or not {"x", "y", "z"} <= {name for name, _ in properties}:
        raise ValueError("expected x y z vertices, binary little-endian or ASCII")
    return fmt, count, properties


def load_build(folder: Path, manifest: dict | None = None) -> BuildFolder:
    manifest = check_manifest(manifest, "the manifest given") if manifest is not None else read_manifest(folder)
    notes: list[str] = []

    keyframes_path = folder / "keyframes.txt"
    world_from_cam = read_keyframes(keyframes_path) if keyframes_path.is_file() else {}
    if not keyframes_path.is_file():
        notes.append("no keyframes.txt: no trajectory to draw; registration is taken from the manifest")
    detections_path = build_output(folder, manifest, "detections")  # walks/LABEL/, or OUT/ before that layout
    detections = read_detections(detections_path) if detections_path.is_file() else None
    site_walks = manifest.get("walks") if isinstance(manifest.get("walks"), list) else []
    if len(site_walks) > 1:  # a site: every walk's detections, frames by site name (LABEL/IMAGE)
        detections = []
        for walk in site_walks:
            label, walk_folder = walk.get("label"), walk.get("folder")
            inside = isinstance(walk_folder, str) and Path(walk_folder).parts[:1] == ("walks",) and \
                ".." not in Path(walk_folder).parts  # a manifest names folders of its own build only
            path = folder / walk_folder / DETECTIONS_FILE if inside else None
            if not isinstance(label, str) or path is None or not path.is_file():
                notes.append(f"walk {label}: no detections.jsonl, its frames have no detector figures")
                continue
            detections += [{**d, "frame": f"{label}/{d.get('frame')}"} for d in read_detections(path)]
    if detections is None:
        notes.append("no detections.jsonl: no per-frame detector figures")
    landmark_map, map_summary = None, None
    if (folder / "map.lmap").is_file():
        with open_map(folder / "map.lmap") as reader:  # a damaged map raises MapFileError naming the file
            landmark_map, map_summary = reader.read(), reader.summary()
    else:
        notes.append("no map.lmap: this build has no landmark map (made before the map file existed, or the "
                     "landmark step did not run); no landmarks, gallery or map-file figures")
    points_path = folder / "points.ply"
    points_xyz = read_ply_xyz(points_path) if points_path.is_file() else np.zeros((0, 3))

    frame_names = list((manifest.get("input") or {}).get("frame_names") or [])
    if not frame_names:
        frame_names = [d.get("frame", str(i)) for i, d in enumerate(detections)] if detections else list(world_from_cam)
    return BuildFolder(folder=folder, manifest=manifest, frame_names=frame_names, world_from_cam=world_from_cam,
                       has_keyframes=keyframes_path.is_file(), detections=detections, landmark_map=landmark_map,
                       map_summary=map_summary, points_xyz=points_xyz, notes=notes)


# ----------------------------------------------------------------------------------------------- figures

def ground_plane(world_from_cam: np.ndarray) -> np.ndarray:
    """(3, 2) axes of the floor plane seen from above: the walk's main direction, then "up x main" so that
    (x, y, up) is right-handed and the plot is a view from above."""
    up = -walk_down(world_from_cam)
    centres = world_from_cam[:, :3, 3]
    flat = (centres - centres.mean(0)) @ (np.eye(3) - np.outer(up, up))
    values, vectors = np.linalg.eigh(flat.T @ flat)
    main = vectors[:, -1] if values[-1] > 1e-12 else world_from_cam[:, :3, 0].mean(0)  # one frame: camera x
    main = main - (main @ up) * up
    main /= np.linalg.norm(main)
    return np.stack([main, np.cross(up, main)], axis=1)


def recording_runs(positions: list[int]) -> list[list[int]]:
    """Sorted recording positions split where frames are missing: [[0, 1, 2], [5, 6]] for 0 1 2 5 6."""
    runs: list[list[int]] = []
    for position in sorted(positions):
        if runs and position == runs[-1][-1] + 1:
            runs[-1].append(position)
        else:
            runs.append([position])
    return runs


def box_footprint(center: np.ndarray, axes: np.ndarray, extent: np.ndarray, to_plane) -> np.ndarray:
    """The oriented box's outline from above: the convex hull of its 8 corners in the plane, in order."""
    from scipy.spatial import ConvexHull, QhullError

    corners = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
    outline = to_plane(center + (corners * extent) @ axes.T)
    try:
        return outline[ConvexHull(outline).vertices]
    except QhullError:  # a box flat in the view (zero extent): its extreme corners make a line
        return outline[[np.argmin(outline[:, 0]), np.argmax(outline[:, 0])]]


def fit_to_extents(figure, axis, extents: list[np.ndarray]) -> None:
    """A plot from above framed on ``extents`` ((k, 2) arrays) with a 5 % margin, equal axes, and the figure sized to
    the scene's shape (9 inches wide, little white)."""
    low, high = np.min([e.min(0) for e in extents], 0), np.max([e.max(0) for e in extents], 0)
    margin = 0.05 * max(float(np.max(high - low)), 1e-6)
    axis.set_xlim(low[0] - margin, high[0] + margin)
    axis.set_ylim(low[1] - margin, high[1] + margin)
    axis.set_aspect("equal")
    width, height = high - low + 2 * margin
    figure.set_size_inches(9, float(np.clip(8 * height / width + 1, 3.5, 11)))


def topdown_png(build: BuildFolder) -> bytes:
    """Trajectory (solid where frames registered, dashed across unregistered gaps), SfM points in grey, and each
    landmark's points, outline, id and normal (planar) coloured by kind."""
    position_of = {name: i for i, name in enumerate(build.frame_names)}
    for name in build.world_from_cam:  # a keyframe the frame list lacks goes after the walk, in file order
        position_of.setdefault(name, len(position_of))
    ordered = sorted(build.world_from_cam, key=position_of.__getitem__)
    poses = np.array([build.world_from_cam[n] for n in ordered])
    plane, origin = ground_plane(poses), poses[:, :3, 3].mean(0)

    def to_plane(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - origin) @ plane

    figure = new_figure(9, 9)  # resized below to the scene's aspect ratio
    axis = figure.add_subplot(1, 1, 1)
    extents = [to_plane(poses[:, :3, 3])]
    if len(build.points_xyz):
        chosen = np.random.default_rng(0).permutation(len(build.points_xyz))[:MAX_BACKGROUND_POINTS]
        background = to_plane(build.points_xyz[chosen])
        axis.scatter(background[:, 0], background[:, 1], s=0.3, c="0.8", linewidths=0, rasterized=True,
                     label="SfM points")
        extents.append(np.percentile(background, [2, 98], axis=0))  # the bulk of the scene, not far outliers
    draw_trajectory(axis, [position_of[n] for n in ordered], to_plane(poses[:, :3, 3]))
    if build.landmark_map is not None:
        extents += draw_landmarks(axis, build.landmark_map, to_plane)
    fit_to_extents(figure, axis, extents)
    unit = "m" if build.manifest.get("units") == "metres" else "SfM units"
    axis.set_xlabel(f"along the walk's main direction ({unit})")
    axis.set_ylabel(f"across ({unit})")
    axis.legend(loc="best", fontsize=8, markerscale=1.5)
    figure.tight_layout()
    return figure_png(figure)


def draw_trajectory(axis, positions: list[int], path: np.ndarray) -> None:
    """``path[i]`` is the camera centre of the frame at recording position ``positions[i]`` (ascending)."""
    index_of = {position: i for i, position in enumerate(positions)}
    runs = recording_runs(positions)
    # All runs in one line and all gaps in another, broken by NaN: one artist per run is thousands over a long
    # walk (matplotlib's cost is per artist).
    gap = np.full((1, 2), np.nan)
    solid = np.concatenate([part for run in runs for part in (path[[index_of[p] for p in run]], gap)])[:-1]
    axis.plot(solid[:, 0], solid[:, 1], "-", color="black", lw=1.2, label="trajectory")
    if len(runs) > 1:
        jumps = np.concatenate([part for k in range(len(runs) - 1)
                                for part in (path[[index_of[runs[k][-1]], index_of[runs[k + 1][0]]]], gap)])[:-1]
        axis.plot(jumps[:, 0], jumps[:, 1], "--", color=UNREGISTERED_COLOUR, lw=1.2, label="unregistered gap")
    axis.plot(*path[0], "o", color=REGISTERED_COLOUR, ms=7, label="start")
    axis.plot(*path[-1], "s", color="black", ms=6, label="end")


def draw_landmarks(axis, landmark_map: LandmarkMap, to_plane) -> list[np.ndarray]:
    """Draws every landmark and the ground's points; returns the landmarks' outlines (for the axis limits)."""
    xyz_of = {p.point_id: p.xyz for p in landmark_map.points}
    outlines = []
    for kind in (KIND_PLANAR, KIND_COMPACT):
        count = sum(lm.kind == kind for lm in landmark_map.objects)
        axis.plot([], [], "s", color=kind_hex(kind), label=f"{kind} landmark ({count})")
    ground = landmark_map.ground
    if ground is not None:  # its points only: its box is the whole floor
        floor = to_plane(np.array([xyz_of[i] for i in ground.point_ids if i in xyz_of]))
        axis.scatter(floor[:, 0], floor[:, 1], s=1, color="tan", linewidths=0, alpha=0.6,
                     label=f"ground points kept for localization ({len(floor)})")
    # All landmarks' points in one scatter and all outlines in one collection: matplotlib's cost is per artist.
    point_xy, point_colours, colours = [np.zeros((0, 2))], [], []
    for lm in landmark_map.objects:
        colour = kind_hex(lm.kind)
        points = to_plane(np.array([xyz_of[i] for i in lm.point_ids if i in xyz_of]))
        point_xy.append(points)
        point_colours += [colour] * len(points)
        outline = box_footprint(lm.center, lm.axes, lm.extent, to_plane)
        colours.append(colour)
        centre = to_plane(lm.center)[0]
        if lm.normal is not None:  # the side it was seen from
            tip = to_plane(lm.center + lm.normal * 0.5 * max(lm.size, 1e-9))[0] - centre
            axis.annotate("", xy=tuple(centre + tip), xytext=tuple(centre),
                          arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.2})
        axis.text(centre[0], centre[1], str(lm.landmark_id), fontsize=8, ha="center", va="center", weight="bold")
        outlines.append(outline)
    points_xy = np.concatenate(point_xy)
    if len(points_xy):
        axis.scatter(points_xy[:, 0], points_xy[:, 1], s=2, c=point_colours, linewidths=0, alpha=0.5)
    if outlines:
        axis.add_collection(PolyCollection(outlines, facecolors=colours, edgecolors=colours, alpha=0.12,
                                           linewidths=1.0))
    return outlines


def seconds_png(stages: dict[str, float]) -> bytes:
    names = list(stages)
    figure = new_figure(9, 0.4 * len(names) + 1.0)
    axis = figure.add_subplot(1, 1, 1)
    bars = axis.barh([n.replace("_", " ") for n in names], [stages[n] for n in names], color="#4c72b0")
    axis.bar_label(bars, labels=[f"{stages[n]:.1f} s" for n in names], padding=3, fontsize=8)
    axis.invert_yaxis()  # pipeline order, top to bottom
    axis.set_xlabel("seconds")
    axis.margins(x=0.12)
    figure.tight_layout()
    return figure_png(figure)


def detections_png(detections: list[dict]) -> bytes:
    """Boxes per frame (detection frames marked) and tracked points per frame, along the recording."""
    positions = np.arange(len(detections))
    boxes = np.array([len(d["boxes"]) for d in detections])
    points = np.array([d.get("points", 0) for d in detections])
    detected = np.array([bool(d.get("detected")) for d in detections])
    figure = new_figure(10, 4.2)
    top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=[3, 2])
    top.step(positions, boxes, where="mid", color="#4c72b0", lw=1.0, label="landmark boxes")
    top.plot(positions[detected], boxes[detected], "v", color="#dd8452", ms=4, label="detection frame (FAST)")
    top.axhline(boxes.mean(), color="0.4", ls=":", lw=1, label=f"mean {boxes.mean():.2f}")
    top.set_ylabel("boxes")
    top.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=3, fontsize=8, frameon=False)
    bottom.plot(positions, points, color="0.3", lw=1.0)
    bottom.set_ylabel("tracked points")
    bottom.set_xlabel("frame (recording order)")
    figure.tight_layout()
    return figure_png(figure)


def registration_png(build: BuildFolder) -> bytes:
    """Two strips along the recording: registered / unregistered frames, and the SfM fragments' spans."""
    names = build.frame_names
    position_of = {name: i for i, name in enumerate(names)}
    registered = build.registered
    fragments = [f for f in (build.manifest.get("sfm") or {}).get("fragments", [])
                 if f.get("first") in position_of and f.get("last") in position_of]
    figure = new_figure(10, 1.9 if fragments else 1.3)
    axis = figure.add_subplot(1, 1, 1)
    # One broken_barh per colour with all its runs: one artist per run is thousands over a long walk.
    for inside, colour in ((True, REGISTERED_COLOUR), (False, UNREGISTERED_COLOUR)):
        runs = recording_runs([position_of[n] for n in names if (n in registered) == inside])
        if runs:
            axis.broken_barh([(run[0] - 0.5, len(run)) for run in runs], (1.1, 0.8), color=colour)
    ticks, labels = [1.5], ["registered"]
    for k, fragment in enumerate(fragments):
        start, stop = position_of[fragment["first"]], position_of[fragment["last"]]
        axis.broken_barh([(start - 0.5, stop - start + 1)], (0.1 + 0.8 * k / len(fragments), 0.8 / len(fragments)),
                         color=f"C{k % 10}", alpha=0.7)
    if fragments:
        ticks, labels = [0.5, 1.5], [f"{len(fragments)} fragment(s)", "registered"]
    axis.set_yticks(ticks, labels)
    axis.set_ylim(0 if fragments else 1.0, 2.0)
    axis.set_xlim(-0.5, max(len(names), 1) - 0.5)
    axis.set_xlabel("frame (recording order); green registered, red unregistered")
    figure.tight_layout()
    return figure_png(figure)


def sizes_png(sizes: dict[str, int]) -> bytes:
    names = list(sizes)
    figure = new_figure(9, 0.45 * len(names) + 1.0)
    axis = figure.add_subplot(1, 1, 1)
    megabytes = [sizes[n] / 1e6 for n in names]
    bars = axis.barh(names, megabytes, color=["#55a868"] + ["0.6"] * (len(names) - 1))
    axis.bar_label(bars, labels=[f"{m:.2f} MB" for m in megabytes], padding=3, fontsize=8)
    axis.invert_yaxis()
    axis.set_xlabel("MB")
    axis.margins(x=0.15)
    figure.tight_layout()
    return figure_png(figure)


# ----------------------------------------------------------------------------------------------- HTML

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; color: #222; margin: 0; background: #f6f6f4; }
main { max-width: 1080px; margin: 0 auto; padding: 16px 24px 40px; background: #fff; }
h1 { font-size: 1.6em; margin: 0.4em 0 0.1em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ddd; padding-bottom: 4px; margin-top: 1.8em; }
.sub { color: #666; margin: 0 0 1em; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #ddd; padding: 3px 9px; text-align: left; vertical-align: top; }
th { background: #f0f0ee; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 0.8em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
.note { background: #fff8e1; border-left: 4px solid #f0c040; padding: 6px 10px; margin: 0.6em 0; }
.fail { background: #fdecea; border-left: 4px solid #d62728; padding: 6px 10px; margin: 0.6em 0; }
.ok { background: #eef7ee; border-left: 4px solid #2ca02c; padding: 6px 10px; margin: 0.6em 0; }
.glance { display: flex; flex-wrap: wrap; gap: 10px; margin: 0.8em 0; }
.glance div { background: #f4f6fa; border-radius: 6px; padding: 8px 14px; min-width: 130px; }
.glance b { display: block; font-size: 1.35em; }
.landmark { border-top: 1px solid #eee; padding: 6px 0; }
.landmark img { height: 72px; width: auto; margin: 2px 4px 2px 0; border: 1px solid #ccc; image-rendering: auto; }
.kind { display: inline-block; color: #fff; border-radius: 3px; padding: 0 6px; font-size: 0.85em; }
details pre { background: #f6f6f6; padding: 8px; overflow-x: auto; font-size: 0.8em; }
"""


NUMBER = re.compile(r"^[-+]?[\d.,]+(-[\d.,]+)?( ?(%|px|m|s|kB|MB|B))?( (of|/) [\d.,]+)?$")  # right-aligned in tables


def esc(value: object) -> str:
    return html.escape(str(value), quote=True)


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def figure_html(png: bytes, alt: str, caption: str) -> str:
    return (f'<figure><img class="figure" src="{data_uri(png)}" alt="{esc(alt)}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


def table_html(header: list[str], rows: list[list[object]]) -> str:
    def cell(value: object, tag: str, column: int) -> str:
        numeric = tag == "td" and column > 0 and (isinstance(value, (int, float)) or NUMBER.match(str(value)))
        return f'<{tag}{" class=num" if numeric else ""}>{esc(value)}</{tag}>'

    head = "".join(cell(h, "th", i) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell(v, "td", i) for i, v in enumerate(row)) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def note_html(text: str) -> str:
    return f'<p class="note">{esc(text)}</p>'


def ok_html(text: str) -> str:
    return f'<p class="ok">{esc(text)}</p>'


def section_html(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{esc(title)}</h2>{body}</section>'


def folder_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


# ----------------------------------------------------------------------------------------------- sections

def short_source(source: object) -> str:
    """The recording's last two path parts ("hololens-000/images"): a folder's own name is often generic."""
    parts = Path(str(source)).parts
    return "/".join(parts[-2:]) if parts else "unknown source"


def header_html(build: BuildFolder) -> str:
    m = build.manifest
    source = (m.get("input") or {}).get("source", "unknown source")
    created = m.get("created_unix")
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(created)) if isinstance(created, (int, float)) else "?"
    camera = m.get("camera") or {}
    camera_text = (f'{camera.get("model", "?")} {camera.get("width", "?")}x{camera.get("height", "?")} '
                   f'({camera.get("source", "?")})') if camera else "not recorded"
    failed = {"failed": " (failed)", "running": " (not finished)"}.get(str(m.get("status")), "")
    return (f"<h1>lmap build report{failed}: {esc(short_source(source))}</h1>"
            f'<p class="sub">{esc(source)} · built {esc(when)} with landmark-mapper {esc(m.get("version", "?"))} · '
            f"camera {esc(camera_text)} · map units {esc(m.get('units', '?'))}</p>")


def glance_html(build: BuildFolder) -> str:
    m = build.manifest
    sfm = m.get("sfm") or {}
    items = [("registered frames", f"{len(build.registered & set(build.frame_names))}/{len(build.frame_names)}")]
    if build.landmark_map is not None:
        planar = sum(lm.kind == KIND_PLANAR for lm in build.landmark_map.objects)
        items.append(("landmarks", f"{len(build.landmark_map.objects)} ({planar} planar)"))
    if build.map_summary is not None:
        items.append(("map file", format_bytes(build.map_summary.bytes)))
    changed = changed_counts(build)
    if changed is not None:
        items.append(("changed landmarks", ", ".join(f"{n} {s}" for s, n in changed.items() if n) or "none"))
    if isinstance(sfm.get("mean_reprojection_error_px"), (int, float)):
        items.append(("reprojection error", f"{sfm['mean_reprojection_error_px']:.2f} px"))
    if m.get("alignment"):
        items.append(("alignment RMSE", f"{m['alignment']['residual_rmse']:.3f} m"))
    if isinstance((m.get("seconds") or {}).get("total"), (int, float)):
        items.append(("build time", f"{m['seconds']['total']:.0f} s"))
    cells = "".join(f"<div><b>{esc(value)}</b>{esc(label)}</div>" for label, value in items)
    notes = "".join(note_html(n) for n in build.notes)
    return f'<div class="glance">{cells}</div>{notes}'


def topdown_section(build: BuildFolder) -> str:
    if not build.world_from_cam:
        return section_html("map", "The map from above", note_html("No registered frames (keyframes.txt missing or "
                                                                     "empty): there is no trajectory to draw."))
    gaps = len(recording_runs([i for i, n in enumerate(build.frame_names) if n in build.world_from_cam])) - 1
    caption = (f"{len(build.world_from_cam)} registered frames"
               + (f", {gaps} unregistered gap(s) dashed" if gaps else ", no gaps")
               + (f", {len(build.landmark_map.objects)} landmarks (red planar with its normal, blue compact)"
                  if build.landmark_map is not None else ", no landmark map in this build")
               + ("; tan: the ground's points, kept for localization"
                  if build.landmark_map is not None and build.landmark_map.ground is not None else "")
               + "; grey: SfM points. Seen from above the walk's floor plane.")
    body = figure_html(topdown_png(build), "trajectory and landmarks from above", caption)
    if build.landmark_map is not None and not build.landmark_map.objects:
        body += note_html("The landmark map holds no landmarks: see the landmark figures below for why.")
    return section_html("map", "The map from above", body)


def gallery_section(build: BuildFolder) -> str:
    title = "Landmark gallery"
    if build.landmark_map is None:
        return section_html("gallery", title, note_html("No landmark map (map.lmap) in this build."))
    landmark_map = build.landmark_map
    summary = build.manifest.get("landmarks") or {}
    counts = table_html(["boxes", "views labelled", "views kept", "landmarks", "points kept", "patches kept"],
                        [[summary.get("boxes", "?"), summary.get("views", "?"), summary.get("landmark_views", "?"),
                          len(landmark_map.objects), len(landmark_map.points),
                          f"{len(landmark_map.patches)} of {summary.get('patches_in', '?')}"]])
    if not landmark_map.objects:
        return section_html("gallery", title, counts + note_html(
            "No landmarks: no detector box had enough labelled SfM points in one spatial cluster."))
    names = {kf.keyframe_id: kf.name for kf in landmark_map.keyframes}
    patches_of = patches_by_landmark(landmark_map)
    unit = "m" if landmark_map.units == "metres" else "units"
    rows = [landmark_row_html(lm, sorted(patches_of.get(lm.landmark_id, []), key=lambda p: -p.num_merged), names,
                              unit) for lm in landmark_map.objects]
    intro = ("<p>One row per landmark: its representative patches (paper §3.2: views merged by HSV histogram and "
             "NCC; each patch stands for the views it merged), largest group first.</p>")
    return section_html("gallery", title, counts + intro + "".join(rows))


def patches_by_landmark(landmark_map: LandmarkMap) -> dict[int, list[Patch]]:
    """Each landmark's patches, in the map's order."""
    patches_of: dict[int, list[Patch]] = {}
    for patch in landmark_map.patches:
        patches_of.setdefault(patch.landmark_id, []).append(patch)
    return patches_of


def walks_section(build: BuildFolder) -> str:
    """A site's walks (label, frames, what the map holds, component, why) and its landmarks seen from two or more
    walks, each with its patches side by side per walk. Nothing for a one-walk build."""
    walks = build.manifest.get("walks")
    if not isinstance(walks, list) or len(walks) < 2 or not all(isinstance(w, dict) for w in walks):
        return ""
    rows = [[w.get("label"), w.get("frames"), w.get("registered"), w.get("component"),
             "yes" if w.get("joined") else "no", w.get("reason")] for w in walks]
    body = table_html(["walk", "frames", "in the map", "component", "joined", "why"], rows)
    body += ("<p>Component 0 is the map. A walk that shares no verifiable overlap with the others is its own "
             "component: its frames are not in this map (its own model is in walks/LABEL/registered_model).</p>")
    landmark_map = build.landmark_map
    if landmark_map is not None and landmark_map.objects:
        names = {kf.keyframe_id: kf.name for kf in landmark_map.keyframes}
        label_of = {walk.walk_id: walk.label for walk in landmark_map.walks}  # the map's own walk table
        walk_of = {kf.keyframe_id: label_of.get(kf.walk_id, "") for kf in landmark_map.keyframes}
        patches_of = patches_by_landmark(landmark_map)
        shared = []
        for lm in landmark_map.objects:
            seen = sorted({walk_of.get(k, "") for k in lm.keyframe_ids} - {""})
            if len(seen) > 1:
                shared.append((lm, seen))
        body += (f"<p>{len(shared)} of {len(landmark_map.objects)} landmarks have views from two or more walks"
                 + (" (each shown with its patches from every walk):" if shared else ".") + "</p>")
        for lm, seen in shared[:MAX_SHARED_SHOWN]:
            cells = []
            for label in seen:
                patches = [p for p in patches_of.get(lm.landmark_id, []) if walk_of.get(p.keyframe_id) == label]
                images = "".join(f'<img src="{data_uri(p.png)}" alt="patch {p.patch_id}" '
                                 f'title="{esc(names.get(p.keyframe_id))}">' for p in patches[:4])
                views = sum(1 for k in lm.keyframe_ids if walk_of.get(k) == label)
                cells.append(f"<td><b>{esc(label)}</b> ({views} keyframes)<br>{images or esc('(no patch of this walk)')}</td>")
            body += (f'<div class="landmark"><b>#{lm.landmark_id}</b> {esc(lm.kind)} {esc(lm.colour_name)}'
                     f"<table><tr>{''.join(cells)}</tr></table></div>")
    return section_html("walks", "Walks", body)


MAX_SHARED_SHOWN = 12  # landmarks seen from several walks drawn in the report (the count says how many in all)


# ----------------------------------------------------------------------------------------------- changes

MAX_CHANGES_SHOWN = 24  # changed landmarks drawn with their patches and crops (the count says how many in all)
MAX_PATCHES_SHOWN = 4  # stored patches per landmark and side (earlier walks, judged walk), largest group first
MAX_UNKNOWN_LISTED = 60  # ids of the landmarks the judged walk did not look at, listed (the count says how many)
CHANGE_COLOURS = {CHANGE_STABLE: "#b0b0b0", CHANGE_GONE: "#d62728", CHANGE_NEW: "#2ca02c", CHANGE_MOVED: "#ff7f0e",
                  CHANGE_UNKNOWN: "#6baed6"}


def schema_at_least(summary: MapSummary | None, minor: int) -> bool:
    match = re.fullmatch(r"(\d+)\.(\d+)", summary.schema_version) if summary is not None else None
    return bool(match) and (int(match.group(1)), int(match.group(2))) >= (1, minor)


def changed_counts(build: BuildFolder) -> dict[str, int] | None:
    """gone / new / moved counts of the stored judgement (None: one walk, a map before change evidence, or a
    stored judgement of every walk, against none)."""
    landmark_map = build.landmark_map
    if landmark_map is None or len(landmark_map.walks_or_implicit()) < 2 or not schema_at_least(build.map_summary, 5):
        return None
    from export.changes_view import CHANGED, changes_of_map

    view = changes_of_map(landmark_map, build.folder / "map.lmap")  # what the changes section shows
    if not view.comparable:  # every walk judged: nothing compared
        return None
    counts = view.summary()
    return {status: counts[status] for status in CHANGED}


def changes_section(build: BuildFolder) -> str:
    """What changed between the walks (a map of two or more walks): the statuses of the walk judged (the latest)
    against the earlier ones, a plot from above with the changes marked, and each changed landmark's stored patches
    from the earlier walks beside the judged walk's view of the same place. Nothing for a one-walk map."""
    from export.changes_view import CHANGED, changes_of_map, walk_labels

    landmark_map = build.landmark_map
    if landmark_map is None or len(landmark_map.walks_or_implicit()) < 2:
        return ""
    title = "Changes between walks"
    if not schema_at_least(build.map_summary, 5):
        return section_html("changes", title, note_html(
            f"The map file ({build.map_summary.schema_version}) predates change evidence (stored from 1.5 on): "
            "rebuild with this version of lmap (the same `lmap build` or `lmap extend` command into the same folder: "
            "only the landmark step runs again) to see what changed between the walks."))
    view = changes_of_map(landmark_map, build.folder / "map.lmap")
    if not view.comparable:  # the stored judgement judges every walk: none before them to compare with
        return section_html("changes", title, note_html(
            f"The map's stored judgement judges every walk ({walk_labels(view.judged)}) against no "
            "earlier walk: nothing to compare; `lmap changes OUT --since LABEL` judges the walks after LABEL."))
    counts = view.summary()
    judged, earlier = walk_labels(view.judged), walk_labels(view.earlier)
    changed = [c for c in view.changes if c.status in CHANGED]
    figures = ", ".join(f"{counts[s]} {s}" for s in CHANGE_STATUSES)
    notes = "".join(note_html(n) for n in view.notes)
    if not changed:
        return section_html("changes", title,
                            ok_html(f"No changes: walk {judged} against {earlier} ({figures}).") + notes)
    body = (f"<p>Walk <b>{esc(judged)}</b> judged against {esc(earlier)} (the latest walk against the earlier ones; "
            f"<code>lmap changes OUT --since LABEL</code> judges others): {esc(figures)}. <i>unknown</i>: the judged "
            "walk did not look at the place as the earlier views did (never called gone for that).</p>") + notes
    body += figure_html(changes_topdown_png(build, view), "changes from above",
                        "The walks and the landmarks from above: gone red, new green, moved orange (arrow from the "
                        "old place to the new), unknown blue, stable grey; the judged walk's path black, earlier "
                        "walks' grey.")
    body += "".join(change_row_html(build, view, change) for change in changed[:MAX_CHANGES_SHOWN])
    if len(changed) > MAX_CHANGES_SHOWN:
        body += note_html(f"{len(changed) - MAX_CHANGES_SHOWN} more changed landmarks are not drawn; "
                          "`lmap changes OUT` lists every one.")
    unknown = [c.landmark_id for c in view.changes if c.status == CHANGE_UNKNOWN]
    if unknown:
        listed = ", ".join(f"#{i}" for i in unknown[:MAX_UNKNOWN_LISTED])
        more = f" and {len(unknown) - MAX_UNKNOWN_LISTED} more" if len(unknown) > MAX_UNKNOWN_LISTED else ""
        body += f"<p>Not looked at by {esc(judged)} (unknown, {len(unknown)}): {esc(listed + more)}.</p>"
    return section_html("changes", title, body)


def change_row_html(build: BuildFolder, view, change) -> str:
    """One changed landmark: its stored patches from the earlier walks (or, when they never saw it, an earlier
    walk's frame at its place), the judged walk's frame at its place, and the judged walk's own patches."""
    from export.changes_view import moved_from_here, walk_labels

    landmark_map = build.landmark_map
    lm = next(x for x in landmark_map.landmarks if x.landmark_id == change.landmark_id)
    judged_ids = {w.walk_id for w in view.judged}
    earlier_ids = {w.walk_id for w in view.earlier}
    walk_of = {k.keyframe_id: k.walk_id for k in landmark_map.keyframes}
    names = {k.keyframe_id: k.name for k in landmark_map.keyframes}
    patches = sorted(patches_by_landmark(landmark_map).get(lm.landmark_id, []), key=lambda p: -p.num_merged)

    def patch_images(walk_ids: set[int]) -> str:
        chosen = [p for p in patches if walk_of.get(p.keyframe_id) in walk_ids][:MAX_PATCHES_SHOWN]
        return "".join(f'<img src="{data_uri(p.png)}" alt="patch {p.patch_id}" title="{esc(names.get(p.keyframe_id))}">'
                       for p in chosen)

    judged, earlier = walk_labels(view.judged), walk_labels(view.earlier)
    earlier_cell = patch_images(earlier_ids) or place_html(build, lm, earlier_ids)
    cells = [f"<td><b>{esc(earlier)}</b> (earlier)<br>{earlier_cell}</td>",
             f"<td><b>{esc(judged)}</b> at its place<br>{place_html(build, lm, judged_ids)}</td>"]
    own = patch_images(judged_ids)
    if own:
        cells.append(f"<td><b>{esc(judged)}</b>'s patches<br>{own}</td>")
    unit = "m" if landmark_map.units == "metres" else "units"
    moved = ""
    if change.displacement is not None:
        direction = "to" if moved_from_here(change) else "from"
        moved = f", moved {float(np.linalg.norm(change.displacement)):.2f} {unit} {direction} #{change.partner_id}"
    colour = CHANGE_COLOURS.get(change.status, "#777")
    return (f'<div class="landmark"><b>#{lm.landmark_id}</b> <span class="kind" style="background:{colour}">'
            f"{esc(change.status)}</span> {esc(lm.kind)} {esc(lm.colour_name)}, {lm.size:.2f} {unit}{esc(moved)}; "
            f"{esc(judged)}: found in {change.found} of {change.expected} frames that looked, earlier: "
            f"{change.earlier_found} of {change.earlier_expected}<table><tr>{''.join(cells)}</tr></table></div>")


def place_html(build: BuildFolder, lm, walk_ids: set[int]) -> str:
    """A crop of the frame of ``walk_ids`` that looks at the landmark's place most like its views, or why none."""
    from export.changes_view import best_frame, frame_file, place_crop, read_frame, walk_image_dirs

    landmark_map = build.landmark_map
    keyframe = best_frame(landmark_map, lm, walk_ids)
    if keyframe is None:
        return esc("(no frame of this walk looks at its place)")
    label = next((w.label for w in landmark_map.walks_or_implicit() if w.walk_id == keyframe.walk_id), "")
    if len(landmark_map.walks_or_implicit()) < 2:
        label = ""
    path = frame_file(walk_image_dirs(build.folder, build.manifest), keyframe.name, label)
    camera = next(c for c in landmark_map.cameras if c.camera_id == keyframe.camera_id)  # the map checked that
    image = read_frame(path, camera) if path is not None else None
    jpeg = place_crop(image, lm, keyframe, camera) if image is not None else None
    if jpeg is None:
        why = ("not found where the build read it" if path is None else
               f"{path} is not a readable {camera.width}x{camera.height} image" if image is None else
               "its place is outside the frame")
        return esc(f"({keyframe.name}: {why})")
    return (f'<img src="data:image/jpeg;base64,{base64.b64encode(jpeg).decode("ascii")}" '
            f'alt="{esc(keyframe.name)} at landmark {lm.landmark_id}" title="{esc(keyframe.name)}">')


def changes_topdown_png(build: BuildFolder, view) -> bytes:
    """Every walk's path (the judged walk black) and every landmark's outline coloured by its status, moved ones
    with an arrow from the old place to the new, over the SfM points."""
    landmark_map = build.landmark_map
    judged_ids = {w.walk_id for w in view.judged}
    keyframes = sorted(landmark_map.keyframes, key=lambda k: (k.walk_id, k.index))
    poses = np.array([k.world_from_cam for k in keyframes])
    plane, origin = ground_plane(poses), poses[:, :3, 3].mean(0)

    def to_plane(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - origin) @ plane

    figure = new_figure(9, 7)
    axis = figure.add_subplot(1, 1, 1)
    extents = [to_plane(poses[:, :3, 3])]
    if len(build.points_xyz):
        chosen = np.random.default_rng(0).permutation(len(build.points_xyz))[:MAX_BACKGROUND_POINTS // 2]
        background = to_plane(build.points_xyz[chosen])
        axis.scatter(background[:, 0], background[:, 1], s=0.3, c="0.85", linewidths=0, rasterized=True)
        extents.append(np.percentile(background, [2, 98], axis=0))
    centres_of: dict[int, list[np.ndarray]] = {}  # walk id -> its camera centres (once over the keyframes)
    for k in keyframes:
        centres_of.setdefault(k.walk_id, []).append(k.world_from_cam[:3, 3])
    for walk in view.walks:
        if walk.walk_id in centres_of:  # a walk without frames in the map has no path to draw
            path = to_plane(np.array(centres_of[walk.walk_id]))
            judged = walk.walk_id in judged_ids
            axis.plot(path[:, 0], path[:, 1], "-", color="black" if judged else "0.55", lw=1.4 if judged else 1.0,
                      label=f"walk {walk.label}" + (" (judged)" if judged else ""))
    status_of = {c.landmark_id: c for c in view.changes}
    counts = view.summary()
    outlines, colours = [], []
    for lm in landmark_map.objects:
        change = status_of.get(lm.landmark_id)
        status = change.status if change is not None else CHANGE_STABLE
        colour = CHANGE_COLOURS.get(status, "#777")
        outlines.append(box_footprint(lm.center, lm.axes, lm.extent, to_plane))
        colours.append(colour)
        if status != CHANGE_STABLE:
            centre = to_plane(lm.center)[0]
            axis.text(centre[0], centre[1], str(lm.landmark_id), fontsize=8, ha="center", va="center", weight="bold",
                      color=colour)
        if change is not None and change.displacement is not None and change.earlier_found > 0:
            start, end = to_plane(lm.center)[0], to_plane(lm.center + change.displacement)[0]
            axis.annotate("", xy=tuple(end), xytext=tuple(start),
                          arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.6})
    if outlines:
        axis.add_collection(PolyCollection(outlines, facecolors=colours, edgecolors=colours, alpha=0.35,
                                           linewidths=1.2))
        extents += outlines
    for status in CHANGE_STATUSES:
        axis.plot([], [], "s", color=CHANGE_COLOURS[status], label=f"{status} ({counts.get(status, 0)})")
    fit_to_extents(figure, axis, extents)
    unit = "m" if landmark_map.units == "metres" else "SfM units"
    axis.set_xlabel(f"along the walks' main direction ({unit})")
    axis.set_ylabel(f"across ({unit})")
    axis.legend(loc="best", fontsize=8, markerscale=1.2)
    figure.tight_layout()
    return figure_png(figure)


def landmark_row_html(lm, patches: list[Patch], keyframe_names: dict[int, str], unit: str) -> str:
    colour = kind_hex(lm.kind)
    images = "".join(
        f'<img src="{data_uri(p.png)}" alt="patch {p.patch_id}" '
        f'title="patch {p.patch_id} from {esc(keyframe_names.get(p.keyframe_id, p.keyframe_id))}, '
        f'stands for {p.num_merged} view(s)">' for p in patches)
    return (f'<div class="landmark"><b>#{lm.landmark_id}</b> <span class="kind" style="background:{colour}">'
            f"{esc(lm.kind)}</span> {esc(lm.colour_name)}, {lm.size:.2f} {unit}, {lm.num_views} views from "
            f"{len(lm.keyframe_ids)} keyframes, {len(lm.point_ids)} points<br>"
            f"{images or esc('(no patch stored)')}</div>")


def timing_section(build: BuildFolder) -> str:
    seconds = {k: v for k, v in (build.manifest.get("seconds") or {}).items() if isinstance(v, (int, float))}
    stages = {k: float(v) for k, v in seconds.items() if k != "total"}
    if not stages:
        return section_html("time", "Time per stage", note_html("The manifest records no stage times."))
    total = float(seconds.get("total", sum(stages.values())))
    rows = [[k.replace("_", " "), f"{v:.2f}", f"{100 * v / total:.1f} %" if total > 0 else "-"]
            for k, v in stages.items()]
    rows.append(["total (wall clock)", f"{total:.2f}", "100 %"])
    mapping = (build.manifest.get("sfm") or {}).get("seconds") or {}
    detail = "".join(f"<li>{esc(k.replace('_', ' '))}: {v:.1f} s (inside mapping)</li>" for k, v in mapping.items()
                     if isinstance(v, (int, float)))
    body = (figure_html(seconds_png(stages), "seconds per stage", "Seconds per stage, in pipeline order.")
            + table_html(["stage", "seconds", "share of total"], rows) + (f"<ul>{detail}</ul>" if detail else ""))
    return section_html("time", "Time per stage", body)


def detector_section(build: BuildFolder) -> str:
    stats = build.manifest.get("detection") or {}
    rows = []
    for key, label, fmt in (("frames", "frames", "{:d}"), ("detection_frames", "detection frames (FAST)", "{:d}"),
                            ("boxes", "boxes", "{:d}"), ("mean_boxes_per_frame", "mean boxes per frame", "{:.2f}"),
                            ("mean_points_per_frame", "mean tracked points per frame", "{:.0f}"),
                            ("frames_per_second", "detector speed (frames/s)", "{:.0f}")):
        if isinstance(stats.get(key), (int, float)):
            rows.append([label, fmt.format(stats[key])])
    if isinstance(stats.get("repeatability"), (int, float)):
        rows.append(["repeatability", f"{100 * stats['repeatability']:.1f} %"])
        rows.append([f"boxes found again on the next detection frame (IoU >= {stats.get('repeatability_iou', '?')})",
                     f"{stats.get('repeated_boxes', '?')} of {stats.get('compared_boxes', '?')}"])
    body = table_html(["figure", "value"], rows) if rows else note_html("The manifest records no detector figures.")
    if build.detections:
        body += figure_html(detections_png(build.detections), "boxes per frame",
                            "Landmark boxes per frame (top; triangles: frames where FAST re-detects, tracking in "
                            "between) and tracked points per frame (bottom), along the walk.")
    elif build.detections is not None:
        body += note_html("detections.jsonl is empty: no frames were run through the detector.")
    return section_html("detector", "Detector", body)


def sfm_section(build: BuildFolder) -> str:
    m = build.manifest
    sfm = m.get("sfm") or {}
    registered = build.registered & set(build.frame_names)
    counts = m.get("counts") or {}
    figures = [["registered frames", f"{len(registered)} of {len(build.frame_names)}"],
               ["longest unregistered run", counts.get("longest_unregistered_run", "?")],
               ["3-D points", sfm.get("num_points", "?")],
               ["mean track length", f"{sfm['mean_track_length']:.2f}"
                if isinstance(sfm.get("mean_track_length"), (int, float)) else "?"],
               ["mean reprojection error", f"{sfm['mean_reprojection_error_px']:.3f} px"
                if isinstance(sfm.get("mean_reprojection_error_px"), (int, float)) else "?"]]
    figures += [[k.replace("_", " "), v] for k, v in (sfm.get("counts") or {}).items()]
    body = table_html(["figure", "value"], figures)
    if build.frame_names:
        body += figure_html(registration_png(build), "registered frames along the recording",
                            "Registered (green) and unregistered (red) frames along the recording; below, the span "
                            "of each SfM fragment before merging.")
    body += fallback_html(sfm) + fragments_html(sfm) + unregistered_html(build) + alignment_html(m)
    return section_html("sfm", "SfM diagnostics", body)


def fragments_html(sfm: dict) -> str:
    fragments, bridges = sfm.get("fragments", []), sfm.get("bridges", [])
    if not fragments:
        return ""
    rows = [[k, f.get("first", "?"), f.get("last", "?"), f.get("frames", "?"), f.get("points", "?"),
             " + ".join(f.get("initial_pair", []))] for k, f in enumerate(fragments)]
    html_text = "<h3>Fragments</h3>" + table_html(["#", "first", "last", "frames", "points", "initial pair"], rows)
    if bridges:
        html_text += table_html(["fragment", "joined to", "inliers"],
                                [[b.get("fragment", "?"), b.get("joined_to") or "not bridged (frames unregistered)",
                                  b.get("inliers", "?")] for b in bridges])
    elif len(fragments) == 1:
        html_text += ok_html("One fragment: incremental mapping held the whole walk, no bridging needed.")
    return html_text


def unregistered_html(build: BuildFolder) -> str:
    """Unregistered frames as runs along the recording, each with its reason and the numbers behind it."""
    details = {u["name"]: u for u in (build.manifest.get("sfm") or {}).get("unregistered", []) if "name" in u}
    registered = build.registered
    missing = [i for i, n in enumerate(build.frame_names) if n not in registered]
    if not missing:
        return "<h3>Unregistered frames</h3>" + ok_html("Every frame registered: no gaps in the map.")
    rows = []
    for run in recording_runs(missing):
        for reason, part in split_by_reason(run, build.frame_names, details):
            records = [details.get(build.frame_names[i], {}) for i in part]
            numbers = [r for r in records if r]
            first, last = build.frame_names[part[0]], build.frame_names[part[-1]]
            rows.append([first if first == last else f"{first} .. {last}", len(part), reason,
                         value_range([r.get("features") for r in numbers]),
                         value_range([r.get("verified_pairs") for r in numbers]),
                         value_range([r.get("best_inliers") for r in numbers])])
    return ("<h3>Unregistered frames</h3>"
            + table_html(["frames", "count", "why", "features", "verified pairs", "best inliers"], rows))


def split_by_reason(run: list[int], names: list[str], details: dict[str, dict]) -> list[tuple[str, list[int]]]:
    parts: list[tuple[str, list[int]]] = []
    for i in run:
        reason = details.get(names[i], {}).get("reason", "not in the model (no reason recorded)")
        if parts and parts[-1][0] == reason:
            parts[-1][1].append(i)
        else:
            parts.append((reason, [i]))
    return parts


def value_range(values: list[object]) -> str:
    numbers = [v for v in values if isinstance(v, (int, float))]
    if not numbers:
        return "-"
    low, high = min(numbers), max(numbers)
    return f"{low:g}" if low == high else f"{low:g}-{high:g}"


def alignment_html(manifest: dict) -> str:
    alignment = manifest.get("alignment")
    if not alignment:
        return "<h3>Alignment</h3>" + note_html("Not aligned: built without --align-to, so the map is in unscaled "
                                                  "SfM units and its own frame.")
    rows = [["pose priors", Path(str(alignment.get("source", "?"))).name],
            ["frames used / rejected", f"{alignment.get('frames_used', '?')} / {alignment.get('frames_rejected', '?')}"],
            ["scale (priors / SfM)", f"{alignment.get('scale', float('nan')):.4f}"],
            ["residual RMSE", f"{alignment.get('residual_rmse', float('nan')):.3f} m"],
            ["residual max", f"{alignment.get('residual_max', float('nan')):.3f} m"]]
    return "<h3>Alignment</h3>" + table_html(["figure", "value"], rows)


def mapfile_section(build: BuildFolder) -> str:
    title = "The map file"
    summary = build.map_summary
    if summary is None:
        return section_html("mapfile", title, note_html("No map file (map.lmap) in this build."))
    kinds = ", ".join(f"{n} {k}" for k, n in sorted(summary.landmarks_by_kind.items())) or "none"
    edges = ", ".join(f"{n} {k}" for k, n in sorted(summary.edges_by_kind.items())) or "none"
    rows = [["format", f"{summary.format} {summary.schema_version} (tool {summary.tool_version})"],
            ["units", summary.units], ["bytes", f"{summary.bytes} ({format_bytes(summary.bytes)})"],
            ["landmarks", f"{summary.n_landmarks} ({kinds})"], ["keyframes", summary.n_keyframes],
            ["views", summary.n_views], ["points (with SIFT descriptors)", summary.n_points],
            ["patches (PNG)", summary.n_patches], ["edges", f"{summary.n_edges} ({edges})"]]
    sizes = {"map.lmap": summary.bytes, "sparse/ (COLMAP model)": folder_bytes(build.folder / "sparse"),
             "database.db (COLMAP)": folder_bytes(build_output(build.folder, build.manifest, "database"))}
    sizes = {k: v for k, v in sizes.items() if v > 0}
    body = table_html(["figure", "value"], rows)
    if len(sizes) > 1:
        share = summary.bytes / (sum(sizes.values()) - summary.bytes)
        body += figure_html(sizes_png(sizes), "map file size against the SfM model",
                            f"map.lmap is {100 * share:.1f} % of the COLMAP model + database it was made from.")
    if summary.bytes_by_table:
        body += "<h3>Bytes by table</h3>" + table_html(
            ["table", "bytes", "share"], [[t, format_bytes(n), f"{100 * n / summary.bytes:.1f} %"]
                                          for t, n in summary.bytes_by_table.items()])
    return section_html("mapfile", title, body)


def occupancy_section(build: BuildFolder) -> str:
    """The build's occupancy grid (occupancy.pgm, the Nav2 / map_server grid on the floor) and its shares."""
    from export.errors import MapFileError
    from export.occupancy import FREE, OCCUPIED, free_components, preview_png, read_pgm

    title = "Occupancy grid"
    path = build.folder / "occupancy.pgm"
    if not path.is_file():
        why = ("the map has no ground landmark" if build.landmark_map is not None and build.landmark_map.ground is None
               else "the map is unscaled or the build predates it" if build.landmark_map is not None
               else "no map file")
        return section_html("occupancy", title, note_html(f"No occupancy.pgm in this build ({why}); "
                                                          "`lmap export MAP --format occupancy` writes one."))
    try:
        image = read_pgm(path)
    except (MapFileError, OSError) as error:
        return section_html("occupancy", title, note_html(f"occupancy.pgm cannot be read: {error}"))
    total = image.size or 1
    free, occupied = np.count_nonzero(image == FREE) / total, np.count_nonzero(image == OCCUPIED) / total
    regions, largest = free_components(image)
    rows = [["cells", f"{image.shape[1]} x {image.shape[0]}"], ["free", f"{100 * free:.1f} %"],
            ["occupied", f"{100 * occupied:.1f} %"], ["unknown", f"{100 * (1 - free - occupied):.1f} %"],
            ["free regions (8-connected)", f"{regions}, the largest holds {100 * largest:.1f} % of the free cells"]]
    scale = max(1, min(4, 600 // max(image.shape)))
    body = table_html(["figure", "value"], rows) + figure_html(
        preview_png(image, scale), "occupancy grid",
        "occupancy.pgm + occupancy.yaml (ROS map_server / Nav2): free white, occupied black, unknown grey; on the "
        "ground landmark's plane, obstacles are map points in the robot's height band (see occupancy.yaml).")
    return section_html("occupancy", title, body)


# ----------------------------------------------------------------------------------------- a failed build

def figures_text(figures: object) -> str:
    """A stage's figures as "name value, ..." (what the failed build's manifest records per stage)."""
    if not isinstance(figures, dict) or not figures:
        return "-"
    return ", ".join(f"{str(k).replace('_', ' ')} {v}" for k, v in figures.items())


def failure_section(build: BuildFolder) -> str:
    """Why a build stopped (a staging folder's ``manifest.json`` with ``"status": "failed"``)."""
    failure = build.manifest.get("failure") if isinstance(build.manifest.get("failure"), dict) else {}
    diagnosis = (build.manifest.get("sfm") or {}).get("initialisation") or {}
    if build.manifest.get("status") == "running":
        running = [s.get("stage") for s in build.manifest.get("stages") or [] if isinstance(s, dict) and s.get("running")]
        where = f'in stage "{esc(str(running[-1]).replace("_", " "))}"' if running else "between stages"
        body = (f'<p class="fail"><b>This build has not finished: it was {where} when it last wrote its progress.'
                "</b> If no lmap build is running into this output, it was killed (its logs are in logs/).</p>")
    else:
        body = (f'<p class="fail"><b>This build did not finish: it stopped in stage '
                f'"{esc(str(failure.get("stage", "?")).replace("_", " "))}"</b> ({esc(failure.get("error", "error"))}). '
                f'{esc(failure.get("message", "No reason was recorded."))}</p>')
    advice = diagnosis.get("advice") if isinstance(diagnosis.get("advice"), list) else []
    if advice:
        body += "<h3>To record it again</h3><ul>" + "".join(f"<li>{esc(a)}</li>" for a in advice) + "</ul>"
    present = [[path.relative_to(build.folder).as_posix(), format_bytes(folder_bytes(path))] for path in
               [build_output(build.folder, build.manifest, key) for key in ("database", "logs", "detections", "frames")]
               if path.exists()]
    if present:
        body += "<h3>What this folder holds</h3>" + table_html(["file", "size"], present)
    body += note_html(f"{build.folder.name} is the build's staging folder: nothing was published. `lmap report "
                      f"{build.folder.name}` writes this page again; the next `lmap build` into the same output "
                      "reuses its finished steps (--fresh: none) and replaces the rest.")
    title = "Build not finished" if build.manifest.get("status") == "running" else "Build failed"
    return section_html("failure", title, body)


def stages_section(build: BuildFolder) -> str:
    stages = [s for s in build.manifest.get("stages") or [] if isinstance(s, dict)]
    ran = {s.get("stage") for s in stages}
    rows = [[str(s.get("stage", "?")).replace("_", " "),
             "stopped here" if s.get("failed") else "running" if s.get("running") else
             "reused" if s.get("status") == "reused" else "done",  # reused: an earlier run's output (mapper.steps)
             f"{s['seconds']:.2f}" if isinstance(s.get("seconds"), (int, float)) else "-",
             figures_text(s.get("figures"))] for s in stages]
    rows += [[str(name).replace("_", " "), "not run", "-", "-"] for name in build.manifest.get("planned_stages") or []
             if name not in ran]
    if not rows:
        return section_html("stages", "Stages", note_html("The manifest records no stages."))
    return section_html("stages", "Stages", table_html(["stage", "status", "seconds", "figures"], rows))


def initialisation_section(build: BuildFolder) -> str:
    """The initial-pair search that found nothing: the limits, the closest pairs, pycolmap's relaxed attempt."""
    diagnosis = (build.manifest.get("sfm") or {}).get("initialisation")
    if not isinstance(diagnosis, dict):
        return ""
    limits = diagnosis.get("limits") or {}
    rows = [["frames", diagnosis.get("frames", "?")], ["median SIFT features per frame", diagnosis.get("median_features", "?")],
            ["verified pairs", diagnosis.get("verified_pairs", "?")],
            ["pairs of general geometry (neither planar nor a pure rotation)", diagnosis.get("general_pairs", "?")],
            ["an initial pair needs", f"{limits.get('min_inliers', '?')} inliers, general geometry, a triangulation "
                                      f"angle of {limits.get('min_angle_deg', '?')} deg"]]
    body = table_html(["figure", "value"], rows)
    candidates = [c for c in diagnosis.get("candidates") or [] if isinstance(c, dict)]
    if candidates:
        body += "<h3>The pairs closest to starting it</h3>" + table_html(
            ["pair", "inliers", "geometry", "triangulation angle"],
            [[" - ".join(map(str, c.get("pair") or [])), c.get("inliers", "?"), c.get("geometry", "?"),
              f"{c['angle_deg']:.2f} deg" if isinstance(c.get("angle_deg"), (int, float))
              else "not measured (lmap measures general pairs only)"]
             for c in candidates])
    if diagnosis.get("fallback"):
        body += note_html(str(diagnosis["fallback"]))
    return section_html("initialisation", "Why no reconstruction could start", body)


def fallback_html(sfm: dict) -> str:
    """A finished build whose map was started by pycolmap's relaxed initialisation: the warning it printed."""
    fallback = sfm.get("fallback")
    if not isinstance(fallback, dict):
        return ""
    return "<h3>Weak start</h3>" + f'<p class="fail">{esc(fallback.get("message", "started on weak geometry"))}</p>'


def footer_html(build: BuildFolder) -> str:
    versions = build.manifest.get("versions") or {}
    listed = ", ".join(f"{k} {v}" for k, v in versions.items()) or "not recorded"
    options = json.dumps(build.manifest.get("options") or {}, indent=2)
    return (f'<section id="versions"><h2>Versions and options</h2><p>{esc(listed)}</p>'
            f"<details><summary>build options</summary><pre>{esc(options)}</pre></details>"
            f'<p class="sub">Report written {esc(time.strftime("%Y-%m-%d %H:%M"))} by export.report; '
            "regenerate with <code>lmap report OUT</code>.</p></section>")


def render_report(build: BuildFolder) -> str:
    if build.manifest.get("status") in ("failed", "running"):  # a staging folder: what ran, and why it stopped
        sections = [header_html(build), failure_section(build), stages_section(build), initialisation_section(build),
                    timing_section(build), footer_html(build)]
    else:
        sections = [header_html(build), glance_html(build), walks_section(build), changes_section(build),
                    topdown_section(build),
                    gallery_section(build),
                    timing_section(build), detector_section(build), sfm_section(build), mapfile_section(build),
                    occupancy_section(build), footer_html(build)]
    title = f"lmap build report: {short_source((build.manifest.get('input') or {}).get('source', ''))}"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body><main>\n"
            + "\n".join(sections) + "\n</main></body></html>\n")


def write_report(out_dir: str | os.PathLike, manifest: dict | None = None) -> Path:
    """Write ``out_dir/report.html`` (atomically) from the build's files and return its path.

    ``manifest``: the build's manifest dict, for a build that has not written ``manifest.json`` yet (the staging
    folder, before publishing); None reads ``out_dir/manifest.json``. Raises NotABuildError (a MapFileError) when
    the folder is not a build or a file in it is damaged.
    """
    folder = Path(out_dir)
    if not folder.is_dir():
        raise NotABuildError(f"{folder} is not a folder: give the output folder of `lmap build -o OUT`")
    page = render_report(load_build(folder, manifest))
    path = folder / REPORT_FILE
    write_text_atomic(path, page)
    return path
