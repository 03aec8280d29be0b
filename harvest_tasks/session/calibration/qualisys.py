"""Qualisys QTM calibration export (`.qca.txt` XML), the calibration of Pose2Sim's demo.

The conversion follows Pose2Sim's `read_qca` and `calib_qca_fun` (Pose2Sim/calibration.py, 0.10.49,
BSD-3, https://github.com/perfanalytics/pose2sim), which we checked against that version's demo
files and against an independent checkerboard calibration of the same rig (`Calib_scene.toml`):

* `<transform>`: x, y, z is the camera position in the world, in millimetres; r11..r33 are the
  rows of the world-to-camera rotation M in Qualisys' camera axes (x right, y up, z backwards).
  Pose2Sim transposes twice (`reshape(3,3).T`, then `world_to_camera_persp`) which leaves M, then
  turns the camera by pi about its x axis (`rotate_cam(ang_x=pi)`) into OpenCV's axes (y down,
  z forwards): R = diag(1, -1, -1) M, t = -R (x, y, z) / 1000 (metres).
* `<intrinsic>`: focalLengthU/V and centerPointU/V are in 1/64 pixel; the centre is on the full
  sensor, so the `<fov_video>` window's left/top offset is subtracted: c = centerPoint / 64 - left.
* Image size: (right - left + 1, bottom - top + 1) of `<fov_video>`.
* An optional `video_resolution="720p"` attribute scales everything by 720 / 1080, and a
  `binning_factor` divides, as in Pose2Sim.
* Cameras: the video cameras (model containing "video", or "none" as Pose2Sim's own exports write),
  named by `serial`, in natural order (cam2 before cam10).

Where we differ from Pose2Sim, on purpose:

* Distortions. Pose2Sim divides radialDistortion1/2 and tangentalDistortion1/2 by 64 as well, and
  drops radialDistortion3. The coefficients are dimensionless (they multiply powers of normalized
  coordinates), and in Pose2Sim's demo the raw values (k1 = -0.046, k2 = 0.140 for cam01) match the
  checkerboard calibration of the same cameras (k1 = -0.053, k2 = 0.151) while the divided ones
  (-0.0007, 0.0022) amount to almost no distortion: about 6 px of error at the image corners.
  We keep them as they are (k3 included); `pose2sim_distortions=True` reproduces Pose2Sim.
* Cameras without a `model` attribute are kept (Pose2Sim drops them).

Not converted, as in Pose2Sim: `viewrotation` (the calibration stays in the sensor's orientation;
a non-zero value is logged, see `Camera.rotated_image` for videos exported rotated) and `skew`.
"""

from __future__ import annotations

import logging
import re
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import cv2
import numpy as np

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.session.calibration._fields import camera_from_fields, finite_float, where
from harvest_tasks.session.calibration.errors import CalibrationError

logger = logging.getLogger(__name__)

SUBPIXELS_PER_PIXEL = 64
# Qualisys camera axes (y up, z backwards) to OpenCV's (y down, z forwards): pi about x.
QUALISYS_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
_ROTATION_TOLERANCE = 1e-5


