"""The landmark map file's schema: one SQLite file, documented in ``docs/map-format.md``.

This module is the single source of the format: the SQL that creates the tables, the version numbers,
the conventions written into ``meta`` and the layout of every blob. The writer, the reader, the validator
and the docs all follow it; ``tests/test_mapfile.py`` checks the docs against it.

Versioning: ``MAJOR.MINOR``. A minor version only adds (tables, columns, meta keys); a reader accepts any
newer minor of its major and ignores what it does not know. A major version breaks compatibility; a reader
refuses a major it does not know. The version is stored twice: ``meta.schema_version`` (text, "1.0") and
``PRAGMA user_version`` (integer ``MAJOR * 1000 + MINOR``, readable before any table is opened).
"""

from __future__ import annotations

from dataclasses import dataclass

FORMAT_NAME = "landmark-map"
SCHEMA_MAJOR = 1
SCHEMA_MINOR = 5
SCHEMA_VERSION = f"{SCHEMA_MAJOR}.{SCHEMA_MINOR}"
MAP_SUFFIX = ".lmap"

UNITS = ("metres", "unscaled")  # metres only when the build was aligned to metric pose priors


def encode_user_version(major: int, minor: int) -> int:
    """``PRAGMA user_version`` of a schema version: MAJOR * 1000 + MINOR (minor < 1000)."""
    if not (0 <= minor < 1000 and major >= 0):
        raise ValueError(f"schema version {major}.{minor} cannot be encoded")
    return major * 1000 + minor


def decode_user_version(user_version: int) -> tuple[int, int]:
    return divmod(int(user_version), 1000)


# Conventions, written into ``meta`` so that a file explains itself. Fixed for major version 1.
CONVENTIONS: dict[str, str] = {
    "pose_convention": "world_from_cam",
    "pose_layout": "4x4 float64 row-major, little-endian; x_world = world_from_cam @ [x_cam, 1]",
    "quaternion_order": "none: rotations are stored as matrices",
    "camera_frame": "x right, y down, z forward (OpenCV/COLMAP)",
    "pixel_origin": "opencv: top-left pixel centre at (0,0); boxes x0,y0,x1,y1 with x0<=x<x1, y0<=y<y1",
    "camera_params": "colmap: COLMAP model parameter order, top-left pixel centre at (0.5,0.5)",
    "byte_order": "little",
    "hsv_histogram_bins": "16,4,4",  # hue x saturation x value, flattened row-major (hue slowest)
}

# Keys of ``meta`` that the format owns; everything else in ``meta`` is the producer's (build info).
RESERVED_META_KEYS = frozenset({"format", "schema_version", "units", *CONVENTIONS})
REQUIRED_META_KEYS = ("format", "schema_version", "units", "tool_version", *CONVENTIONS)


@dataclass(frozen=True)
class BlobLayout:
    """A blob column: a little-endian array of a fixed dtype and shape (None = length set by the row)."""

    table: str
    column: str
    dtype: str  # numpy dtype string, explicit byte order
    shape: tuple[int | None, ...]
    meaning: str

    @property
    def itemsize(self) -> int:
        return {"<f8": 8, "<f4": 4, "u1": 1}[self.dtype]

    @property
    def nbytes(self) -> int | None:
        """Fixed byte length, or None when the row decides (camera params, PNG)."""
        if None in self.shape:
            return None
        count = 1
        for n in self.shape:
            count *= n
        return count * self.itemsize


HSV_HISTOGRAM_SHAPE = (16, 4, 4)

