"""A synthetic long walk for the benchmarks (issue 13, deliverable 7): a rendered indoor loop walked twice.

    .venv/bin/python benchmarks/synth_walk.py --frames 300 --out /tmp/walk300 --seed 0
    .venv/bin/lmap build /tmp/walk300/images --calibration /tmp/walk300/K.txt --align-to /tmp/walk300/poses.txt -o OUT

writes ``OUT_DIR/images/00000.jpg ...`` (540x360 JPEG), ``OUT_DIR/K.txt`` (3x3, OpenCV pixel convention) and
``OUT_DIR/poses.txt`` (``NAME`` + 16 numbers, row-major world_from_cam, metres; world x and z horizontal, y down,
the camera 1.5 m above the floor at y = 0). Same frames, options and seed = the same bytes.

The site: an open-plan floor of thin partition walls. A random tree grown on a coarse grid is the partitions'
plan; the corridor is the loop around that tree on a grid twice as fine (one cell per corridor width), so it is
always one simple closed loop, with U-turns at the partitions' ends and 90 degree turns at their joints and at
the outer walls. Every wall face, floor cell and ceiling cell has its own procedural texture (1/f^alpha colour
noise, posters and frames with their own noise and gradients, text-like glyph strokes, plank floors): natural
image statistics, no copyrighted photo, and no two places alike, so SIFT matches and retrieval can tell them
apart. Except where a real building is hard too: runs of 2-4 cells (``plain_share`` 15 % of the loop) have
plain painted walls (a skirting board, a switch: a few dozen SIFT features on a wall), and ``repeat_share``
10 % of the cells one wallpaper panel tiled over every wall of the cell (lockers, panelling: the same features
again and again, within a wall and from wall to wall), each cell its own panel, spread along the loop, never
two side by side. Both shares are exact cell counts (rounded) at every length (``wall_styles``).

The walk: two laps along the loop, swaying sideways, looking around (yaw) and down (pitch), with hand-held
jitter, quick glances to one side (``glance_deg`` 30 degrees and back over 2.5 m, about every 10 m) and a pace
that varies +-30 % (steps of 0.07-0.13 m). Lap 2 has its own phases of all of that, runs ``lap_offset`` 0.3 m
to the side of lap 1's line and 6 cm lower, so it revisits lap 1's places from near but different
viewpoints: a map must close the loop (match lap 2 against lap 1) to stay one consistent model.

The camera (``FrameLook``, per frame): lap 2 is under dimmer, warmer light (``lap_gain`` 0.7, a colour cast);
auto exposure makes up half of the loss with a longer shutter, so lap 2 blurs more, and half with gain, so it
is noisier; it also hunts, +-12 % brightness along the path. Motion blur is the image motion (a few points
2.5 m ahead, between the frame's neighbours of the same lap) over the shutter time (``exposure_time`` 0.2 of
the frame interval): a few pixels walking straight, 10-18 px in turns and glances. Then vignetting, read noise
and signal-dependent shot noise per colour channel (seeded per frame), JPEG at quality 88. The poses are exact
(the blur is centred on them); only the images are degraded.

Scaling (chosen so that per-frame difficulty is the same at 300, 1,000 and 3,000 frames): the step between
frames is fixed (``step``, 0.10 m; hololens-000 has ~0.08 m) and so are the motion's amplitudes and wavelengths
(in metres of path), the corridor width and the texture density; the loop grows with N instead: the tree gets
as many nodes as make two laps of the loop N frames, so the number of turns per metre stays the same too. The
corridor width is then scaled (at most ~15 % at 300 frames, ~2 % at 3,000) so that the loop is exactly
``N / 2 * step`` long (below ~280 frames the smallest loop, ~14 m around one partition, is kept and the step
grows instead). Frame overlap, turn rate and texture scale per frame are thus constant; only the number
of distinct places grows, which is what a long-walk benchmark must load the mapper with.

Rendering: each tile (a quarter of a wall face or of a floor / ceiling cell) is drawn with OpenCV's
``warpPerspective`` of its texture (a mip level chosen by its distance, against aliasing) into its bounding box,
clipped to the near plane, with a z-buffer of inverse depth (linear in pixels over a plane), nearest tiles
first so that hidden ones are skipped after one comparison. ``tests/scenes.py``'s renderer draws a convex box
(no occlusion, tiles crossing the camera plane dropped); a walk around partitions needs both, so it is not
reused. Speed is printed by the CLI (frames/s).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from export.posefile import format_pose_lines  # noqa: E402

DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # grid steps in (x, z)
GLYPHS = "ABCDEFGHJKLMNPQRSTUVWXYZabdefghkmnpqrstuwy0123456789#%&@+=?"
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX,
         cv2.FONT_HERSHEY_PLAIN)


@dataclass(kw_only=True)
class WalkOptions:
    step: float = 0.10  # metres between frames along the loop: fixed for every N, so per-frame motion is too
    corridor: float = 2.0  # nominal corridor width (one fine grid cell), scaled a little so N frames = 2 laps
    room_height: float = 2.5  # floor to ceiling; the camera sits eye_height above the floor
    eye_height: float = 1.5  # a hand-held / head-mounted camera
    width: int = 540  # image size of hololens-000, the walk it stands in for
    height: int = 360
    focal: float = 495.0  # pixels (hololens-000: 495.6): ~57 degrees horizontal field of view
    texels_per_metre: int = 256  # texture density: about the image's own at 2 m, so detail survives near walls
    sway: float = 0.20  # metres of sideways sway around the centre line (walls are corridor / 2 away)
    sway_wavelength: float = 6.0  # metres of path per sway period
    yaw_deg: float = 15.0  # looking around: amplitude of the gaze's yaw about the walking direction
    yaw_wavelength: float = 4.5  # metres of path per yaw period
    pitch_deg: float = 8.0  # looking down at the floor on average (the floor stays in view)
    pitch_swing_deg: float = 4.0  # amplitude of the pitch's swing
    pitch_wavelength: float = 7.0
    jitter_deg: float = 0.3  # hand-held rotation noise per frame (seeded)
    jitter_m: float = 0.005  # hand-held position noise per frame
    lap_offset: float = 0.30  # metres between the two laps' centre lines (lap 1 right of the middle, lap 2 left)
    lap_eye_drop: float = 0.06  # lap 2's camera this much lower (another way of holding it)
    pace_swing: float = 0.3  # walking speed varies +-30 % along a lap (steps of 0.07-0.13 m), other phase per lap
    pace_wavelength: float = 12.0  # metres of path per pace period
    glance_every: float = 10.0  # metres of path between quick looks to one side, on average (seeded)
    glance_deg: float = 30.0  # a glance's largest yaw (0.6-1x of it, either side): ~4 degrees per frame at its peak
    glance_length: float = 2.5  # metres of path a glance takes, there and back
    plain_share: float = 0.15  # share of loop cells whose walls are plain paint (runs of 2-4 cells): few features
    repeat_share: float = 0.10  # share of loop cells whose walls repeat a wallpaper panel (single cells, spread)
    exposure_time: float = 0.2  # shutter open for this share of the frame interval at full light: motion blur
    lap_gain: tuple[float, float] = (1.0, 0.7)  # scene brightness per lap: lap 2 under dimmer, warmer light ...
    lap_cast: tuple[tuple[float, float, float], ...] = ((1.0, 1.0, 1.0), (0.86, 0.96, 1.06))  # ... (BGR gains)
    exposure_swing: float = 0.12  # auto exposure hunting: +-12 % brightness along the path
    exposure_wavelength: float = 9.0  # metres of path per exposure period
    noise_sigma: float = 2.0  # read noise (grey levels) at full light, raised as the gain drops (seeded per frame)
    shot_noise: float = 0.06  # signal-dependent noise: variance in grey levels per grey level of signal
    vignetting: float = 0.25  # brightness lost at the image corners
    jpeg_quality: int = 88  # a phone's or a headset's video frames: visible block artefacts on flat walls
    max_distance: float = 30.0  # tiles farther than this are not drawn (never visible at this size of rooms)
    cache_tiles: int = 1500  # texture tiles kept in memory; others are regenerated from their own seed


@dataclass
class Tile:
    face: int  # the face (wall side, floor or ceiling cell) the tile cuts its texture from
    part: tuple[int, int]  # which quarter of the face
    kind: str  # "wall", "plain" (plain paint), "repeat" (one wallpaper panel repeated), "floor", "ceiling"
    corners: np.ndarray  # (4, 3) world: origin, +u, +u+v, +v (texture pixel (0, 0) at the origin)
    normal: np.ndarray  # the side it is seen from
    texture: int = -1  # the texture's id (its seed and cache key): the face's own, or a repeated panel's


@dataclass
class Site:
    cells: list[tuple[int, int]]  # the loop's fine grid cells in walking order
    cell_size: float  # metres (the corridor width)
    tiles: list[Tile] = field(default_factory=list)
    nodes: int = 0  # nodes of the partition tree
    styles: list[str] = field(default_factory=list)  # per loop cell: its walls' "wall", "plain" or "repeat"


# ---------------------------------------------------------------- the plan


def grow_tree(rng: np.random.Generator, num_nodes: int) -> tuple[list[tuple[int, int]], set]:
    """A random tree on the coarse grid: nodes in growth order and its edges (frozensets of two nodes)."""
    nodes = [(0, 0)]
    taken = {(0, 0)}
    edges: set = set()
    while len(nodes) < num_nodes:
        node = nodes[int(rng.integers(len(nodes)))]
        dx, dz = DIRECTIONS[int(rng.integers(4))]
        new = (node[0] + dx, node[1] + dz)
        if new in taken:
            continue
        nodes.append(new)
        taken.add(new)
        edges.add(frozenset((node, new)))
    return nodes, edges


def loop_around(nodes: list[tuple[int, int]], edges: set) -> list[tuple[int, int]]:
    """The simple cycle through every fine cell of the tree's thickened nodes (each node a 2x2 block, a tree
    edge joining two blocks): the wall-follower's walk around the tree."""
    links: dict[tuple[int, int], set] = {}

    def link(a, b):
        links.setdefault(a, set()).add(b)
        links.setdefault(b, set()).add(a)

    def unlink(a, b):
        links[a].discard(b)
        links[b].discard(a)

    for x, z in nodes:
        a, b, c, d = (2 * x, 2 * z), (2 * x + 1, 2 * z), (2 * x + 1, 2 * z + 1), (2 * x, 2 * z + 1)
        for p, q in ((a, b), (b, c), (c, d), (d, a)):
            link(p, q)
    for edge in edges:
        (x0, z0), (x1, z1) = sorted(edge)
        if x1 == x0 + 1:  # horizontal neighbours: open the right side of the left block and the left of the right
            r0, r1 = (2 * x0 + 1, 2 * z0), (2 * x0 + 1, 2 * z0 + 1)
            l0, l1 = (2 * x1, 2 * z1), (2 * x1, 2 * z1 + 1)
        else:
            r0, r1 = (2 * x0, 2 * z0 + 1), (2 * x0 + 1, 2 * z0 + 1)
            l0, l1 = (2 * x1, 2 * z1), (2 * x1 + 1, 2 * z1)
        unlink(r0, r1)
        unlink(l0, l1)
        link(r0, l0)
        link(r1, l1)
    start = min(links)
    cycle, previous, current = [start], None, start
    while True:
        following = sorted(links[current] - {previous}) if previous is not None else sorted(links[current])
        nxt = following[0]
        if nxt == start:
            break
        cycle.append(nxt)
        previous, current = current, nxt
    if len(cycle) != len(links):
        raise AssertionError(f"the loop visits {len(cycle)} of {len(links)} cells")  # construction bug
    return cycle


