"""Camera calibration input, converted once to COLMAP's conventions.

Sources:

* ``--calibration FILE``: a 3x3 K text file, an OpenCV FileStorage YAML/XML (``camera_matrix``,
  ``distortion_coefficients``, optional ``image_width``/``image_height``), or a ROS ``camera_info`` YAML
  (``camera_matrix``/``K``, ``distortion_model``, ``distortion_coefficients``/``D``). All three are in the
  OpenCV/ROS pixel convention: the centre of the top-left pixel is (0, 0).
* ``--camera "MODEL WIDTH HEIGHT p1,p2,..."``: COLMAP's model name and parameter order, taken as COLMAP
  writes them (its own ``--ImageReader.camera_params``): the centre of the top-left pixel is (0.5, 0.5).
* nothing: the focal length is guessed (1.2 x the larger side, COLMAP's default) and refined by pycolmap.

COLMAP puts the top-left pixel centre at (0.5, 0.5), so OpenCV principal points get +0.5 here and only
here (:func:`from_opencv`); :meth:`CameraModel.opencv_K` gives them back for OpenCV code.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapper.errors import InputError
from mapper.inputs import read_text_input

# COLMAP camera models and their parameter names, in COLMAP's order (src/colmap/sensor/models.h).
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "FOV": ("fx", "fy", "cx", "cy", "omega"),
    "SIMPLE_RADIAL_FISHEYE": ("f", "cx", "cy", "k"),
    "RADIAL_FISHEYE": ("f", "cx", "cy", "k1", "k2"),
    "THIN_PRISM_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
}

# Default focal length guess when no calibration is given, as a multiple of the larger image side
# (COLMAP's ImageReaderOptions.default_focal_length_factor).
DEFAULT_FOCAL_FACTOR = 1.2


@dataclass(frozen=True)
class CameraModel:
    """A camera in COLMAP's model, parameter order and pixel convention (top-left pixel centre 0.5, 0.5)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    calibrated: bool  # False: a guess that SfM must refine (focal length, distortion)
    source: str  # where it came from, for the manifest: a file name, "--camera", or "estimated"

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise InputError(f"camera model {self.model!r} is not a COLMAP model; use one of "
                             f"{', '.join(CAMERA_MODELS)}")
        expected = CAMERA_MODELS[self.model]
        if len(self.params) != len(expected):
            raise InputError(f"camera model {self.model} takes {len(expected)} parameters "
                             f"({','.join(expected)}), got {len(self.params)}")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera size {self.width}x{self.height} must be positive")
        if not all(math.isfinite(p) for p in self.params):
            raise InputError(f"{self.source}: camera parameters must be finite numbers, got "
                             f"{[float(p) for p in self.params]}")
        focal = self.params[:2] if expected[1] == "fy" else self.params[:1]
        if any(f <= 0 for f in focal):
            raise InputError(f"{self.source}: camera focal length must be positive, got {[float(f) for f in focal]}")

    @property
    def param_names(self) -> tuple[str, ...]:
        return CAMERA_MODELS[self.model]

    def focal_lengths(self) -> tuple[float, float]:
        p = self.params
        return (p[0], p[1]) if self.param_names[1] == "fy" else (p[0], p[0])

    def principal_point(self) -> tuple[float, float]:
        """Principal point in COLMAP pixels (top-left pixel centre at 0.5, 0.5)."""
        names = self.param_names
        return self.params[names.index("cx")], self.params[names.index("cy")]

    def opencv_K(self) -> np.ndarray:
        """3x3 intrinsic matrix in OpenCV pixels (top-left pixel centre at 0, 0)."""
        fx, fy = self.focal_lengths()
        cx, cy = self.principal_point()
        return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])

    def opencv_distortion(self) -> np.ndarray:
        """OpenCV distortion coefficients (k1, k2, p1, p2[, k3...]) where the model maps onto them."""
        names = self.param_names
        values = dict(zip(names, self.params))
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return np.zeros(5)
        if self.model == "SIMPLE_RADIAL":
            return np.array([values["k"], 0.0, 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([values["k1"], values["k2"], 0.0, 0.0, 0.0])
        if self.model == "OPENCV":
            return np.array([values[n] for n in ("k1", "k2", "p1", "p2")] + [0.0])
        if self.model == "FULL_OPENCV":
            return np.array([values[n] for n in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")])
        raise InputError(f"camera model {self.model} has no OpenCV pinhole distortion equivalent")

    def colmap_params_text(self) -> str:
        return ",".join(repr(float(p)) for p in self.params)

    def describe(self) -> str:
        return f"{self.model} {self.width}x{self.height} " + ", ".join(
            f"{n}={v:.4g}" for n, v in zip(self.param_names, self.params))

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params),
                "param_names": list(self.param_names), "calibrated": self.calibrated, "source": self.source,
                "pixel_origin": "colmap: top-left pixel centre at (0.5, 0.5)"}

    def scaled_to(self, width: int, height: int) -> "CameraModel":
        """The same camera for frames of another size (resized frames; no crop)."""
        sx, sy = width / self.width, height / self.height
        names = self.param_names
        params = list(self.params)
        for i, n in enumerate(names):
            if n in ("fx", "cx"):
                params[i] *= sx
            elif n in ("fy", "cy"):
                params[i] *= sy
            elif n == "f":
                params[i] *= (sx + sy) / 2
        return CameraModel(model=self.model, width=width, height=height, params=tuple(params),
                           calibrated=self.calibrated, source=self.source)


def from_opencv(K: np.ndarray, distortion: np.ndarray | None, width: int, height: int, source: str,
                fisheye: bool = False) -> CameraModel:
    """Convert an OpenCV K (top-left pixel centre at 0, 0) and distortion vector to a COLMAP model.

    This is the one place where the +0.5 pixel-origin shift happens.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise InputError(f"{source}: camera matrix must be 3x3, got shape {K.shape}")
    if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[2, 0]) > 1e-12 or abs(K[2, 1]) > 1e-12 or abs(K[1, 0]) > 1e-12:
        raise InputError(f"{source}: camera matrix must look like [[fx,s,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
    if abs(K[0, 1]) > 1e-6 * max(abs(K[0, 0]), 1.0):
        raise InputError(f"{source}: a skewed camera matrix (K[0,1]={K[0, 1]}) has no COLMAP model")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    d = np.zeros(0) if distortion is None else np.asarray(distortion, dtype=float).ravel()
    if fisheye:
        k = np.zeros(4)
        k[:min(4, d.size)] = d[:4]
        return CameraModel(model="OPENCV_FISHEYE", width=width, height=height,
                           params=(fx, fy, cx, cy, *k), calibrated=True, source=source)
    if d.size == 0 or not np.any(d):
        return CameraModel(model="PINHOLE", width=width, height=height, params=(fx, fy, cx, cy),
                           calibrated=True, source=source)
    if d.size not in (4, 5, 8):
        raise InputError(f"{source}: {d.size} distortion coefficients; expected 4, 5 or 8 "
                         "(k1 k2 p1 p2 [k3 [k4 k5 k6]])")
    full = np.zeros(8)
    full[:d.size] = d
    if not np.any(full[4:]):
        return CameraModel(model="OPENCV", width=width, height=height, params=(fx, fy, cx, cy, *full[:4]),
                           calibrated=True, source=source)
    return CameraModel(model="FULL_OPENCV", width=width, height=height, params=(fx, fy, cx, cy, *full),
                       calibrated=True, source=source)


def parse_camera_string(text: str) -> CameraModel:
    """``"MODEL WIDTH HEIGHT p1,p2,..."`` in COLMAP's order and pixel convention."""
    parts = text.replace(",", " ").split()
    if len(parts) < 4:
        raise InputError(f'--camera {text!r}: expected "MODEL WIDTH HEIGHT p1,p2,...", '
                         'e.g. "PINHOLE 640 480 535.4,539.2,320.1,247.6"')
    model = parts[0].upper()
    try:
        width, height = int(parts[1]), int(parts[2])
        params = tuple(float(p) for p in parts[3:])
    except ValueError:
        raise InputError(f'--camera {text!r}: WIDTH and HEIGHT must be integers and the parameters numbers') from None
    return CameraModel(model=model, width=width, height=height, params=params, calibrated=True,
                       source="--camera")


def load_calibration(path: str | Path, width: int | None = None, height: int | None = None,
                     check_size: bool = True) -> CameraModel:
    """Read a K text file, an OpenCV FileStorage YAML/XML or a ROS camera_info YAML.

    ``width``/``height`` are the frames' size: used when the file has none, checked when it has one (unless
    ``check_size`` is off: the file's own size then wins).
    """
    path = Path(path)
    text = read_text_input(path, "calibration file")
    kind = _calibration_kind(path, text)
    if kind == "k-matrix":
        K = _parse_k_text(path, text)
        file_size = None
        distortion, fisheye = None, False
    elif kind == "opencv":
        K, distortion, file_size = _parse_opencv_storage(path)
        fisheye = False
    else:
        K, distortion, file_size, fisheye = _parse_ros_yaml(path, text)
    if check_size and file_size is not None and width is not None and (file_size != (width, height)):
        raise InputError(f"calibration {path} is for {file_size[0]}x{file_size[1]} images but the frames are "
                         f"{width}x{height}: calibrate at the recording's size or resize the frames")
    size = file_size or (width, height)
    if size[0] is None or size[1] is None:
        raise InputError(f"calibration {path} gives no image size; the frames' size is needed")
    return from_opencv(K, distortion, size[0], size[1], source=path.name, fisheye=fisheye)


def _calibration_kind(path: Path, text: str) -> str:
    head = text.lstrip()[:200]
    if path.suffix.lower() == ".xml" or head.startswith("%YAML") or "opencv-matrix" in text:
        return "opencv"
    if path.suffix.lower() in (".yaml", ".yml") or re.search(r"^\s*(camera_matrix|K|k)\s*:", text, re.M):
        return "ros"
    return "k-matrix"


def _parse_k_text(path: Path, text: str) -> np.ndarray:
    rows = [line.replace(",", " ").split() for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]
    try:
        values = [float(v) for row in rows for v in row]
    except ValueError:
        raise InputError(f"calibration {path}: a K text file holds 9 numbers (3 rows of 3)") from None
    if len(values) != 9:
        raise InputError(f"calibration {path}: a K text file holds 9 numbers (3 rows of 3), found {len(values)}")
    return np.array(values).reshape(3, 3)


def _parse_opencv_storage(path: Path) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int] | None]:
    import cv2  # local: only this parser needs OpenCV's FileStorage

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:  # a truncated XML surfaces as SystemError from the binding
        cause = error.__cause__ if isinstance(error, SystemError) and error.__cause__ is not None else error
        raise InputError(f"calibration {path}: OpenCV cannot parse it as FileStorage YAML/XML "
                         f"({_opencv_detail(cause)})") from None

    def matrix(key: str) -> np.ndarray | None:
        try:
            return storage.getNode(key).mat()
        except (cv2.error, SystemError) as error:
            raise InputError(f"calibration {path}: '{key}' is not a well-formed opencv-matrix (rows x cols must "
                             f"match the data, numbers only): {_opencv_detail(error)}") from None

    try:
        if not storage.isOpened():
            raise InputError(f"calibration {path}: OpenCV cannot open it as FileStorage YAML/XML")
        K = matrix("camera_matrix")
        if K is None:
            raise InputError(f"calibration {path}: no 'camera_matrix' entry (OpenCV calibration output has one)")
        distortion = matrix("distortion_coefficients")
        width_node, height_node = storage.getNode("image_width"), storage.getNode("image_height")
        size = None
        if not width_node.empty() and not height_node.empty():
            size = (_size_field(path, "image_width", _node_value(width_node)),
                    _size_field(path, "image_height", _node_value(height_node)))
        return _finite(path, "camera_matrix", K), None if distortion is None else _finite(
            path, "distortion_coefficients", distortion), size
    finally:
        storage.release()