def natural_key(text: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def _is_video_camera(element: ElementTree.Element) -> bool:
    model = element.get("model")
    return model is None or "video" in model.lower() or "none" in model.lower()


def _child(element: ElementTree.Element, tag: str, source, name) -> ElementTree.Element:
    child = element.find(tag)
    if child is None:
        raise CalibrationError(f"{where(source, name, tag)}: missing")
    return child


def _attribute(element: ElementTree.Element, key: str, source, name, tag: str) -> float:
    return finite_float(element.get(key), source, name, f"{tag}.{key}")


def _resolution_scale(element: ElementTree.Element, source, name) -> float:
    value = element.get("video_resolution")
    if value is None:
        return 1.0
    match = re.fullmatch(r"\s*(\d+)\s*p?\s*", value)
    if not match or int(match.group(1)) <= 0:
        raise CalibrationError(f"{where(source, name, 'video_resolution')}: expected like '1080p', got {value!r}")
    return int(match.group(1)) / 1080


def _camera_fields(element, source, name, binning_factor: float, pose2sim_distortions: bool) -> dict:
    fov = _child(element, "fov_video", source, name)
    left, top, right, bottom = (_attribute(fov, key, source, name, "fov_video") for key in ("left", "top", "right", "bottom"))
    scale = _resolution_scale(element, source, name)
    # Rounded: binning or a resolution scale can leave half pixels, which no video has.
    width = round((right - left + 1) / binning_factor * scale)
    height = round((bottom - top + 1) / binning_factor * scale)

    intrinsic = _child(element, "intrinsic", source, name)

    def value(key: str, default: float | None = None) -> float:
        if default is not None and intrinsic.get(key) is None:
            return default
        return _attribute(intrinsic, key, source, name, "intrinsic")

    focal_u = value("focalLengthU") / SUBPIXELS_PER_PIXEL / binning_factor * scale
    if intrinsic.get("focalLengthV") is None and intrinsic.get("pixelAspectRatio") is not None:
        focal_v = focal_u / value("pixelAspectRatio")
    else:
        focal_v = value("focalLengthV") / SUBPIXELS_PER_PIXEL / binning_factor * scale
    center_u = (value("centerPointU") / SUBPIXELS_PER_PIXEL / binning_factor - left) * scale
    center_v = (value("centerPointV") / SUBPIXELS_PER_PIXEL / binning_factor - top) * scale
    if value("skew", 0.0) != 0.0:
        logger.warning("%s: skew %s ignored, as Pose2Sim does", where(source, name), intrinsic.get("skew"))

    k1, k2 = value("radialDistortion1"), value("radialDistortion2")
    p1, p2 = value("tangentalDistortion1"), value("tangentalDistortion2")
    k3 = value("radialDistortion3", 0.0)
    if pose2sim_distortions:
        divisor = SUBPIXELS_PER_PIXEL * binning_factor
        distortions = [k1 / divisor, k2 / divisor, p1 / divisor, p2 / divisor]
    else:
        distortions = [k1, k2, p1, p2, k3]

    transform = _child(element, "transform", source, name)
    rows = np.array([[_attribute(transform, f"r{i}{j}", source, name, "transform") for j in (1, 2, 3)] for i in (1, 2, 3)])
    if not (np.allclose(rows @ rows.T, np.eye(3), atol=_ROTATION_TOLERANCE) and np.linalg.det(rows) > 0):
        raise CalibrationError(f"{where(source, name, 'transform')}: r11..r33 is not a rotation matrix: {rows.tolist()}")
    position = np.array([_attribute(transform, key, source, name, "transform") for key in ("x", "y", "z")]) / 1000
    rotation_matrix = QUALISYS_TO_OPENCV @ rows
    return {
        "size": [width, height],
        "matrix": [[focal_u, 0.0, center_u], [0.0, focal_v, center_v], [0.0, 0.0, 1.0]],
        "distortions": distortions,
        "rotation": cv2.Rodrigues(rotation_matrix)[0].ravel(),  # OpenCV's: no torch to load a calibration
        "translation": -rotation_matrix @ position,
    }


def read_qca(path: str | Path, binning_factor: float = 1, pose2sim_distortions: bool = False) -> CameraGroup:
    """The video cameras of a Qualisys `.qca.txt` calibration, in metres, OpenCV conventions."""
    path = Path(path)
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as err:
        raise CalibrationError(f"{path}: not valid XML: {err}") from None
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err}") from None
    if root.tag != "calibration":
        raise CalibrationError(f"{path}: root element is <{root.tag}>, expected <calibration>")
    elements = root.findall("cameras/camera")
    if not elements:
        raise CalibrationError(f"{path}: no <cameras>/<camera> elements")
    video = [e for e in elements if _is_video_camera(e)]
    if not video:
        models = sorted({e.get("model", "") for e in elements})
        raise CalibrationError(f"{path}: no video cameras (models: {models})")
    named = []
    for index, element in enumerate(video):
        name = element.get("serial")
        if not name:
            raise CalibrationError(f"{where(path, f'#{index + 1}', 'serial')}: missing")
        named.append((name, element))
    cameras = []
    for name, element in sorted(named, key=lambda item: natural_key(item[0])):
        rotation = element.get("viewrotation", "0")
        if rotation.strip() not in ("", "0"):
            logger.warning("%s: viewrotation=%s ignored (as Pose2Sim does): the calibration stays in the "
                           "sensor's orientation; for videos exported rotated use Camera.rotated_image",
                           where(path, name), rotation)
        fields = _camera_fields(element, path, name, binning_factor, pose2sim_distortions)
        cameras.append(camera_from_fields(path, name, fields))
    metadata: dict[str, object] = {"adjusted": False, "error": 0.0, "source": path.name}
    residuals = {}
    for name, element in sorted(named, key=lambda item: natural_key(item[0])):
        try:
            residuals[name] = float(element.get("avg-residual", ""))
        except ValueError:
            continue
    if residuals and all(np.isfinite(list(residuals.values()))):
        metadata["qualisys_avg_residual"] = residuals
    try:
        return CameraGroup(cameras, metadata)
    except ValueError as err:
        raise CalibrationError(f"{path}: {err}") from None