def path_pieces(cells: list[tuple[int, int]]) -> list[tuple]:
    """Per cell of the loop (unit cells): ("line", start, end) or ("arc", centre, angle0, angle1), radius 1/2."""
    pieces = []
    n = len(cells)
    for i, cell in enumerate(cells):
        before, after = cells[i - 1], cells[(i + 1) % n]
        d_in = np.subtract(cell, before)
        d_out = np.subtract(after, cell)
        centre = np.add(cell, 0.5)
        entry, exit_ = centre - d_in / 2, centre + d_out / 2
        if np.array_equal(d_in, d_out):
            pieces.append(("line", entry, exit_))
        else:
            pivot = centre - d_in / 2 + d_out / 2
            a0 = math.atan2(*(entry - pivot)[::-1])
            a1 = math.atan2(*(exit_ - pivot)[::-1])
            delta = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi  # a quarter turn, either way
            pieces.append(("arc", pivot, a0, a0 + delta))
    return pieces


def piece_length(piece) -> float:
    return 1.0 if piece[0] == "line" else abs(piece[3] - piece[2]) * 0.5


def unit_loop_length(cells) -> float:
    return sum(piece_length(p) for p in path_pieces(cells))


def plan_site(num_frames: int, options: WalkOptions, seed: int) -> Site:
    """The loop whose length (two laps) is closest to ``num_frames`` steps, its cell size fitted exactly."""
    target = num_frames / 2 * options.step
    best = None
    for num_nodes in range(2, 10_000):
        nodes, edges = grow_tree(np.random.default_rng(np.random.SeedSequence([seed, 1])), num_nodes)
        cells = loop_around(nodes, edges)
        length = unit_loop_length(cells) * options.corridor
        error = abs(math.log(length / target))
        if best is None or error < best[0]:
            best = (error, cells, length, num_nodes)
        if length > target:
            break
    _, cells, length, num_nodes = best
    # The smallest loop (around one partition) is ~14 m: below ~280 frames the rooms keep their size and the
    # step grows instead of the corridor shrinking to a doll's house.
    scale = max(target / length, 0.85)
    site = Site(cells=cells, cell_size=options.corridor * scale, nodes=num_nodes)
    site.styles = wall_styles(len(cells), options, np.random.default_rng(np.random.SeedSequence([seed, 5])))
    site.tiles = site_tiles(site, options)
    return site


