"""A rendered two-walk scene for change detection (issue 15, "Must show"): a textured room with vivid boards on its
walls, surveyed twice along the same route, with or without changes between the two surveys.

    from tests.change_scenes import write_change_scene
    scene = write_change_scene(root, change="three")   # root/A, root/B (PNG), root/K.txt, root/priors.txt
    scene.truth                                          # per board: centre in A and in B, the expected status

The room is a box 5 m wide (x across, y down, z along; metres). Its floor, ceiling and far walls carry faint 1/f
colour noise and soft blobs (SIFT features for SfM and for joining the walks, contrast well under the detector's
FAST threshold of 30 grey levels: not salient); the left wall, where the boards hang, is painted nearly plain (few
SfM points of its own: a board's landmark is the board), and four low cabinets stand against it (depth: a wall
alone is one plane, a degenerate start for two-view geometry). The **boards** are the objects: posters 0.55 m wide,
3 cm in front of the wall, at least 1.55 m apart, each a light field of its own hue with dark glyph rows, bars and
discs: dense FAST corners, so the paper's saliency detector boxes each alone, and one landmark each.

Both walks go along the room 3 m from the left wall, looking at it 70 degrees left of the walking direction with a
+-8 degree sweep, the camera tilted 11 degrees down, about 0.19 m a frame (40 frames of 540x360, focal 495 px, as
hololens-000); walk B keeps 0.12 m further from the wall, with its own sweep phase and hand-held jitter. Rendering is
the exact homography of each textured rectangle (a mip level chosen by distance): the room, the cabinets farthest
first (faces turned away skipped), the boards last (nothing stands between the camera and a board). Same arguments,
same pixels. Both builds (``lmap build A B --calibration K.txt --align-to priors.txt``) take ~45 s of CPU here;
every board is one landmark within 3 cm of its true centre, both walks join in one model (ATE 2-3 mm).

``change="none"``: B sees the room A saw. ``change="three"``: between A and B one board is taken away (``gone``),
one is put up on a stretch of wall that A looked at and saw bare (``new``), and one is moved by exactly
``MOVE_METRES`` along its wall to another stretch A saw bare (``moved``); the others stay (``stable``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from synth_walk import FONTS, GLYPHS, clip_near, colour_field  # noqa: E402

ROOM_WIDTH, ROOM_HEIGHT = 5.0, 2.6  # x in [-2.5, 2.5], y in [-1.1, 1.5] (y down, the eye at 0)
ROOM_NEAR, ROOM_FAR = -3.0, 10.0  # z of the end walls
EYE_TO_FLOOR = 1.5
WALL_TEXELS = 160  # wall texture per metre: about 1 texel a pixel at 3 m with the focal length below
BOARD_TEXELS = 320  # boards are finer: their glyphs must stay sharp at 1.5-2 m
WIDTH, HEIGHT, FOCAL = 540, 360, 495.0  # hololens-000's frame size and focal length
LEFT_WALL_CONTRAST = 0.3  # the boards' wall: faint paint
BOARD_GAP = 0.03  # metres between a board and its wall
MOVE_METRES = 1.0  # the moved board's displacement along its wall
CHANGES = ("none", "three")


@dataclass(kw_only=True)
class Board:
    name: str
    wall: str  # "left" (x = -w/2), "right" (x = +w/2) or "end" (z = far end)
    along: float  # centre along the wall: z for a side wall, x for the end wall (metres)
    height: float  # centre's y (down; the eye is at 0)
    size: tuple[float, float]  # width along the wall, height (metres)
    hue: float  # its main colour (OpenCV hue, 0-180)
    seed: int  # its texture

    def centre(self) -> np.ndarray:
        half_w = ROOM_WIDTH / 2 - BOARD_GAP
        if self.wall == "left":
            return np.array([-half_w, self.height, self.along])
        if self.wall == "right":
            return np.array([half_w, self.height, self.along])
        return np.array([self.along, self.height, ROOM_FAR - BOARD_GAP])

    def rectangle(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin = texture pixel (0, 0), u axis along the texture's x, v axis along its y), seen from inside."""
        w, h = self.size
        down = np.array([0.0, h, 0.0])
        along = {"left": np.array([0.0, 0.0, w]), "right": np.array([0.0, 0.0, -w]),
                 "end": np.array([w, 0.0, 0.0])}[self.wall]
        return self.centre() - along / 2 - down / 2, along, down