BLOBS: tuple[BlobLayout, ...] = (
    BlobLayout("cameras", "params", "<f8", (None,),
               "COLMAP camera parameters; the count is fixed by the model (COLMAP_MODEL_NUM_PARAMS)"),
    BlobLayout("keyframes", "world_from_cam", "<f8", (4, 4), "camera-to-world pose, row-major"),
    BlobLayout("landmarks", "axes", "<f8", (3, 3),
               "row-major 3x3 matrix whose COLUMNS are the oriented box's unit axes (right-handed)"),
    BlobLayout("landmarks", "hsv_histogram", "<f4", HSV_HISTOGRAM_SHAPE,
               "mean HSV histogram of the landmark's views, sums to 1"),
    BlobLayout("landmark_points", "descriptor", "u1", (128,), "SIFT descriptor, COLMAP's uint8 scaling"),
    BlobLayout("point_descriptors", "descriptor", "u1", (128,),
               "another SIFT descriptor of the point's track (another viewpoint), COLMAP's uint8 scaling"),
    BlobLayout("patches", "png", "u1", (None,), "a PNG image file (8-bit, 3 channels as written)"),
    BlobLayout("patches", "hsv_histogram", "<f4", HSV_HISTOGRAM_SHAPE, "HSV histogram of the patch, sums to 1"),
)


def blob_layout(table: str, column: str) -> BlobLayout:
    for layout in BLOBS:
        if layout.table == table and layout.column == column:
            return layout
    raise KeyError(f"{table}.{column} is not a blob column")


# Parameter count of every COLMAP camera model (COLMAP's src/colmap/sensor/models.h).
COLMAP_MODEL_NUM_PARAMS: dict[str, int] = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12,
    "FOV": 5,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
    "RAD_TAN_THIN_PRISM_FISHEYE": 16,
}

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Indices in ``cameras.params`` of each model's focal lengths (f, or fx and fy), which must be > 0.
COLMAP_FOCAL_PARAMS: dict[str, tuple[int, ...]] = {
    "SIMPLE_PINHOLE": (0,), "PINHOLE": (0, 1), "SIMPLE_RADIAL": (0,), "RADIAL": (0,), "OPENCV": (0, 1),
    "OPENCV_FISHEYE": (0, 1), "FULL_OPENCV": (0, 1), "FOV": (0, 1), "SIMPLE_RADIAL_FISHEYE": (0,),
    "RADIAL_FISHEYE": (0,), "THIN_PRISM_FISHEYE": (0, 1), "RAD_TAN_THIN_PRISM_FISHEYE": (0, 1),
}

# ------------------------------------------------------------------------------------------ the rules
# Limits of the rules below (docs/map-format.md, "Rules").
INT_MAX = 2**31 - 1  # every INTEGER is 0..INT_MAX: what the C reader's int, numpy int32 and PLY's int hold
MAGNITUDE_MAX = 1e9  # |REAL| and |float64 blob element| at most this: float32 (GLB) and squares stay finite
PATCH_MAX_SIDE = 4096  # a patch PNG's width and height, read from its header before decoding (48 MB as BGR)
PATCH_MAX_BYTES = 3 * PATCH_MAX_SIDE**2 + 2**20  # a patch PNG's bytes: its raw pixels (stored uncompressed) + 1 MB
UNIT_TOLERANCE = 1e-6  # |length - 1| of a unit vector; per element |R^T R - I| of a rotation
HISTOGRAM_SUM_TOLERANCE = 1e-3  # |sum - 1| of an HSV histogram (256 float32)
GROUND_KIND = "ground"
KINDS_WITH_NORMAL = ("planar", GROUND_KIND)  # landmark kinds that must have a normal
ONE_WORD_TEXT = (("cameras", "model"), ("landmarks", "kind"), ("landmarks", "colour_name"), ("landmark_edges", "kind"),
                 ("build_options", "section"), ("build_options", "name"), ("walks", "label"),
                 ("landmark_changes", "status"))
NON_EMPTY_TEXT = (("keyframes", "name"), ("build_options", "value"), ("walks", "source"), *ONE_WORD_TEXT)
NULLABLE = (("keyframes", "timestamp"), ("landmarks", "normal_x"), ("landmarks", "normal_y"), ("landmarks", "normal_z"),
            ("walks", "source"), ("landmark_changes", "partner_id"), ("landmark_changes", "displacement_x"),
            ("landmark_changes", "displacement_y"), ("landmark_changes", "displacement_z"))