def _parse_ros_yaml(path: Path, text: str) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int] | None, bool]:
    import yaml  # PyYAML: ROS camera_info files are plain YAML without OpenCV's %YAML header

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise InputError(f"calibration {path}: not valid YAML ({error})") from None
    if not isinstance(data, dict):
        raise InputError(f"calibration {path}: expected a ROS camera_info mapping")

    def matrix(*keys: str) -> np.ndarray | None:
        for key in keys:
            if key in data and data[key] is not None:
                value = data[key]
                values = value.get("data") if isinstance(value, dict) else value
                try:
                    return np.array([float(v) for v in values])
                except (TypeError, ValueError):
                    raise InputError(f"calibration {path}: '{key}' must be a list of numbers") from None
        return None

    K = matrix("camera_matrix", "K", "k")
    if K is None or K.size != 9:
        raise InputError(f"calibration {path}: no 3x3 'camera_matrix' (or 'K') with 9 numbers")
    distortion = matrix("distortion_coefficients", "D", "d")
    model = str(data.get("distortion_model", "plumb_bob")).lower()
    fisheye = ros_fisheye(model, f"calibration {path}")
    width_key = "image_width" if "image_width" in data else "width"
    height_key = "image_height" if "image_height" in data else "height"
    width, height = data.get(width_key), data.get(height_key)
    size = None
    if width is not None and height is not None:
        size = (_size_field(path, width_key, width), _size_field(path, height_key, height))
    distortion = None if distortion is None else _finite(path, "distortion_coefficients", distortion)
    return _finite(path, "camera_matrix", K).reshape(3, 3), distortion, size, fisheye


