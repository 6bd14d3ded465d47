"""Calibration input: every format, the pixel-origin conversion, and clear errors."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from mapper.camera import CAMERA_MODELS, CameraModel, load_calibration, parse_camera_string, resolve_camera
from mapper.errors import InputError

K_TEXT = "500 0 319.5\n0 510 239.5\n0 0 1\n"


def test_model_table_matches_pycolmap():
    for name, params in CAMERA_MODELS.items():
        camera = pycolmap.Camera(model=name, width=10, height=10, params=[1.0] * len(params))
        assert camera.params_info.replace(" ", "").split(",") == list(params), name


def test_k_text_shifts_principal_point_to_colmap_origin(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text(K_TEXT)
    camera = load_calibration(path, 640, 480)
    assert camera.model == "PINHOLE"
    assert camera.params == (500.0, 510.0, 320.0, 240.0)  # +0.5: top-left pixel centre (0,0) -> (0.5,0.5)
    np.testing.assert_allclose(camera.opencv_K(), np.loadtxt(path))  # and back


def test_pixel_origin_agrees_with_pycolmap_projection(tmp_path):
    """A point projected by pycolmap (COLMAP origin) lands 0.5 px right/down of OpenCV's projection."""
    import cv2

    path = tmp_path / "K.txt"
    path.write_text(K_TEXT)
    camera = load_calibration(path, 640, 480)
    colmap_camera = pycolmap.Camera(model=camera.model, width=640, height=480, params=list(camera.params))
    point = np.array([[0.3, -0.2, 2.0]])
    colmap_xy = colmap_camera.img_from_cam(point)[0]
    opencv_xy, _ = cv2.projectPoints(point, np.zeros(3), np.zeros(3), np.loadtxt(path), None)
    np.testing.assert_allclose(colmap_xy - 0.5, opencv_xy.ravel(), atol=1e-9)


def test_opencv_yaml_with_distortion(tmp_path):
    import cv2

    path = tmp_path / "calib.yaml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.write("camera_matrix", np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]))
    storage.write("distortion_coefficients", np.array([[0.1, -0.05, 0.001, 0.002, 0.0]]))
    storage.release()
    camera = load_calibration(path, 640, 480)
    assert camera.model == "OPENCV"
    np.testing.assert_allclose(camera.params, (500, 500, 320, 240, 0.1, -0.05, 0.001, 0.002))
    with pytest.raises(InputError, match="640x480 images but the frames are 320x240"):
        load_calibration(path, 320, 240)


def test_opencv_xml_full_model(tmp_path):
    import cv2

    path = tmp_path / "calib.xml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", np.array([[400.0, 0, 99.5], [0, 410.0, 79.5], [0, 0, 1]]))
    storage.write("distortion_coefficients", np.array([0.1, 0.01, 0.0, 0.0, 0.003, 0.0, 0.0, 0.0]))
    storage.release()
    camera = load_calibration(path, 200, 160)
    assert camera.model == "FULL_OPENCV" and camera.params[8] == pytest.approx(0.003)


def test_ros_camera_info(tmp_path):
    path = tmp_path / "camera_info.yaml"
    path.write_text("""image_width: 640
image_height: 480
camera_name: front
camera_matrix:
  rows: 3
  cols: 3
  data: [535.4, 0, 320.1, 0, 539.2, 247.6, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
""")
    camera = load_calibration(path, 640, 480)
    assert camera.model == "PINHOLE"
    np.testing.assert_allclose(camera.params, (535.4, 539.2, 320.6, 248.1))


def test_ros_equidistant_is_fisheye(tmp_path):
    path = tmp_path / "fisheye.yaml"
    path.write_text("width: 100\nheight: 80\nK: [50, 0, 49.5, 0, 50, 39.5, 0, 0, 1]\n"
                    "distortion_model: equidistant\nD: [0.1, 0.01, 0.001, 0.0001]\n")
    camera = load_calibration(path, 100, 80)
    assert camera.model == "OPENCV_FISHEYE" and camera.params[:4] == (50, 50, 50, 40)


def test_camera_string_is_taken_in_colmap_convention():
    camera = parse_camera_string("PINHOLE 640 480 535.4,539.2,320.1,247.6")
    assert camera.params == (535.4, 539.2, 320.1, 247.6)
    np.testing.assert_allclose(camera.opencv_K()[:2, 2], (319.6, 247.1))


@pytest.mark.parametrize("text, message", [
    ("PINHOLE 640 480 1,2,3", "takes 4 parameters"),
    ("NOPE 640 480 1,2,3,4", "not a COLMAP model"),
    ("PINHOLE 640 x 1,2,3,4", "must be integers"),
    ("PINHOLE 640 480 -5,5,3,4", "focal length must be positive"),
    ("PINHOLE", "expected"),
])
def test_camera_string_errors(text, message):
    with pytest.raises(InputError, match=message):
        parse_camera_string(text)


def test_bad_k_files(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match="9 numbers"):
        load_calibration(path, 10, 10)
    path.write_text("500 0 1\n0 500 1\n1 0 1\n")
    with pytest.raises(InputError, match="must look like"):
        load_calibration(path, 10, 10)
    with pytest.raises(InputError, match="does not exist"):
        load_calibration(tmp_path / "missing.txt", 10, 10)


def test_resolve_camera():
    estimated = resolve_camera(None, None, 540, 360)
    assert not estimated.calibrated and estimated.model == "SIMPLE_RADIAL"
    assert estimated.params[0] == pytest.approx(1.2 * 540)
    with pytest.raises(InputError, match="not both"):
        resolve_camera("K.txt", "PINHOLE 1 1 1,1,1,1", 1, 1)
    with pytest.raises(InputError, match="frames are 540x360"):
        resolve_camera(None, "PINHOLE 640 480 1,1,1,1", 540, 360)
    assert isinstance(resolve_camera(None, "PINHOLE 540 360 1,1,1,1", 540, 360), CameraModel)