COLOUR_COLUMNS = (("landmark_points", "red"), ("landmark_points", "green"), ("landmark_points", "blue"))
UNBOUNDED_REALS = (("keyframes", "timestamp"),)  # REALs that the magnitudes rule leaves alone (finite only)
NON_NEGATIVE = (("landmarks", "extent_x"), ("landmarks", "extent_y"), ("landmarks", "extent_z"), ("landmarks", "size"),
                ("landmark_views", "distance"), ("landmark_edges", "weight"), ("landmark_edges", "distance"))
UNIT_VECTORS = (("landmarks", ("normal_x", "normal_y", "normal_z")),
                ("landmark_views", ("bearing_x", "bearing_y", "bearing_z")))
BOXES = ("landmark_views", "patches")  # tables with box_x0, box_y0, box_x1, box_y1
UNIQUE = (("keyframes", ("name",)), ("landmark_edges", ("kind", "landmark_a", "landmark_b")),
          ("build_options", ("section", "name")), ("walks", ("label",)), ("landmark_walks", ("landmark_id", "walk_id")),
          ("landmark_evidence", ("landmark_id", "walk_id")), ("landmark_changes", ("landmark_id",)))
WALK_NAME_SEPARATOR = "/"  # a map of two or more walks names every keyframe LABEL/IMAGE; a label holds no "/"
# landmark_changes.status (landmarks.types.CHANGE_STATUSES; docs/landmarks.md, Changes between walks)
CHANGE_STATUSES = ("stable", "gone", "new", "moved", "unknown")
MOVED_STATUS = "moved"
UNKNOWN_STATUS = "unknown"  # the only status of a judgement with no earlier walk (rule changes)
# |displacement - (partner centre - own centre)| per component, relative: at most this x (1 + |own centre|)
DISPLACEMENT_TOLERANCE = 1e-6