def ros_fisheye(model: str, where: str) -> bool:
    """Whether a ROS ``distortion_model`` is the fisheye one; refuses a model lmap cannot convert."""
    if model not in ("plumb_bob", "rational_polynomial", "equidistant", "fisheye", "none", ""):
        raise InputError(f"{where}: distortion_model {model!r} is not supported "
                         "(plumb_bob, rational_polynomial, equidistant)")
    return model in ("equidistant", "fisheye")


@dataclass(frozen=True)
class CameraInfo:
    """A ``sensor_msgs/CameraInfo`` message as a bag carries it (OpenCV/ROS pixel convention)."""

    K: np.ndarray  # 9 numbers, row-major 3x3
    D: np.ndarray  # distortion coefficients in ROS order
    distortion_model: str  # plumb_bob | rational_polynomial | equidistant
    width: int
    height: int
    source: str  # "BAG:TOPIC", for messages and the manifest


def from_camera_info(info: CameraInfo, width: int, height: int) -> CameraModel:
    """A bag's CameraInfo for frames of ``width`` x ``height``, converted as a ROS camera_info YAML is."""
    if (info.width, info.height) != (width, height) and info.width and info.height:
        raise InputError(f"camera_info {info.source} is for {info.width}x{info.height} images but the frames are "
                         f"{width}x{height}: give --calibration or --camera for these frames")
    fisheye = ros_fisheye(info.distortion_model.lower(), f"camera_info {info.source}")
    K = np.asarray(info.K, dtype=float)
    if K.size != 9 or not np.all(np.isfinite(K)) or not np.all(np.isfinite(info.D)):
        raise InputError(f"camera_info {info.source}: K must be 9 finite numbers and D finite, got K={K.tolist()}")
    if not np.any(K):
        raise InputError(f"camera_info {info.source}: K is all zeros (an uncalibrated camera); give --calibration")
    distortion = np.asarray(info.D, dtype=float)
    if distortion.size > 8 and not np.any(distortion[8:]):
        distortion = distortion[:8]  # some drivers pad rational_polynomial to 14 zeros
    return from_opencv(K.reshape(3, 3), distortion, width, height, source=info.source, fisheye=fisheye)