def wall_styles(num_cells: int, options: WalkOptions, rng: np.random.Generator) -> list[str]:
    """Per loop cell, its walls' style: ``repeat_share`` of the cells (rounded) each with its own repeated
    wallpaper panel, spread along the loop with no two next to each other (unless the share is over half),
    ``plain_share`` of them (rounded) plain paint in runs of 2-4 cells, the rest posters and notices.

    The counts are exact for every loop length, not the expectation of a draw per cell: with a draw per cell, a
    28-cell loop (1,000 frames, seed 0) got 10 repeated cells (36 %) in two back-to-back runs of 6 and 4 cells
    that each shared one panel, 12 m of nothing but one panel, harder than the building it stands in for."""
    n = num_cells
    styles = ["wall"] * n
    num_repeat = min(n, int(math.floor(options.repeat_share * n + 0.5)))
    if num_repeat:
        position = int(rng.integers(n))
        for gap in spread_gaps(n - num_repeat, num_repeat, rng):  # ordinary cells after each repeated one
            styles[position % n] = "repeat"
            position += 1 + gap
    num_plain = min(styles.count("wall"), int(math.floor(options.plain_share * n + 0.5)))
    runs: list[int] = []
    while sum(runs) < num_plain:
        runs.append(min(int(rng.integers(2, 5)), num_plain - sum(runs)))
    if len(runs) > 1 and runs[-1] == 1:  # a lone plain cell joins a shorter run (or stays alone if none is)
        shorter = [i for i, length in enumerate(runs[:-1]) if length < 4]
        if shorter:
            runs[shorter[0]] += runs.pop()
    for length in runs:
        place_run(styles, length, "plain", rng)
    return styles