# Every rule a map file obeys, in the order ``lmap validate`` checks them; the first broken one is reported as
# "... (rule: NAME)". docs/map-format.md lists the same rules with the same words (tests/test_mapfuzz.py checks).
RULES: tuple[tuple[str, str], ...] = (
    ("file", "the file exists, is a regular file and an SQLite 3 database, and is not truncated: its size is a whole "
             "number of pages and at least the page count in its header"),
    ("format", "it has the table `meta` and `meta.format` is `landmark-map`"),
    ("version", "`meta.schema_version` is text `MAJOR.MINOR` of a major this reader knows (1), and `PRAGMA "
                "user_version` is MAJOR * 1000 + MINOR"),
    ("integrity", "SQLite's `PRAGMA integrity_check` finds no damage (it also compares every index with its "
                  "table), and every query the reader makes succeeds"),
    ("tables", "every table and column of the file's minor version is there (a newer minor may add more), and each "
               "table's id column is its primary key"),
    ("meta", "the required keys are there (`format`, `schema_version`, `units`, `tool_version` and the "
             "conventions), every key and value is text, `units` is `metres` or `unscaled`, and every convention "
             "has its fixed value"),
    ("types", "every value has its column's type (INTEGER: an integer; REAL: a real or an integer; TEXT: text; "
              "BLOB: a blob), and NULL is only in `keyframes.timestamp`, `landmarks.normal_*`, `walks.source`, "
              "`landmark_changes.partner_id` and `landmark_changes.displacement_*` (SQLite stores NaN as NULL, so a "
              "NaN elsewhere is refused here)"),
    ("text", "all text is valid UTF-8; outside `meta` it has no control characters, `keyframes.name`, "
             "`build_options.value` and `walks.source` are not empty, and `cameras.model`, `landmarks.kind`, "
             "`landmarks.colour_name`, `landmark_edges.kind`, `build_options.section`, `build_options.name`, "
             "`walks.label` and `landmark_changes.status` are one word (not empty, no spaces)"),
    ("blobs", "every blob has its exact size (Blob layouts below; `cameras.params` 8 bytes per parameter of the "
              "model)"),
    ("finite", "no REAL value and no element of a float blob is NaN or infinite"),
    ("colours", "`landmark_points.red`, `green` and `blue` are 0..255"),
    ("integers", "every other INTEGER (ids, references, counts, `frame_index`, widths and heights) is "
                 "0..2147483647 (2^31 - 1)"),
    ("magnitudes", "every REAL but `keyframes.timestamp`, and every element of `cameras.params`, "
                   "`keyframes.world_from_cam` and `landmarks.axes`, is at most 1e9 in absolute value"),
    ("non-negative", "`landmarks.extent_x`, `extent_y`, `extent_z` and `size`, `landmark_views.distance`, "
                     "`landmark_edges.weight` and `distance` are >= 0"),
    ("camera", "`cameras.model` is one of the COLMAP models above, `width` and `height` are >= 1, and its focal "
               "lengths (f, or fx and fy: the first one or two parameters) are > 0"),
    ("poses", "`keyframes.world_from_cam` is rigid: bottom row 0 0 0 1, and a rotation block R with "
              "|R^T R - I| <= 1e-6 per element and determinant +1"),
    ("axes", "`landmarks.axes` is a rotation in the same sense (orthonormal columns, right-handed)"),
    ("normals", "`landmarks.normal_x`, `normal_y`, `normal_z` are all NULL or all set, and a `planar` or "
                "`ground` landmark has one"),
    ("unit vectors", "every landmark normal and every `landmark_views` bearing has length 1 (within 1e-6)"),
    ("histograms", "every HSV histogram bin is in 0..1 and the 256 bins sum to 1 (within 1e-3)"),
    ("boxes", "`box_x0 <= box_x1` and `box_y0 <= box_y1` in `landmark_views` and `patches`"),
    ("patches", "`patches.png` is at most 3 x 4096^2 + 2^20 bytes and a PNG whose header, read before any decoding, says 8-bit RGB (colour type 2), "
                "not interlaced, width and height 1..4096 and equal to the row's `width` and `height`; its chunks "
                "are whole with correct CRCs, its only critical chunks IHDR, PLTE, IDAT and IEND (last), and its "
                "image data inflates to exactly height x (1 + 3 x width) bytes with valid row filters (inflated "
                "in bounded steps, never past that size)"),
    ("unique", "keyframe names are unique, and so is (`kind`, `landmark_a`, `landmark_b`) in `landmark_edges`, "
               "(`section`, `name`) in `build_options`, `label` in `walks`, (`landmark_id`, `walk_id`) in "
               "`landmark_walks` and in `landmark_evidence`, and `landmark_id` in `landmark_changes`"),
    ("references", "every reference resolves (the arrows in the tables below) and no edge joins a landmark to "
                   "itself"),
    ("ground", "at most one landmark is of kind `ground`, and no view, patch or edge refers to it"),
    ("walks", "no `walks.label` holds `/`; in a map of two or more walks every keyframe is named `LABEL/IMAGE` "
              "(IMAGE not empty) with its own walk's label; `landmark_walks` has exactly one row for each landmark "
              "and walk of its views, and its `num_views` is the number of that landmark's views in that walk's "
              "keyframes"),
    ("options", "every `build_options.value` is JSON text of at most 1000 characters holding one finite number, "
                "`true`, `false` or a string; an option of the Build options table has its type there and lies in "
                "its range (an unknown section or name is allowed)"),
    ("changes", "no `landmark_evidence` or `landmark_changes` row is the ground's; in `landmark_evidence` `found` "
                "<= `expected`; every `landmark_changes` row has the same `since_walk_id` and a `status` of "
                "`stable`, `gone`, `new`, `moved` or `unknown`; a `moved` row has a `partner_id` (another "
                "landmark, whose row is `moved` with this one as its partner) and a displacement equal to the "
                "partner's centre minus its own (per component within 1e-6 x (1 + the length of its centre)); any "
                "other row has neither; in a map of two or more walks, when `since_walk_id` is the first walk "
                "(every walk judged, nothing to compare with) every `status` is `unknown` (localization ignores "
                "such a judgement in any map)"),
)
RULE_NAMES = tuple(name for name, _ in RULES)