def _opencv_detail(error: Exception) -> str:
    """OpenCV's error text on one line, without its source-file prefix ("OpenCV(5.1) /io/...cpp:763: error: (-212:...)")."""
    text = " ".join(str(getattr(error, "msg", None) or error).split())
    return re.sub(r"^.*?error: \(-?\d+:[^)]*\) ", "", text)


def _node_value(node):
    """An OpenCV FileNode's scalar: a number, or its text when it is a string (so the error can quote it)."""
    return node.string() if node.isString() else node.real()


def _size_field(path: Path, key: str, value) -> int:
    """An image size entry of a calibration file: a positive whole number, or an InputError naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"calibration {path}: {key} must be a whole number of pixels, got {value!r}")
    if not math.isfinite(value) or value != int(value) or not 0 < value < 1_000_000:
        raise InputError(f"calibration {path}: {key} must be a positive whole number of pixels, got {value!r}")
    return int(value)


def _finite(path: Path, key: str, values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(values)):
        raise InputError(f"calibration {path}: {key} holds a value that is not a finite number "
                         f"({values.ravel().tolist()})")
    return values


def estimated_camera(width: int, height: int) -> CameraModel:
    """A first guess for an uncalibrated camera; SfM refines focal length and radial distortion."""
    focal = DEFAULT_FOCAL_FACTOR * max(width, height)
    return CameraModel(model="SIMPLE_RADIAL", width=width, height=height,
                       params=(focal, width / 2.0, height / 2.0, 0.0), calibrated=False, source="estimated")


def resolve_camera(calibration: str | Path | None, camera: str | None, width: int, height: int,
                   carried: CameraInfo | None = None) -> CameraModel:
    """The camera for a traversal of ``width`` x ``height`` frames from the CLI's two options; else the
    calibration the traversal carries (a bag's CameraInfo); else a guess."""
    if calibration and camera:
        raise InputError("give --calibration or --camera, not both")
    if camera:
        model = parse_camera_string(camera)
        if (model.width, model.height) != (width, height):
            raise InputError(f"--camera is for {model.width}x{model.height} images but the frames are "
                             f"{width}x{height}")
        return model
    if calibration:
        return load_calibration(calibration, width, height)
    if carried is not None:
        return from_camera_info(carried, width, height)
    return estimated_camera(width, height)



def query_camera(calibration: str | Path | None, camera: str | None, default_width: int,
                 default_height: int) -> CameraModel:
    """A localization query's camera. Its size may differ from the map's; a calibration file without a
    size takes ``default_width`` x ``default_height`` (the map camera's)."""
    if calibration and camera:
        raise InputError("give --calibration or --camera, not both")
    if camera:
        return parse_camera_string(camera)
    return load_calibration(calibration, default_width, default_height, check_size=False)