def spread_gaps(total: int, parts: int, rng: np.random.Generator) -> list[int]:
    """``parts`` gaps summing to ``total``. Each at least 1 when ``total >= parts``, the rest shared in proportion
    to weights drawn in 0.5-1.5 (seeded): the spacing varies without clumping. With fewer gaps to give than parts,
    gaps of 0 and 1 as even as can be (runs of repeated cells differ by at most one cell)."""
    if total < parts:
        return [(i + 1) * total // parts - i * total // parts for i in range(parts)]
    weights = rng.uniform(0.5, 1.5, parts)
    shares = weights / weights.sum() * (total - parts)
    gaps = np.floor(shares).astype(int)
    for i in np.argsort(gaps - shares, kind="stable")[: int(total - parts - gaps.sum())]:
        gaps[i] += 1  # largest remainders first
    return [1 + int(g) for g in gaps]


def place_run(styles: list[str], length: int, kind: str, rng: np.random.Generator) -> None:
    """Turn a random run of ``length`` ordinary cells of the loop into ``kind``: one with an ordinary cell on
    either side if there is one (runs stay apart, and off the repeated cells), else any ordinary run, else
    cell by cell."""
    n = len(styles)
    for margin in (1, 0):
        starts = [s for s in range(n) if all(styles[(s + k) % n] == "wall" for k in range(-margin, length + margin))]
        if starts and length + 2 * margin <= n:
            start = starts[int(rng.integers(len(starts)))]
            for k in range(length):
                styles[(start + k) % n] = kind
            return
    for _ in range(length):
        ordinary = [i for i in range(n) if styles[i] == "wall"]
        if ordinary:
            styles[ordinary[int(rng.integers(len(ordinary)))]] = kind


def site_tiles(site: Site, options: WalkOptions) -> list[Tile]:
    """Wall faces on every side of a loop cell that is not its neighbour along the loop, a floor and a ceiling
    cell under and over every loop cell; each cut into 2x2 tiles."""
    c = site.cell_size
    top, bottom = -(options.room_height - options.eye_height), options.eye_height
    n = len(site.cells)
    tiles: list[Tile] = []
    face = 0
    down = np.array([0.0, 1.0, 0.0])
    styles = site.styles or ["wall"] * n
    panels = 0  # one repeated panel per run of "repeat" cells
    for i, (x, z) in enumerate(site.cells):
        centre = np.array([(x + 0.5) * c, 0.0, (z + 0.5) * c])
        neighbours = {site.cells[i - 1], site.cells[(i + 1) % n]}
        if styles[i] == "repeat" and (i == 0 or styles[i - 1] != "repeat"):
            panels += 1
        for dx, dz in DIRECTIONS:
            if (x + dx, z + dz) in neighbours:
                continue
            facing = np.array([dx, 0.0, dz], float)
            right = np.array([dz, 0.0, -dx], float)  # the viewer's right when facing the wall from the cell
            origin = centre + facing * c / 2 - right * c / 2 + down * top
            face_tiles = quarter(face, styles[i], origin, right * c, down * (bottom - top), -facing)
            if styles[i] == "repeat":  # every wall of the run: the same texture (ids past any face's)
                for tile in face_tiles:
                    tile.texture = 10_000_000 + panels
            tiles += face_tiles
            face += 1
        corner = np.array([x * c, 0.0, z * c])
        tiles += quarter(face, "floor", corner + down * bottom, np.array([c, 0, 0.0]), np.array([0, 0, c]), -down)
        face += 1
        tiles += quarter(face, "ceiling", corner + down * top, np.array([c, 0, 0.0]), np.array([0, 0, c]), down)
        face += 1
    return tiles


def quarter(face: int, kind: str, origin, u, v, normal) -> list[Tile]:
    tiles = []
    for a in range(2):
        for b in range(2):
            o = origin + u * a / 2 + v * b / 2
            corners = np.array([o, o + u / 2, o + u / 2 + v / 2, o + v / 2])
            tiles.append(Tile(face=face, part=(a, b), kind=kind, corners=corners, normal=np.asarray(normal, float),
                              texture=face))
    return tiles


# ---------------------------------------------------------------- the walk


def walk_samples(site: Site, num_frames: int, options: WalkOptions, seed: int) -> list[tuple[int, float]]:
    """(lap, metres along the loop) of every frame: lap 1 then lap 2, each a whole lap at a varying pace (its
    own phase), lap 2 starting half a step behind lap 1's first frame."""
    total = unit_loop_length(site.cells) * site.cell_size
    rng = np.random.default_rng(np.random.SeedSequence([seed, 6]))
    pace_phases = rng.uniform(0, 2 * math.pi, 2)
    periods = max(1, round(total / options.pace_wavelength))  # whole periods per lap: a lap is exactly a lap
    lap_frames = [num_frames - num_frames // 2, num_frames // 2]
    samples = []
    for lap, count in enumerate(lap_frames):
        for i in range(count):
            u = (i + 0.5 * lap) / lap_frames[0]
            # s(u) = total (u + a sin(2 pi k u + phase) / (2 pi k)): speed 1 + a cos(...), never backwards
            wave = 2 * math.pi * periods
            s = total * (u + options.pace_swing * (math.sin(wave * u + pace_phases[lap]) - math.sin(pace_phases[lap]))
                         / wave)
            samples.append((lap, s))
    return samples


def glances(total: float, options: WalkOptions, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Quick looks to one side along a lap: (metres where one starts, largest yaw in radians)."""
    events, s = [], float(rng.exponential(options.glance_every))
    while s < total - options.glance_length:
        events.append((s, math.radians(options.glance_deg) * rng.uniform(0.6, 1.0) * rng.choice([-1.0, 1.0])))
        s += options.glance_length + float(rng.exponential(options.glance_every))
    return events


def walk_poses(site: Site, num_frames: int, options: WalkOptions, seed: int) -> list[np.ndarray]:
    """world_from_cam of every frame: lap 1 then lap 2, each at its own pace, sway, gaze and glances, lap 2's
    centre line ``lap_offset`` to the side of lap 1's and a little lower: it revisits lap 1's places from near
    but different viewpoints."""
    pieces = path_pieces(site.cells)
    lengths = np.array([piece_length(p) for p in pieces]) * site.cell_size
    starts = np.concatenate([[0.0], np.cumsum(lengths)])
    total = starts[-1]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    phases = rng.uniform(0, 2 * math.pi, (2, 4))
    lap_glances = [glances(total, options, np.random.default_rng(np.random.SeedSequence([seed, 7, lap])))
                   for lap in range(2)]
    poses = []
    for lap, s in walk_samples(site, num_frames, options, seed):
        point, tangent = point_on_loop(pieces, starts, site.cell_size, s % total)
        offset = options.lap_offset * (lap - 0.5)  # metres to the walker's left
        glance = sum(peak * math.sin(math.pi * (s - start) / options.glance_length) ** 2
                     for start, peak in lap_glances[lap] if start <= s < start + options.glance_length)
        poses.append(camera_pose(point, tangent, s, phases[lap], options, rng, offset=offset, extra_yaw=glance,
                                 drop=options.lap_eye_drop * lap))
    return poses


def point_on_loop(pieces, starts, cell_size, s):
    k = int(np.searchsorted(starts, s, side="right") - 1)
    k = min(k, len(pieces) - 1)
    fraction = (s - starts[k]) / (starts[k + 1] - starts[k])
    piece = pieces[k]
    if piece[0] == "line":
        start, end = piece[1], piece[2]
        point = start + (end - start) * fraction
        tangent = end - start
    else:
        pivot, a0, a1 = piece[1], piece[2], piece[3]
        angle = a0 + (a1 - a0) * fraction
        point = pivot + 0.5 * np.array([math.cos(angle), math.sin(angle)])
        tangent = np.array([-math.sin(angle), math.cos(angle)]) * np.sign(a1 - a0)
    return point * cell_size, tangent / np.linalg.norm(tangent)


def camera_pose(point, tangent, s, phases, options: WalkOptions, rng, offset: float = 0.0, extra_yaw: float = 0.0,
                drop: float = 0.0) -> np.ndarray:
    heading = math.atan2(tangent[0], tangent[1])  # yaw of the walking direction (0 = +z)
    left = np.array([-tangent[1], tangent[0]])
    sway = options.sway * math.sin(2 * math.pi * s / options.sway_wavelength + phases[0])
    x, z = point + left * (sway + offset)
    yaw = (heading + extra_yaw
           + math.radians(options.yaw_deg) * math.sin(2 * math.pi * s / options.yaw_wavelength + phases[1]))
    pitch = math.radians(options.pitch_deg + options.pitch_swing_deg
                         * math.sin(2 * math.pi * s / options.pitch_wavelength + phases[2]))
    roll = math.radians(1.5) * math.sin(2 * math.pi * s / 3.3 + phases[3])
    jitter = rng.normal(0, math.radians(options.jitter_deg), 3)
    rotation = rot_y(yaw + jitter[0]) @ rot_x(-(pitch + jitter[1])) @ rot_z(roll + jitter[2])
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = rotation
    bob = 0.03 * math.sin(2 * math.pi * s / 1.4) + drop  # a walker's bob; y points down
    world_from_cam[:3, 3] = np.array([x, bob, z]) + rng.normal(0, options.jitter_m, 3)
    return world_from_cam


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ---------------------------------------------------------------- textures


def pink_noise(rng: np.random.Generator, shape: tuple[int, int], alpha: float) -> np.ndarray:
    """Zero-mean, unit-variance noise with a ~1/f^alpha amplitude spectrum (alpha ~1: natural images), as a sum
    of octaves of white noise: octave k (noise at 1/2^k of the size, upsampled coarse to fine with cubic
    interpolation) carries the band around f_max / 2^k, weighted 2^(k (alpha - 1)) (equal energy per octave for
    alpha = 1). About 1.3 full-size resizes, unlike an FFT per field."""
    h, w = shape
    sizes = [(h, w)]
    while min(sizes[-1]) > 2:
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
    field = None
    for octave in range(len(sizes) - 1, -1, -1):
        oh, ow = sizes[octave]
        layer = rng.standard_normal((oh, ow)).astype(np.float32) * np.float32(2.0 ** (octave * (alpha - 1.0)))
        field = layer if field is None else cv2.resize(field, (ow, oh), interpolation=cv2.INTER_CUBIC) + layer
    field -= field.mean()
    return field / (field.std() + 1e-9)


def colour_field(rng, shape, base, contrast) -> np.ndarray:
    """BGR float image: a base colour, 1/f luminance and smoother 1/f^2 chroma (made at a quarter size)."""
    h, w = shape
    luminance = pink_noise(rng, shape, rng.uniform(0.9, 1.3)) * contrast
    small = (max(h // 4, 3), max(w // 4, 3))
    chroma = np.dstack([pink_noise(rng, small, 2.0) for _ in range(3)])
    chroma = cv2.resize(chroma, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h, w, 3) * (contrast * 0.35)
    return chroma + luminance[..., None] + np.array(base, np.float32)


def random_colour(rng, low=20, high=235, saturation=0.45):
    """A BGR colour of brightness in [low, high], mostly muted (paint, paper, wood), now and then vivid."""
    grey = rng.uniform(low, high)
    spread = (high - low) * (saturation if rng.random() < 0.8 else 1.0)
    return tuple(float(c) for c in np.clip(grey + rng.uniform(-0.5, 0.5, 3) * spread, low, high))


def draw_text_block(rng, image, x0, y0, x1, y1, ink):
    """Rows of random glyphs, like a notice or a poster's copy: dense corners, unique strings."""
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, image.shape[1]), min(y1, image.shape[0])
    if x1 - x0 < 12 or y1 - y0 < 8:
        return
    # OpenCV draws text on 8-bit images only: draw coverage on a mask, blend the ink with it
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    font = FONTS[int(rng.integers(len(FONTS)))]
    scale = rng.uniform(0.35, 1.1)
    thickness = int(rng.integers(1, 3))
    (_, glyph_h), _ = cv2.getTextSize("H", font, scale, thickness)
    width, height = x1 - x0, y1 - y0
    y = glyph_h + 2
    while y < height:
        x = int(rng.integers(0, 8))
        while x < width - 10:
            word = "".join(rng.choice(list(GLYPHS), int(rng.integers(2, 9))))
            (tw, _), _ = cv2.getTextSize(word, font, scale, thickness)
            if x + tw > width:
                break
            cv2.putText(mask, word, (x, y), font, scale, 255, thickness, cv2.LINE_AA)
            x += tw + int(glyph_h * rng.uniform(0.6, 1.5))
        y += int(glyph_h * rng.uniform(1.5, 2.2))
    alpha = (mask.astype(np.float32) / 255.0)[..., None]
    region = image[y0:y1, x0:x1]
    region *= 1.0 - alpha
    region += alpha * np.array(ink, np.float32)


def wall_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    image = colour_field(rng, shape, random_colour(rng, 70, 210), rng.uniform(10, 22))
    # a soft light gradient across the wall
    ramp = np.linspace(-1, 1, w)[None, :] * rng.uniform(-25, 25) + np.linspace(-1, 1, h)[:, None] * rng.uniform(-15, 15)
    image += ramp[..., None]
    area = h * w / 256.0 ** 2
    for _ in range(int(rng.poisson(1.2 * area)) + 1):  # posters, frames, boards, shelves
        bw, bh = int(rng.uniform(0.12, 0.55) * w), int(rng.uniform(0.08, 0.45) * h)
        x0, y0 = int(rng.integers(0, max(w - bw, 1))), int(rng.integers(0, max(h - bh, 1)))
        patch = colour_field(rng, (bh, bw), random_colour(rng), rng.uniform(15, 40))
        if rng.random() < 0.5:
            patch += (np.linspace(0, 1, bh)[:, None, None] * np.array(random_colour(rng, -60, 60), np.float32))
        image[y0:y0 + bh, x0:x0 + bw] = patch
        border = int(rng.integers(0, 5))
        if border:
            cv2.rectangle(image, (x0, y0), (x0 + bw - 1, y0 + bh - 1), random_colour(rng, 0, 120), border)
        if rng.random() < 0.4:
            draw_text_block(rng, image, x0 + 4, y0 + 2, x0 + bw - 4, y0 + bh - 2, random_colour(rng, 0, 90))
    for _ in range(int(rng.poisson(1.5 * area))):  # round things, marks, strokes
        colour = random_colour(rng)
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if rng.random() < 0.5:
            axes = (int(rng.integers(4, w // 8)), int(rng.integers(4, h // 8)))
            cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            end = (centre[0] + int(rng.integers(-w // 4, w // 4)), centre[1] + int(rng.integers(-h // 4, h // 4)))
            cv2.line(image, centre, end, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
    if rng.random() < 0.3:
        draw_text_block(rng, image, int(0.05 * w), int(rng.uniform(0.05, 0.6) * h), int(0.95 * w),
                        int(rng.uniform(0.7, 0.95) * h), random_colour(rng, 0, 80))
    return finish(image)


def plain_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Plain paint: a faint 1/f roughness and a light gradient, a skirting board, now and then a switch or a
    sign: the low-texture stretch where trackers and SIFT starve (the floor and ceiling still show)."""
    h, w = shape
    image = colour_field(rng, shape, random_colour(rng, 120, 225, 0.2), rng.uniform(1.5, 3.5))
    ramp = np.linspace(-1, 1, w)[None, :] * rng.uniform(-20, 20) + np.linspace(-1, 1, h)[:, None] * rng.uniform(-12, 12)
    image += ramp[..., None]
    skirting = int(rng.uniform(0.04, 0.07) * h)
    image[h - skirting:] = np.array(random_colour(rng, 40, 200, 0.2), np.float32)
    if rng.random() < 0.3:
        x0, y0 = int(rng.integers(0, max(w - w // 12, 1))), int(rng.uniform(0.35, 0.55) * h)
        cv2.rectangle(image, (x0, y0), (x0 + w // 24, y0 + h // 20), random_colour(rng, 150, 250, 0.1), -1)
    return finish(image)


def repeat_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Wallpaper: one panel (a pattern with a frame and a motif) tiled 4 x 2; every wall of the run gets this
    same texture, so those walls look alike to SIFT and to retrieval (perceptual aliasing)."""
    h, w = shape
    ph, pw = h // 2, w // 4
    panel = colour_field(rng, (ph, pw), random_colour(rng, 90, 200), rng.uniform(10, 20))
    cv2.rectangle(panel, (3, 3), (pw - 4, ph - 4), random_colour(rng, 0, 120), int(rng.integers(2, 5)))
    for _ in range(3):
        centre = (int(rng.integers(pw // 4, 3 * pw // 4)), int(rng.integers(ph // 4, 3 * ph // 4)))
        axes = (int(rng.integers(4, pw // 5)), int(rng.integers(4, ph // 5)))
        cv2.ellipse(panel, centre, axes, float(rng.uniform(0, 180)), 0, 360, random_colour(rng), -1, cv2.LINE_AA)
    image = np.tile(panel, (h // ph + 1, w // pw + 1, 1))[:h, :w]
    return finish(image)


def floor_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Planks with grain (anisotropic 1/f noise), each plank its own tone; now and then a rug."""
    h, w = shape
    base = np.array(random_colour(rng, 60, 170))
    grain = cv2.resize(pink_noise(rng, (h, max(w // 8, 8)), 1.1).astype(np.float32), (w, h))
    image = colour_field(rng, shape, base, 8) + grain[..., None] * 14
    plank = int(rng.integers(h // 10, h // 5))
    for y in range(0, h, plank):
        image[y:y + plank] += float(rng.normal(0, 14))
        cv2.line(image, (0, y), (w, y), tuple(float(c) for c in base * 0.45), 2)
        for x in rng.integers(0, w, 2):
            cv2.line(image, (int(x), y), (int(x), y + plank), tuple(float(c) for c in base * 0.5), 2)
    if rng.random() < 0.35:
        x0, y0 = int(rng.integers(0, w // 2)), int(rng.integers(0, h // 2))
        rug = colour_field(rng, (h // 2, w // 2), random_colour(rng), 30)
        for k in range(0, w // 2, int(rng.integers(8, 30))):
            cv2.line(rug, (k, 0), (k, h // 2), random_colour(rng), 3)
        image[y0:y0 + h // 2, x0:x0 + w // 2] = rug
    return finish(image)


def ceiling_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Light panels with a frame and faint stains (little texture, as ceilings have)."""
    h, w = shape
    image = colour_field(rng, shape, random_colour(rng, 185, 230), 5)
    panel = int(rng.integers(w // 4, w // 2))
    for x in range(int(rng.integers(0, panel)), w, panel):
        cv2.line(image, (x, 0), (x, h), (120, 120, 120), 3)
    for y in range(int(rng.integers(0, panel)), h, panel):
        cv2.line(image, (0, y), (w, y), (120, 120, 120), 3)
    if rng.random() < 0.5:
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.rectangle(image, centre, (centre[0] + w // 6, centre[1] + h // 10), (250, 250, 250), -1)
    return finish(image)


def finish(image: np.ndarray) -> np.ndarray:
    return np.clip(cv2.GaussianBlur(image, (0, 0), 0.7), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- rendering


class Renderer:
    """Draws the site from a camera; textures are made per face on first use, from the face's own seed."""

    def __init__(self, site: Site, options: WalkOptions, seed: int):
        self.site, self.options, self.seed = site, options, seed
        self.K = np.array([[options.focal, 0, (options.width - 1) / 2],
                           [0, options.focal, (options.height - 1) / 2], [0, 0, 1]])
        self.K_inv = np.linalg.inv(self.K)
        self.corners = np.array([t.corners for t in site.tiles])  # (T, 4, 3)
        self.normals = np.array([t.normal for t in site.tiles])
        self.centres = self.corners.mean(axis=1)
        self.cache: OrderedDict = OrderedDict()
        self.coverage = 0.0
        ys, xs = np.mgrid[0:options.height, 0:options.width].astype(np.float32)
        r2 = ((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2) / (xs.mean() ** 2 + ys.mean() ** 2)
        self.shade = (1.0 - options.vignetting * r2)[..., None].astype(np.float32)

    def face_texture(self, tile: Tile) -> list[list[np.ndarray]]:
        """The 2x2 parts of the tile's face, each a mip pyramid (level 0 = texels_per_metre)."""
        if tile.texture in self.cache:
            self.cache.move_to_end(tile.texture)
            return self.cache[tile.texture]
        u = np.linalg.norm(tile.corners[1] - tile.corners[0]) * 2
        v = np.linalg.norm(tile.corners[3] - tile.corners[0]) * 2
        density = self.options.texels_per_metre
        shape = (2 * round(v * density / 2), 2 * round(u * density / 2))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 3, tile.texture]))
        make = {"wall": wall_texture, "plain": plain_texture, "repeat": repeat_texture, "floor": floor_texture,
                "ceiling": ceiling_texture}[tile.kind]
        texture = make(rng, shape)
        h2, w2 = shape[0] // 2, shape[1] // 2
        parts = []
        for a in range(2):
            for b in range(2):
                level = texture[b * h2:(b + 1) * h2, a * w2:(a + 1) * w2].copy()
                pyramid = [level]
                while min(level.shape[:2]) > 16 and len(pyramid) < 5:
                    level = cv2.pyrDown(level)
                    pyramid.append(level)
                parts.append(pyramid)
        self.cache[tile.texture] = parts
        while len(self.cache) > max(self.options.cache_tiles // 4, 8):
            self.cache.popitem(last=False)
        return parts

    def render(self, world_from_cam: np.ndarray) -> np.ndarray:
        o = self.options
        width, height = o.width, o.height
        cam_from_world = np.linalg.inv(world_from_cam)
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        eye = world_from_cam[:3, 3]
        facing = np.einsum("ij,ij->i", self.normals, eye - self.centres) > 1e-6
        distance = np.linalg.norm(self.centres - eye, axis=1)
        candidates = np.flatnonzero(facing & (distance < o.max_distance))
        camera_corners = self.corners[candidates] @ R.T + t  # (C, 4, 3)
        in_front = camera_corners[..., 2].max(axis=1) > 0.05
        candidates, camera_corners = candidates[in_front], camera_corners[in_front]
        order = np.argsort(distance[candidates])
        image = np.zeros((height, width, 3), np.float32)
        inverse_depth = np.zeros((height, width), np.float32)
        near = 0.05
        for index in order:
            tile = self.site.tiles[candidates[index]]
            polygon = clip_near(camera_corners[index], near)
            if len(polygon) < 3:
                continue
            projected = polygon @ self.K.T
            pixels = projected[:, :2] / projected[:, 2:3]
            left = max(int(np.floor(pixels[:, 0].min())), 0)
            right = min(int(np.ceil(pixels[:, 0].max())) + 1, width)
            top = max(int(np.floor(pixels[:, 1].min())), 0)
            bottom = min(int(np.ceil(pixels[:, 1].max())) + 1, height)
            if right <= left or bottom <= top:
                continue
            # the plane's inverse depth is linear in pixels: 1/z = n.K^-1 [x y 1] / d
            n_cam = R @ tile.normal
            d_cam = float(n_cam @ camera_corners[index][0])
            if abs(d_cam) < 1e-9:
                continue
            coefficients = (n_cam @ self.K_inv) / d_cam
            xs = np.arange(left, right, dtype=np.float32)
            ys = np.arange(top, bottom, dtype=np.float32)
            tile_inverse = (coefficients[0] * xs)[None, :] + (coefficients[1] * ys + coefficients[2])[:, None]
            box_depth = inverse_depth[top:bottom, left:right]
            nearest_here = 1.0 / max(float(polygon[:, 2].min()), near)
            if box_depth.min() > nearest_here * 1.0001:
                continue  # everything in its box is already nearer: hidden
            mask = np.zeros((bottom - top, right - left), np.uint8)
            points = np.round((pixels - [left, top]) * 16).astype(np.int32)
            cv2.fillConvexPoly(mask, points, 1, lineType=cv2.LINE_8, shift=4)
            visible = (mask > 0) & (tile_inverse > box_depth)
            if not visible.any():
                continue
            parts = self.face_texture(tile)
            pyramid = parts[tile.part[0] * 2 + tile.part[1]]
            mean_depth = float(polygon[:, 2].mean())
            ratio = self.options.texels_per_metre * mean_depth / o.focal  # texels per pixel at level 0
            level = int(np.clip(math.floor(math.log2(max(ratio, 1e-6)) + 0.3), 0, len(pyramid) - 1))
            texture = pyramid[level]
            th, tw = texture.shape[:2]
            u_axis = (tile.corners[1] - tile.corners[0]) / tw
            v_axis = (tile.corners[3] - tile.corners[0]) / th
            origin = tile.corners[0] + 0.5 * u_axis + 0.5 * v_axis  # texel centres
            H = self.K @ np.column_stack([R @ u_axis, R @ v_axis, R @ origin + t])
            H = np.array([[1.0, 0, -left], [0, 1.0, -top], [0, 0, 1]]) @ H
            warped = cv2.warpPerspective(texture, H, (right - left, bottom - top), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE)
            image[top:bottom, left:right][visible] = warped[visible]
            box_depth[visible] = tile_inverse[visible]
        self.coverage = float((inverse_depth > 0).mean())  # 1.0: no pixel left undrawn (the site is closed)
        return image

    def frame(self, world_from_cam: np.ndarray, index: int, look: FrameLook | None = None) -> np.ndarray:
        """The rendered view as the camera records it, as uint8 BGR: motion blur over the exposure, vignetting,
        the frame's brightness and colour cast, read and shot noise (seeded by the frame's index)."""
        look = look or FrameLook()
        image = self.render(world_from_cam)
        kernel = blur_kernel(look.blur)
        if kernel is not None:
            image = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)
        image *= self.shade
        image *= np.float32(look.gain) * np.array(look.cast, np.float32)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 4, index]))
        variance = look.read_noise ** 2 + self.options.shot_noise * np.maximum(image, 0)
        image += rng.standard_normal(image.shape, dtype=np.float32) * np.sqrt(variance)
        return np.clip(image, 0, 255).astype(np.uint8)


@dataclass
class FrameLook:
    """How the camera saw one frame (everything but the geometry, which the pose file holds exactly)."""
    gain: float = 1.0  # brightness: the lap's light times the auto exposure's hunting
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)  # BGR gains of the light's colour
    blur: tuple[float, float] = (0.0, 0.0)  # pixels the image moves while the shutter is open (centred on the pose)
    read_noise: float = 2.0  # grey levels


def blur_kernel(blur) -> np.ndarray | None:
    """A line kernel along ``blur`` (pixels), centred: the mean of the image over the exposure; None under 0.5 px."""
    length = math.hypot(*blur)
    if length < 0.5:
        return None
    half = int(math.ceil(length / 2)) + 1
    kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    for t in np.linspace(-0.5, 0.5, max(int(math.ceil(2 * length)), 2)):
        x, y = half + t * blur[0], half + t * blur[1]
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        kernel[y0, x0] += (1 - fx) * (1 - fy)
        kernel[y0, x0 + 1] += fx * (1 - fy)
        kernel[y0 + 1, x0] += (1 - fx) * fy
        kernel[y0 + 1, x0 + 1] += fx * fy
    return kernel / kernel.sum()


def frame_looks(site: Site, poses: list[np.ndarray], samples: list[tuple[int, float]], K: np.ndarray,
                options: WalkOptions, seed: int) -> list[FrameLook]:
    """Per frame: the lap's light (lap 2 dimmer and warmer), auto exposure compensating half of it with a longer
    shutter (more blur) and the rest with gain (more noise), hunting +-exposure_swing along the path; the blur
    is the image motion of a few points 2.5 m ahead between the frame's neighbours of the same lap, times the
    shutter's share of the frame interval."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 8]))
    phases = rng.uniform(0, 2 * math.pi, 2)
    K_inv = np.linalg.inv(K)
    w, h = options.width, options.height
    pixels = np.array([[w / 2, h / 2, 1], [w / 4, h / 4, 1], [3 * w / 4, h / 4, 1], [w / 4, 3 * h / 4, 1],
                       [3 * w / 4, 3 * h / 4, 1]])
    rays = (pixels @ K_inv.T) * 2.5  # camera frame, 2.5 m deep

    def motion(a: int, b: int) -> np.ndarray:  # mean pixel motion from frame a to frame b
        world = rays @ poses[a][:3, :3].T + poses[a][:3, 3]
        cam_b = np.linalg.inv(poses[b])
        in_b = world @ cam_b[:3, :3].T + cam_b[:3, 3]
        projected = in_b @ K.T
        return (projected[:, :2] / projected[:, 2:3] - pixels[:, :2]).mean(axis=0)

    # a short walk (under ~280 frames) has longer steps than ``step``: its frames are further apart in time, not
    # taken with a longer shutter, so its blur is that of the nominal frame interval
    walk_step = unit_loop_length(site.cells) * site.cell_size / (len(samples) - len(samples) // 2)
    interval = min(1.0, options.step / walk_step)
    looks = []
    for i, (lap, s) in enumerate(samples):
        light = options.lap_gain[lap]
        same_lap = [j for j in (i - 1, i + 1) if 0 <= j < len(samples) and samples[j][0] == lap]
        if len(same_lap) == 2:
            flow = (motion(i, same_lap[1]) - motion(i, same_lap[0])) / 2
        elif same_lap:
            flow = motion(i, same_lap[0]) * (1 if same_lap[0] > i else -1)
        else:
            flow = np.zeros(2)
        shutter = options.exposure_time / math.sqrt(light) * interval
        hunting = 1 + options.exposure_swing * math.sin(2 * math.pi * s / options.exposure_wavelength + phases[lap])
        looks.append(FrameLook(gain=math.sqrt(light) * hunting, cast=options.lap_cast[lap],
                               blur=tuple(float(v) for v in flow * shutter),
                               read_noise=options.noise_sigma / math.sqrt(light)))
    return looks


def clip_near(polygon: np.ndarray, near: float) -> np.ndarray:
    """The part of a convex polygon (camera frame) in front of z = near (Sutherland-Hodgman, one plane)."""
    if polygon[:, 2].min() >= near:
        return polygon
    out = []
    count = len(polygon)
    for i in range(count):
        a, b = polygon[i], polygon[(i + 1) % count]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (b - a) * (near - a[2]) / (b[2] - a[2]))
    return np.array(out)


# ---------------------------------------------------------------- the walk on disk


@dataclass
class SyntheticWalk:
    root: Path  # the folder: images/, K.txt, poses.txt
    names: list[str]
    K: np.ndarray  # OpenCV convention
    poses: dict[str, np.ndarray]  # world_from_cam
    loop_length: float  # metres, one lap
    corridor: float  # metres (the fitted cell size)
    partitions: int  # nodes of the partition tree
    seconds: float  # rendering and writing
    looks: list = field(default_factory=list)  # FrameLook per frame: brightness, colour, blur, noise
    laps: list = field(default_factory=list)  # 0 or 1 per frame
    styles: list = field(default_factory=list)  # per loop cell: "wall", "plain", "repeat"
    images: Path = field(init=False)

    def __post_init__(self):
        self.images = self.root / "images"


def write_synthetic_walk(root: str | Path, num_frames: int, seed: int = 0,
                         options: WalkOptions | None = None) -> SyntheticWalk:
    """Render the walk of ``num_frames`` frames (two laps) into ``root``: images/NNNNN.jpg, K.txt, poses.txt."""
    if num_frames < 4:
        raise ValueError(f"a synthetic walk needs at least 4 frames (two laps of a loop), not {num_frames}")
    options = options or WalkOptions()
    start = time.perf_counter()
    root = Path(root)
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    site = plan_site(num_frames, options, seed)
    renderer = Renderer(site, options, seed)
    poses_list = walk_poses(site, num_frames, options, seed)
    samples = walk_samples(site, num_frames, options, seed)
    looks = frame_looks(site, poses_list, samples, renderer.K, options, seed)
    digits = max(5, len(str(num_frames - 1)))
    names, poses = [], {}
    encode = [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality]
    for index, world_from_cam in enumerate(poses_list):
        name = f"{index:0{digits}d}.jpg"
        ok, data = cv2.imencode(".jpg", renderer.frame(world_from_cam, index, looks[index]), encode)
        if not ok:
            raise OSError(f"JPEG encoding failed for {name}")
        (images / name).write_bytes(data.tobytes())
        names.append(name)
        poses[name] = world_from_cam
    np.savetxt(root / "K.txt", renderer.K, fmt="%.6f")
    (root / "poses.txt").write_text(format_pose_lines(poses, names))
    loop_length = unit_loop_length(site.cells) * site.cell_size
    return SyntheticWalk(root=root, names=names, K=renderer.K, poses=poses, loop_length=loop_length,
                         corridor=site.cell_size, partitions=site.nodes, seconds=time.perf_counter() - start,
                         looks=looks, laps=[lap for lap, _ in samples], styles=site.styles)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, required=True, help="frames in all (two laps)")
    parser.add_argument("--out", type=Path, required=True, help="folder to write images/, K.txt, poses.txt into")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--step", type=float, default=WalkOptions.step, help="metres between frames")
    args = parser.parse_args()
    if (args.out / "images").is_dir() and any((args.out / "images").iterdir()):
        parser.error(f"{args.out / 'images'} already holds files; give a new folder")
    try:
        walk = write_synthetic_walk(args.out, args.frames, args.seed, WalkOptions(step=args.step))
    except ValueError as error:
        parser.error(str(error))
    print(f"{len(walk.names)} frames in {walk.root}: a loop of {walk.loop_length:.1f} m walked twice "
          f"({walk.partitions} partition nodes, corridor {walk.corridor:.2f} m, step "
          f"{2 * walk.loop_length / len(walk.names):.3f} m), {walk.seconds:.1f} s, "
          f"{len(walk.names) / walk.seconds:.1f} frames/s")


if __name__ == "__main__":
    main()