# Tables in dependency order (a table only references tables before it).
TABLES = ("meta", "cameras", "walks", "keyframes", "landmarks", "landmark_points", "point_descriptors",
          "landmark_views", "patches", "landmark_edges", "build_options", "landmark_walks", "landmark_evidence",
          "landmark_changes")

# The minor version that added a table; a file of an older minor does not have it (and is still valid).
TABLE_SINCE_MINOR: dict[str, int] = {"point_descriptors": 1, "build_options": 3, "walks": 4, "landmark_walks": 4,
                                     "landmark_evidence": 5, "landmark_changes": 5}
# The minor version that added a column to a table older than it (a file of an older minor lacks the column).
COLUMN_SINCE_MINOR: dict[tuple[str, str], int] = {("keyframes", "walk_id"): 4}


def tables_of_version(minor: int) -> tuple[str, ...]:
    """The tables a file of ``SCHEMA_MAJOR.minor`` has (a newer minor's extra tables are not looked at)."""
    return tuple(t for t in TABLES if TABLE_SINCE_MINOR.get(t, 0) <= minor)


def column_of_version(table: str, column: str, minor: int) -> bool:
    """Whether a file of ``SCHEMA_MAJOR.minor`` has ``table.column`` (its table's own minor decides first)."""
    return TABLE_SINCE_MINOR.get(table, 0) <= minor and COLUMN_SINCE_MINOR.get((table, column), 0) <= minor

SCHEMA_SQL = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL
);

CREATE TABLE cameras (
    camera_id INTEGER PRIMARY KEY,
    model     TEXT NOT NULL,
    width     INTEGER NOT NULL CHECK (width > 0),
    height    INTEGER NOT NULL CHECK (height > 0),
    params    BLOB NOT NULL
);

CREATE TABLE walks (
    walk_id   INTEGER PRIMARY KEY,
    label     TEXT NOT NULL UNIQUE,
    source    TEXT,
    frames    INTEGER NOT NULL CHECK (frames >= 0),
    component INTEGER NOT NULL CHECK (component >= 0)
);

CREATE TABLE keyframes (
    keyframe_id    INTEGER PRIMARY KEY,
    name           TEXT NOT NULL UNIQUE,
    frame_index    INTEGER NOT NULL,
    camera_id      INTEGER NOT NULL REFERENCES cameras (camera_id),
    timestamp      REAL,
    world_from_cam BLOB NOT NULL,
    walk_id        INTEGER NOT NULL DEFAULT 1 REFERENCES walks (walk_id)
);
CREATE INDEX keyframes_by_walk ON keyframes (walk_id);

CREATE TABLE landmarks (
    landmark_id   INTEGER PRIMARY KEY,
    kind          TEXT NOT NULL,
    center_x      REAL NOT NULL,
    center_y      REAL NOT NULL,
    center_z      REAL NOT NULL,
    axes          BLOB NOT NULL,
    extent_x      REAL NOT NULL CHECK (extent_x >= 0),
    extent_y      REAL NOT NULL CHECK (extent_y >= 0),
    extent_z      REAL NOT NULL CHECK (extent_z >= 0),
    normal_x      REAL,
    normal_y      REAL,
    normal_z      REAL,
    colour_name   TEXT NOT NULL,
    hsv_histogram BLOB NOT NULL,
    size          REAL NOT NULL CHECK (size >= 0),
    num_views     INTEGER NOT NULL CHECK (num_views >= 0),
    CHECK ((normal_x IS NULL) = (normal_y IS NULL) AND (normal_y IS NULL) = (normal_z IS NULL))
);

CREATE TABLE landmark_points (
    point_id         INTEGER PRIMARY KEY,
    landmark_id      INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    x                REAL NOT NULL,
    y                REAL NOT NULL,
    z                REAL NOT NULL,
    red              INTEGER NOT NULL CHECK (red BETWEEN 0 AND 255),
    green            INTEGER NOT NULL CHECK (green BETWEEN 0 AND 255),
    blue             INTEGER NOT NULL CHECK (blue BETWEEN 0 AND 255),
    descriptor       BLOB NOT NULL,
    num_observations INTEGER NOT NULL CHECK (num_observations >= 0)
);
CREATE INDEX landmark_points_by_landmark ON landmark_points (landmark_id);