# The boards of walk A, all on the left wall that both walks look at: posters and notice boards 0.55 m wide, their
# centres at least 1.55 m apart in either walk (1 m of bare wall between two: 165 px at 3 m, beyond the saliency's
# reach, else one detector box holds two boards), at heights about the eye's. In walk B of change="three" the
# blue notice hangs 1.0 m further on (where A saw bare wall), the green poster is gone and a pink calendar has come
# between the yellow board and the green poster's place (where A saw bare wall too).
BOARD_SIZE = (0.55, 0.45)
BOARDS = (
    Board(name="red-poster", wall="left", along=-1.2, height=0.2, size=BOARD_SIZE, hue=0, seed=11),
    Board(name="blue-notice", wall="left", along=0.35, height=0.3, size=BOARD_SIZE, hue=112, seed=12),
    Board(name="yellow-board", wall="left", along=2.9, height=0.25, size=BOARD_SIZE, hue=28, seed=13),
    Board(name="green-poster", wall="left", along=6.0, height=0.15, size=BOARD_SIZE, hue=60, seed=14),
    Board(name="purple-sign", wall="left", along=7.55, height=0.3, size=BOARD_SIZE, hue=140, seed=16),
)
NEW = Board(name="pink-calendar", wall="left", along=4.45, height=0.25, size=BOARD_SIZE, hue=163, seed=18)  # B only
# Low cabinets against the left wall (z ranges): depth for SfM (a wall alone is one plane, a degenerate start for
# two-view geometry), their faint paint as unsalient as the walls; they stay in both walks.
CABINETS = ((-1.9, -0.8), (0.9, 2.0), (3.4, 4.4), (5.4, 6.6))
CABINET_HEIGHT, CABINET_DEPTH = 0.6, 0.45
GONE, MOVED = "green-poster", "blue-notice"  # taken away between A and B; moved along its wall by MOVE_METRES


@dataclass
class Panel:
    """A textured rectangle: origin (texture pixel (0, 0)), u and v axes (world, one texture side each)."""
    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    pyramid: list[np.ndarray]  # level 0 and its pyrDown levels
    texels_per_metre: float
    normal: np.ndarray | None = None  # a solid's face: drawn only from this side (None: from both)


@dataclass
class ObjectTruth:
    name: str
    centre_a: np.ndarray | None  # the board's centre in walk A's room (world, metres); None = not there
    centre_b: np.ndarray | None  # ... in walk B's room
    status: str  # expected status of walk B against walk A: stable, gone, new, moved
    displacement: float | None  # metres, for moved


@dataclass
class ChangeScene:
    root: Path
    change: str
    walks: dict[str, Path]  # label -> its frame folder
    K: np.ndarray  # OpenCV convention
    calibration: Path  # K.txt
    poses: dict[str, dict[str, np.ndarray]]  # label -> frame name -> world_from_cam
    priors: Path  # every frame's pose as LABEL/NAME + 16 numbers (the truth: --align-to makes the map metric)
    truth: list[ObjectTruth] = field(default_factory=list)
    boards: dict[str, list[Board]] = field(default_factory=dict)  # label -> the boards on the wall in that walk

    def by_name(self) -> dict[str, ObjectTruth]:
        return {t.name: t for t in self.truth}


# ---------------------------------------------------------------- textures


def _pyramid(image: np.ndarray) -> list[np.ndarray]:
    levels = [image]
    while min(levels[-1].shape[:2]) > 16 and len(levels) < 5:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def surface_texture(rng: np.random.Generator, shape: tuple[int, int], base: float, contrast: float = 1.0) -> np.ndarray:
    """Faint paint: 1/f colour noise and soft low-contrast blobs (SIFT finds them; FAST at 30 does not);
    ``contrast`` scales both (the painted wall with the boards: 0.3, a few features only)."""
    h, w = shape
    image = colour_field(rng, shape, (base + rng.uniform(-6, 6), base, base + rng.uniform(-6, 6)), 7.0 * contrast)
    for _ in range(int(h * w / 900)):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, 14)), int(rng.integers(3, 14)))
        shade = float(rng.uniform(-14, 14)) * contrast
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, (shade + base,) * 3, -1, cv2.LINE_AA)
    image = cv2.GaussianBlur(image, (0, 0), 1.2)
    return np.clip(image, 0, 255).astype(np.uint8)