CREATE TABLE point_descriptors (
    descriptor_id INTEGER PRIMARY KEY,
    point_id      INTEGER NOT NULL REFERENCES landmark_points (point_id),
    descriptor    BLOB NOT NULL
);
CREATE INDEX point_descriptors_by_point ON point_descriptors (point_id);

CREATE TABLE landmark_views (
    view_id     INTEGER PRIMARY KEY,
    landmark_id INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    keyframe_id INTEGER NOT NULL REFERENCES keyframes (keyframe_id),
    box_x0      REAL NOT NULL,
    box_y0      REAL NOT NULL,
    box_x1      REAL NOT NULL,
    box_y1      REAL NOT NULL,
    num_points  INTEGER NOT NULL CHECK (num_points >= 0),
    bearing_x   REAL NOT NULL,
    bearing_y   REAL NOT NULL,
    bearing_z   REAL NOT NULL,
    distance    REAL NOT NULL CHECK (distance >= 0)
);
CREATE INDEX landmark_views_by_landmark ON landmark_views (landmark_id);
CREATE INDEX landmark_views_by_keyframe ON landmark_views (keyframe_id);

CREATE TABLE patches (
    patch_id      INTEGER PRIMARY KEY,
    landmark_id   INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    keyframe_id   INTEGER NOT NULL REFERENCES keyframes (keyframe_id),
    box_x0        REAL NOT NULL,
    box_y0        REAL NOT NULL,
    box_x1        REAL NOT NULL,
    box_y1        REAL NOT NULL,
    width         INTEGER NOT NULL CHECK (width > 0),
    height        INTEGER NOT NULL CHECK (height > 0),
    png           BLOB NOT NULL,
    hsv_histogram BLOB NOT NULL,
    num_merged    INTEGER NOT NULL CHECK (num_merged >= 0)
);
CREATE INDEX patches_by_landmark ON patches (landmark_id);

CREATE TABLE landmark_edges (
    edge_id    INTEGER PRIMARY KEY,
    kind       TEXT NOT NULL,
    landmark_a INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    landmark_b INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    weight     REAL NOT NULL,
    offset_x   REAL NOT NULL,
    offset_y   REAL NOT NULL,
    offset_z   REAL NOT NULL,
    offset_a_x REAL NOT NULL,
    offset_a_y REAL NOT NULL,
    offset_a_z REAL NOT NULL,
    distance   REAL NOT NULL CHECK (distance >= 0),
    UNIQUE (kind, landmark_a, landmark_b),
    CHECK (landmark_a != landmark_b)
);
CREATE INDEX landmark_edges_by_a ON landmark_edges (landmark_a);
CREATE INDEX landmark_edges_by_b ON landmark_edges (landmark_b);

CREATE TABLE build_options (
    option_id INTEGER PRIMARY KEY,
    section   TEXT NOT NULL,
    name      TEXT NOT NULL,
    value     TEXT NOT NULL,
    UNIQUE (section, name)
);

CREATE TABLE landmark_walks (
    landmark_walk_id INTEGER PRIMARY KEY,
    landmark_id      INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    walk_id          INTEGER NOT NULL REFERENCES walks (walk_id),
    num_views        INTEGER NOT NULL CHECK (num_views >= 1),
    UNIQUE (landmark_id, walk_id)
);
CREATE INDEX landmark_walks_by_walk ON landmark_walks (walk_id);

CREATE TABLE landmark_evidence (
    landmark_evidence_id INTEGER PRIMARY KEY,
    landmark_id          INTEGER NOT NULL REFERENCES landmarks (landmark_id),
    walk_id              INTEGER NOT NULL REFERENCES walks (walk_id),
    expected             INTEGER NOT NULL CHECK (expected >= 0),
    found                INTEGER NOT NULL CHECK (found >= 0 AND found <= expected),
    UNIQUE (landmark_id, walk_id)
);
CREATE INDEX landmark_evidence_by_walk ON landmark_evidence (walk_id);

CREATE TABLE landmark_changes (
    landmark_change_id INTEGER PRIMARY KEY,
    landmark_id        INTEGER NOT NULL UNIQUE REFERENCES landmarks (landmark_id),
    since_walk_id      INTEGER NOT NULL REFERENCES walks (walk_id),
    status             TEXT NOT NULL,
    partner_id         INTEGER REFERENCES landmarks (landmark_id),
    displacement_x     REAL,
    displacement_y     REAL,
    displacement_z     REAL
);
"""

PRIMARY_KEYS: dict[str, str] = {
    "meta": "key",
    "cameras": "camera_id",
    "keyframes": "keyframe_id",
    "landmarks": "landmark_id",
    "landmark_points": "point_id",
    "point_descriptors": "descriptor_id",
    "landmark_views": "view_id",
    "patches": "patch_id",
    "landmark_edges": "edge_id",
    "build_options": "option_id",
    "walks": "walk_id",
    "landmark_walks": "landmark_walk_id",
    "landmark_evidence": "landmark_evidence_id",
    "landmark_changes": "landmark_change_id",
}


@dataclass(frozen=True)
class Reference:
    """``table.column`` holds an id of ``parent.parent_column`` (checked by the validator, and declared as a
    foreign key in the SQL so that SQLite tools show the relation)."""

    table: str
    column: str
    parent: str
    parent_column: str


REFERENCES: tuple[Reference, ...] = (
    Reference("keyframes", "camera_id", "cameras", "camera_id"),
    Reference("landmark_points", "landmark_id", "landmarks", "landmark_id"),
    Reference("point_descriptors", "point_id", "landmark_points", "point_id"),
    Reference("landmark_views", "landmark_id", "landmarks", "landmark_id"),
    Reference("landmark_views", "keyframe_id", "keyframes", "keyframe_id"),
    Reference("patches", "landmark_id", "landmarks", "landmark_id"),
    Reference("patches", "keyframe_id", "keyframes", "keyframe_id"),
    Reference("landmark_edges", "landmark_a", "landmarks", "landmark_id"),
    Reference("landmark_edges", "landmark_b", "landmarks", "landmark_id"),
    Reference("keyframes", "walk_id", "walks", "walk_id"),
    Reference("landmark_walks", "landmark_id", "landmarks", "landmark_id"),
    Reference("landmark_walks", "walk_id", "walks", "walk_id"),
    Reference("landmark_evidence", "landmark_id", "landmarks", "landmark_id"),
    Reference("landmark_evidence", "walk_id", "walks", "walk_id"),
    Reference("landmark_changes", "landmark_id", "landmarks", "landmark_id"),
    Reference("landmark_changes", "since_walk_id", "walks", "walk_id"),
    Reference("landmark_changes", "partner_id", "landmarks", "landmark_id"),
)


# ------------------------------------------------------------------------------------ build options (since 1.3)
# The options a map was built with that a reader must repeat to use it (the localizer's query detector, its SIFT
# and its patch test), one row per option: section, the option's name in lmap's options dataclass, JSON value.
BUILD_OPTION_SECTIONS = ("detector", "features", "patches")
BUILD_OPTION_VALUE_MAX_CHARS = 1000  # a value is one number, boolean or short word


@dataclass(frozen=True)
class OptionSpec:
    """A build option lmap knows (rule ``options``): its JSON type and range. ``kind``: ``int`` (a JSON integer),
    ``float`` (any JSON number), ``bool`` (true or false) or ``word`` (a string among ``choices``)."""

    section: str
    name: str
    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # the value must be > low (not >=)
    high_open: bool = False  # the value must be < high (not <=)
    odd: bool = False  # an odd integer
    choices: tuple[str, ...] = ()

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (a parsed JSON scalar) for this option, or None."""
        is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if self.kind == "bool":
            return None if isinstance(value, bool) else "is not true or false"
        if self.kind == "word":
            if value not in self.choices:
                return f"is not one of {', '.join(self.choices)}"
            return None
        if not is_number or (self.kind == "int" and not isinstance(value, int)):
            return "is not an integer" if self.kind == "int" else "is not a number"
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return f"is below {'or at ' if self.low_open else ''}{_number_text(self.low)}"
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            return f"is above {'or at ' if self.high_open else ''}{_number_text(self.high)}"
        if self.odd and value % 2 != 1:
            return "is not odd"
        return None

    def range_text(self) -> str:
        """The allowed values, as docs/map-format.md's Build options table writes them."""
        if self.kind == "bool":
            return "true, false"
        if self.kind == "word":
            return ", ".join(f"`{c}`" for c in self.choices)
        low = "" if self.low is None else f"{'>' if self.low_open else '>='} {_number_text(self.low)}"
        high = "" if self.high is None else f"{'<' if self.high_open else '<='} {_number_text(self.high)}"
        return " and ".join(p for p in (low, high) if p) + (", odd" if self.odd else "")