def board_texture(rng: np.random.Generator, shape: tuple[int, int], hue: float) -> np.ndarray:
    """A vivid poster: a light field of its own hue, dark glyph rows, dark and white bars and discs, a dark frame.
    Every board has the same design and luminance contrast (only hue and strings differ), so that each is about as
    salient as the others: the detector boxes the board in view, whichever it is."""
    h, w = shape
    base = cv2.cvtColor(np.uint8([[[hue, 150, 250]]]), cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)
    image = np.tile(base, (h, w, 1)) + colour_field(rng, shape, (0, 0, 0), 6.0)
    dark = cv2.cvtColor(np.uint8([[[(hue + 90) % 180, 220, 70]]]), cv2.COLOR_HSV2BGR)[0, 0].astype(float)
    for k in range(6):  # bars and discs, dark and white by turns
        colour = tuple(dark) if k % 2 == 0 else (245.0, 245.0, 245.0)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if k < 3:
            cv2.circle(image, (x, y), int(rng.integers(h // 16, h // 8)), colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(image, (x, y), (x + int(rng.integers(w // 8, w // 3)), y + int(rng.integers(h // 20, h // 10))),
                          colour, -1)
    mask = np.zeros((h, w), np.uint8)
    y = int(h * 0.08)
    while y < h * 0.9:  # glyph rows: dense corners, unique strings
        font = FONTS[int(rng.integers(len(FONTS) - 1))]  # not the thin PLAIN font
        scale = float(rng.uniform(0.9, 1.2)) * h / 180
        thickness = max(2, int(round(scale * 1.8)))
        (_, glyph_h), _ = cv2.getTextSize("H", font, scale, thickness)
        x = int(w * 0.06)
        while x < w * 0.9:
            word = "".join(rng.choice(list(GLYPHS), int(rng.integers(2, 7))))
            (tw, _), _ = cv2.getTextSize(word, font, scale, thickness)
            if x + tw > w * 0.94:
                break
            cv2.putText(mask, word, (x, y + glyph_h), font, scale, 255, thickness, cv2.LINE_AA)
            x += tw + int(glyph_h * rng.uniform(0.6, 1.2))
        y += int(glyph_h * rng.uniform(1.7, 2.1))
    alpha = (mask.astype(np.float32) / 255.0)[..., None]
    image = image * (1 - alpha) + alpha * np.float32(20.0)
    cv2.rectangle(image, (0, 0), (w - 1, h - 1), (25.0, 25.0, 25.0), max(3, h // 30))
    return np.clip(image, 0, 255).astype(np.uint8)


def room_panels(seed: int) -> list[Panel]:
    """The room's surfaces as 1 m panels cut from one texture per surface (no seams between panels)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    x0, x1 = -ROOM_WIDTH / 2, ROOM_WIDTH / 2
    y0, y1 = EYE_TO_FLOOR - ROOM_HEIGHT, EYE_TO_FLOOR
    z0, z1 = ROOM_NEAR, ROOM_FAR
    ex, ey, ez = np.eye(3)
    # The left wall, where the boards hang, is nearly plain: its few SfM points are not counted as a board's own
    # (a board's landmark is its points; wall points around it, seen by both walks, would make a board "found" by
    # a walk that saw only the wall). SfM holds on the boards, the floor and the cabinets.
    surfaces = [  # origin, u direction, v direction, u length, v length, base grey, contrast
        (np.array([x0, y1, z1]), ex, -ez, x1 - x0, z1 - z0, 118.0, 1.0),  # floor, seen from above
        (np.array([x0, y0, z0]), ex, ez, x1 - x0, z1 - z0, 165.0, 1.0),  # ceiling
        (np.array([x0, y0, z1]), -ez, ey, z1 - z0, y1 - y0, 150.0, LEFT_WALL_CONTRAST),  # left wall, from the room
        (np.array([x1, y0, z0]), ez, ey, z1 - z0, y1 - y0, 140.0, 1.0),  # right wall
        (np.array([x0, y0, z1]), ex, ey, x1 - x0, y1 - y0, 145.0, 1.0),  # far end wall
        (np.array([x1, y0, z0]), -ex, ey, x1 - x0, y1 - y0, 145.0, 1.0),  # near end wall (behind the start)
    ]
    panels = []
    for origin, u_dir, v_dir, u_len, v_len, base, contrast in surfaces:
        shape = (int(round(v_len * WALL_TEXELS)), int(round(u_len * WALL_TEXELS)))
        image = surface_texture(rng, shape, base, contrast)
        for i in range(int(math.ceil(u_len))):
            for j in range(int(math.ceil(v_len))):
                cols = slice(i * WALL_TEXELS, min((i + 1) * WALL_TEXELS, shape[1]))
                rows = slice(j * WALL_TEXELS, min((j + 1) * WALL_TEXELS, shape[0]))
                part = image[rows, cols]
                size_u, size_v = part.shape[1] / WALL_TEXELS, part.shape[0] / WALL_TEXELS
                panels.append(Panel(origin + i * u_dir + j * v_dir, u_dir * size_u, v_dir * size_v,
                                    _pyramid(np.ascontiguousarray(part)), WALL_TEXELS))
    return panels


def board_panel(board: Board) -> Panel:
    rng = np.random.default_rng(np.random.SeedSequence([board.seed, 2]))
    shape = (int(round(board.size[1] * BOARD_TEXELS)), int(round(board.size[0] * BOARD_TEXELS)))
    origin, u_axis, v_axis = board.rectangle()
    return Panel(origin, u_axis, v_axis, _pyramid(board_texture(rng, shape, board.hue)), BOARD_TEXELS)


def cabinet_panels(seed: int) -> list[list[Panel]]:
    """Each cabinet's outer faces (front, top, two ends), each drawn only from outside."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4]))
    x_wall, x_front = -ROOM_WIDTH / 2, -ROOM_WIDTH / 2 + CABINET_DEPTH
    y_top = EYE_TO_FLOOR - CABINET_HEIGHT
    ex, ey, ez = np.eye(3)
    solids = []
    for z0, z1 in CABINETS:
        length = z1 - z0
        faces = [  # origin, u, v, outward normal, shade
            (np.array([x_front, y_top, z0]), ez * length, ey * CABINET_HEIGHT, ex, 132.0),  # front
            (np.array([x_wall, y_top, z0]), ez * length, ex * CABINET_DEPTH, -ey, 142.0),  # top
            (np.array([x_wall, y_top, z0]), ex * CABINET_DEPTH, ey * CABINET_HEIGHT, -ez, 124.0),  # near end
            (np.array([x_front, y_top, z1]), -ex * CABINET_DEPTH, ey * CABINET_HEIGHT, ez, 124.0),  # far end
        ]
        solid = []
        for origin, u_axis, v_axis, normal, shade in faces:
            shape = (max(int(round(np.linalg.norm(v_axis) * WALL_TEXELS)), 8),
                     max(int(round(np.linalg.norm(u_axis) * WALL_TEXELS)), 8))
            solid.append(Panel(origin, u_axis, v_axis, _pyramid(surface_texture(rng, shape, shade)), WALL_TEXELS,
                               normal))
        solids.append(solid)
    return solids


# ---------------------------------------------------------------- rendering


def camera_matrix() -> np.ndarray:
    return np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1]])


def render(layers: list[list[Panel]], K: np.ndarray, world_from_cam: np.ndarray,
           solids: list[list[Panel]] = ()) -> np.ndarray:
    """The view from a pinhole camera (OpenCV pixels) at ``world_from_cam``: the room, then the solids farthest
    first (each its faces towards the camera: a convex solid's faces never overlap), then the panels on the walls.

    ``layers`` = [room panels, wall panels]; nothing in the scene hides the wall panels (they sit above the solids).
    """
    cam_from_world = np.linalg.inv(world_from_cam)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    eye = world_from_cam[:3, 3]
    far_first = sorted(solids, key=lambda faces: -np.linalg.norm(np.mean([f.origin for f in faces], axis=0) - eye))
    order = [*layers[:1], *far_first, *layers[1:]]
    image = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    for panel in (p for layer in order for p in layer):
        if panel.normal is not None and float(panel.normal @ (eye - panel.origin)) <= 0:
            continue  # a face turned away
        corners = np.array([panel.origin, panel.origin + panel.u_axis, panel.origin + panel.u_axis + panel.v_axis,
                            panel.origin + panel.v_axis]) @ R.T + t
        polygon = clip_near(corners, 0.05)
        if len(polygon) < 3:
            continue
        projected = polygon @ K.T
        pixels = projected[:, :2] / projected[:, 2:3]
        left, right = max(int(np.floor(pixels[:, 0].min())), 0), min(int(np.ceil(pixels[:, 0].max())) + 1, WIDTH)
        top, bottom = max(int(np.floor(pixels[:, 1].min())), 0), min(int(np.ceil(pixels[:, 1].max())) + 1, HEIGHT)
        if right <= left or bottom <= top:
            continue
        # the mip level whose texels are about a pixel at the panel's mean depth (no aliasing shimmer)
        ratio = panel.texels_per_metre * float(polygon[:, 2].mean()) / K[0, 0]
        level = int(np.clip(math.floor(math.log2(max(ratio, 1e-6)) + 0.3), 0, len(panel.pyramid) - 1))
        texture = panel.pyramid[level]
        th, tw = texture.shape[:2]
        u_step, v_step = panel.u_axis / tw, panel.v_axis / th
        origin = panel.origin + 0.5 * u_step + 0.5 * v_step  # texel centres
        H = K @ np.column_stack([R @ u_step, R @ v_step, R @ origin + t])
        H = np.array([[1.0, 0, -left], [0, 1.0, -top], [0, 0, 1]]) @ H
        box = (right - left, bottom - top)
        warped = cv2.warpPerspective(texture, H, box, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((box[1], box[0]), np.uint8)
        cv2.fillConvexPoly(mask, np.round((pixels - [left, top]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        inside = mask > 0
        image[top:bottom, left:right][inside] = warped[inside]
    return image


# ---------------------------------------------------------------- the walks


def walk_poses(num_frames: int, *, start: float = -1.8, length: float = 7.6, lateral: float = 0.5,
               sweep_phase: float = 0.0, seed: int = 0) -> list[np.ndarray]:
    """world_from_cam poses along the room, 3 m from the left wall, looking at it 70 degrees left of the walking
    direction (+z): a +-8 degree sweep of the gaze, a little sway towards the wall and back, the camera tilted
    8-14 degrees down (the floor and the cabinets in view), hand-held jitter (seeded). About 0.19 m a frame: the
    wall moves ~30 px a frame (the detector's LK tracking holds its points on the boards)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    poses = []
    for i in range(num_frames):
        s = i / max(num_frames - 1, 1)
        yaw = math.radians(-70.0 + 8.0 * math.sin(2 * math.pi * s + sweep_phase)) + rng.normal(0, 0.004)
        pitch = math.radians(-11.0 + 3.0 * math.sin(2 * math.pi * 0.7 * s + 0.7)) + rng.normal(0, 0.003)
        roll = rng.normal(0, 0.003)
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("YXZ", [yaw, pitch, roll]).as_matrix()  # yaw, then the camera's pitch
        pose[:3, 3] = [lateral + 0.15 * math.sin(2 * math.pi * 0.8 * s) + rng.normal(0, 0.003),
                       0.04 * math.sin(2 * math.pi * 2.1 * s) + rng.normal(0, 0.003), start + length * s]
        poses.append(pose)
    return poses


def boards_of_walk(change: str, walk: str) -> list[Board]:
    if change not in CHANGES:
        raise ValueError(f"change must be one of {', '.join(CHANGES)}, not {change!r}")
    if walk == "A" or change == "none":
        return list(BOARDS)
    boards = []
    for board in BOARDS:
        if board.name == GONE:
            continue
        if board.name == MOVED:
            board = dataclasses.replace(board, along=board.along + MOVE_METRES)
        boards.append(board)
    return boards + [NEW]


def scene_truth(change: str) -> list[ObjectTruth]:
    a = {b.name: b.centre() for b in boards_of_walk(change, "A")}
    b = {b.name: b.centre() for b in boards_of_walk(change, "B")}
    truth = []
    for name in sorted(set(a) | set(b), key=lambda n: [x.name for x in (*BOARDS, NEW)].index(n)):
        ca, cb = a.get(name), b.get(name)
        if ca is None:
            status, shift = "new", None
        elif cb is None:
            status, shift = "gone", None
        elif np.linalg.norm(ca - cb) > 1e-9:
            status, shift = "moved", float(np.linalg.norm(ca - cb))
        else:
            status, shift = "stable", None
        truth.append(ObjectTruth(name, ca, cb, status, shift))
    return truth


WALKS = {  # label -> walk_poses arguments: the same route, B 0.12 m farther from the wall, its own sweep and jitter
    "A": {"sweep_phase": 0.0, "seed": 1},
    "B": {"lateral": 0.62, "sweep_phase": 0.6, "seed": 2, "start": -1.7, "length": 7.5},
}


def render_frames(change: str, label: str, indices: list[int], num_frames: int = 40, seed: int = 0) -> list[np.ndarray]:
    """Frames ``indices`` of walk ``label`` as :func:`write_change_scene` draws them (BGR): the same pixels."""
    room, cabinets = room_panels(seed), cabinet_panels(seed)
    boards = [board_panel(b) for b in boards_of_walk(change, label)]
    poses = walk_poses(num_frames, **WALKS[label])
    return [render([room, boards], camera_matrix(), poses[i], cabinets) for i in indices]


def write_change_scene(root: Path, change: str = "none", num_frames: int = 40, seed: int = 0) -> ChangeScene:
    """Render walks A and B into ``root/A`` and ``root/B`` (PNG ``00000.png`` ...), with ``root/K.txt`` and
    ``root/priors.txt`` (every frame's true pose, ``LABEL/NAME`` + 16 numbers). ``seed`` draws the room."""
    root = Path(root)
    K = camera_matrix()
    room, cabinets = room_panels(seed), cabinet_panels(seed)
    poses: dict[str, dict[str, np.ndarray]] = {}
    lines = []
    for label, arguments in WALKS.items():
        folder = root / label
        folder.mkdir(parents=True, exist_ok=True)
        boards = [board_panel(b) for b in boards_of_walk(change, label)]
        poses[label] = {}
        for i, world_from_cam in enumerate(walk_poses(num_frames, **arguments)):
            name = f"{i:05d}.png"
            cv2.imwrite(str(folder / name), render([room, boards], K, world_from_cam, cabinets))
            poses[label][name] = world_from_cam
            lines.append(f"{label}/{name} " + " ".join(f"{v:.9f}" for v in world_from_cam.ravel()))
    np.savetxt(root / "K.txt", K)
    (root / "priors.txt").write_text("\n".join(lines) + "\n")
    return ChangeScene(root=root, change=change, walks={label: root / label for label in WALKS}, K=K,
                       calibration=root / "K.txt", poses=poses, priors=root / "priors.txt", truth=scene_truth(change),
                       boards={label: boards_of_walk(change, label) for label in WALKS})


def project_board(board: Board, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray | None:
    """(4, 2) pixels of the board's corners (OpenCV convention), None when a corner is behind the camera."""
    origin, u_axis, v_axis = board.rectangle()
    corners = np.array([origin, origin + u_axis, origin + u_axis + v_axis, origin + v_axis])
    cam_from_world = np.linalg.inv(world_from_cam)
    cam = corners @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    if cam[:, 2].min() <= 0.05:
        return None
    projected = cam @ K.T
    return projected[:, :2] / projected[:, 2:3]


def frames_seeing(point: np.ndarray, K: np.ndarray, poses: dict[str, np.ndarray], margin: float = 0.1) -> list[str]:
    """Frames whose view holds ``point`` (world) at least ``margin`` of the frame inside its borders."""
    names = []
    for name, world_from_cam in sorted(poses.items()):
        cam = np.linalg.inv(world_from_cam)[:3] @ np.append(point, 1.0)
        if cam[2] <= 0.1:
            continue
        x, y = (K @ cam)[:2] / cam[2]
        if margin * WIDTH <= x < (1 - margin) * WIDTH and margin * HEIGHT <= y < (1 - margin) * HEIGHT:
            names.append(name)
    return names


@dataclass
class LandmarkOfBoard:
    landmark_id: int
    board: str | None  # the board whose centre (in either walk) is nearest, within ``near`` metres; None: no board
    walk: str | None  # the walk whose board place it is (A or B), None for no board
    distance: float  # metres from that centre
    center: np.ndarray
    views: dict[str, int]  # walk label -> its views in that walk


def landmarks_of_boards(map_path: Path, scene: ChangeScene, near: float = 0.2) -> list[LandmarkOfBoard]:
    """Every landmark of the map but the ground, with the board place (board, walk) its centre is nearest to. The
    map is in the priors' frame (metric, the truth's world), so centres compare with the truth directly."""
    from export.topomap import MapReader

    places = [(b.name, label, b.centre()) for label, boards in scene.boards.items() for b in boards]
    out = []
    with MapReader(map_path) as reader:
        label_of = {w.walk_id: w.label for w in reader.walks()}
        views = reader.landmark_walks()
        for lm in reader.landmarks():
            if lm.kind == "ground":
                continue
            distance, name, label = min((float(np.linalg.norm(lm.center - c)), n, w) for n, w, c in places)
            if distance > near:
                name = label = None
            out.append(LandmarkOfBoard(landmark_id=lm.landmark_id, board=name, walk=label, distance=distance,
                                       center=np.asarray(lm.center, float),
                                       views={label_of[w]: n for w, n in views.get(lm.landmark_id, {}).items()}))
    return out