def _number_text(value: float) -> str:
    """1000000 as 1000000 (not 1e+06), 0.5 as 0.5."""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def _detector(name: str, kind: str, low=None, high=None, **kwargs) -> OptionSpec:
    return OptionSpec("detector", name, kind, low, high, **kwargs)


# The bounds are the options' own checks (DetectorOptions.validate, LandmarkOptions.validate, what pycolmap's SIFT
# accepts) closed by an upper bound far above any useful value, so that a hostile map cannot make the localizer's
# detector or SIFT allocate without limit. tests/test_map_options.py checks them against the dataclasses.
BUILD_OPTIONS: tuple[OptionSpec, ...] = (
    _detector("detection_interval", "int", 1, 1000),
    _detector("pyramid_min_size", "int", 8, 256),
    _detector("pyramid_sigma", "float", 0, 10),
    _detector("fast_type", "word", choices=("10_16", "9_16", "7_12", "5_8")),
    _detector("fast_threshold", "int", 0, 255),
    _detector("fast_nonmax_suppression", "bool"),
    _detector("lk_window", "int", 3, 63, odd=True),
    _detector("lk_max_iterations", "int", 1, 100),
    _detector("lk_epsilon", "float", 0, 100),
    _detector("lk_weights", "word", choices=("uniform", "log")),
    _detector("lk_min_eigen_threshold", "float", 0, 1),
    _detector("lk_refine_to_level0", "bool"),
    _detector("inherit_track_ids", "bool"),
    _detector("track_id_match_radius", "float", 0, 100),
    _detector("saliency_downscale", "int", 1, 100),
    _detector("saliency_scale_offset", "int", 0, 16),
    _detector("normalise_outliers", "int", 0, 1000),
    _detector("saliency_threshold", "float", 0, 1, high_open=True),
    _detector("cluster_join_distance", "float", 0, 1000, low_open=True),
    _detector("cluster_distance", "word", choices=("nearest_member", "centre")),
    _detector("cluster_merge", "bool"),
    _detector("min_cluster_cells", "int", 0, 1_000_000),
    _detector("box_shrink", "float", 0, 1, high_open=True),
    _detector("min_box_size", "float", 0, 100_000),
    OptionSpec("features", "max_num_features", "int", 1, 100_000),
    OptionSpec("features", "sift_peak_threshold", "float", 0, 1, low_open=True),
    OptionSpec("patches", "patch_histogram_min", "float", 0, 1),
    OptionSpec("patches", "patch_ncc_min", "float", 0, 1, low_open=True),
    OptionSpec("patches", "patch_ncc_size", "int", 4, 64),  # size^2 floats per stored patch in memory
    OptionSpec("patches", "patch_linkage", "word", choices=("complete", "average", "single")),
)
BUILD_OPTION_SPECS: dict[tuple[str, str], OptionSpec] = {(o.section, o.name): o for o in BUILD_OPTIONS}
