"""OpenCV FileStorage YAML pairs as EasyMocap writes them: `intri.yml` and `extri.yml`.

intri.yml: `names` (list), `K_<name>` (3x3), `dist_<name>` (1x5; EasyVolcap writes `D_<name>`),
optional `H_<name>`, `W_<name>` (image size). extri.yml: `names`, `R_<name>` (Rodrigues 3x1)
and/or `Rot_<name>` (3x3), `T_<name>` (3x1), world to camera. Where H/W are missing the size is
taken as twice the principal point, as Pose2Sim does, with a warning.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.session.calibration._fields import camera_from_fields, numbers, where
from harvest_tasks.session.calibration.errors import CalibrationError

logger = logging.getLogger(__name__)


class _Storage:
    """A cv2.FileStorage opened for reading, with errors that name the file."""

    def __init__(self, path: Path):
        self.path = path
        if not path.is_file():
            raise CalibrationError(f"{path}: no such file")
        try:
            self.storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as err:  # the binding wraps some parse errors in SystemError
            message = str(err).strip().splitlines()[-1] if str(err).strip() else "parse error"
            raise CalibrationError(f"{path}: not a readable OpenCV YAML/XML file: {message}") from None
        if not self.storage.isOpened():
            raise CalibrationError(f"{path}: not a readable OpenCV YAML/XML file")

    def names(self) -> list[str]:
        node = self.storage.getNode("names")
        if node.empty() or node.isNone():
            raise CalibrationError(f"{where(self.path, field='names')}: missing")
        if not node.isSeq():
            raise CalibrationError(f"{where(self.path, field='names')}: expected a list of camera names")
        names = []
        for i in range(node.size()):
            item = node.at(i)
            # Names like 01 are read by YAML as numbers; EasyMocap turns them back into text.
            names.append(item.string() if item.isString() else str(int(item.real())))
        if not names:
            raise CalibrationError(f"{where(self.path, field='names')}: empty")
        return names

    def has(self, key: str) -> bool:
        node = self.storage.getNode(key)
        return not (node.empty() or node.isNone())

    def matrix(self, key: str, camera: str) -> np.ndarray:
        node = self.storage.getNode(key)
        if node.empty() or node.isNone():
            raise CalibrationError(f"{where(self.path, camera, key)}: missing")
        value = node.mat()
        if value is None:
            raise CalibrationError(f"{where(self.path, camera, key)}: not an opencv-matrix")
        return np.asarray(value, dtype=np.float64)

    def real(self, key: str, camera: str) -> float:
        node = self.storage.getNode(key)
        if not (node.isReal() or node.isInt()):
            raise CalibrationError(f"{where(self.path, camera, key)}: expected a number")
        return float(node.real())


def _extri_path(intri_path: Path) -> Path:
    return intri_path.with_name(intri_path.name.replace("intri", "extri", 1))


def read_intri_extri(intri_path: str | Path, extri_path: str | Path | None = None) -> CameraGroup:
    """A camera group from EasyMocap's intri.yml and extri.yml (extri found beside intri)."""
    intri_path = Path(intri_path)
    extri_path = Path(extri_path) if extri_path is not None else _extri_path(intri_path)
    intri, extri = _Storage(intri_path), _Storage(extri_path)
    names = intri.names()
    extri_names = set(extri.names())
    cameras = []
    for name in names:
        if name not in extri_names:
            raise CalibrationError(f"{where(extri_path, name, 'names')}: camera missing from extri")
        matrix = intri.matrix(f"K_{name}", name)
        distortion_key = f"dist_{name}" if intri.has(f"dist_{name}") or not intri.has(f"D_{name}") else f"D_{name}"
        distortions = intri.matrix(distortion_key, name).ravel()
        if intri.has(f"H_{name}") and intri.has(f"W_{name}"):
            size = [intri.real(f"W_{name}", name), intri.real(f"H_{name}", name)]
        else:
            k = numbers(matrix, (3, 3), intri_path, name, f"K_{name}")
            size = [round(2 * k[0, 2]), round(2 * k[1, 2])]
            logger.warning("%s: no H_/W_ image size: assuming %dx%d (twice the principal point)",
                           where(intri_path, name), *size)
        if extri.has(f"R_{name}"):
            rotation = extri.matrix(f"R_{name}", name).ravel()
        else:
            rotation_matrix = numbers(extri.matrix(f"Rot_{name}", name), (3, 3), extri_path, name, f"Rot_{name}")
            if not (np.allclose(rotation_matrix @ rotation_matrix.T, np.eye(3), atol=1e-6) and np.linalg.det(rotation_matrix) > 0):
                raise CalibrationError(f"{where(extri_path, name, f'Rot_{name}')}: not a rotation matrix")
            rotation = cv2.Rodrigues(rotation_matrix)[0].ravel()  # OpenCV's: no torch to load a calibration
        translation = extri.matrix(f"T_{name}", name).ravel()
        # Distortions beyond k3 (the rational model) are not supported; zeros are harmless.
        if len(distortions) > 5 and not np.any(distortions[5:]):
            distortions = distortions[:5]
        fields = {"size": size, "matrix": matrix, "distortions": distortions, "rotation": rotation,
                  "translation": translation}
        for key, wanted in (("rotation", f"R_{name}"), ("translation", f"T_{name}")):
            if np.size(fields[key]) != 3:
                raise CalibrationError(f"{where(extri_path, name, wanted)}: expected 3 numbers, got {np.size(fields[key])}")
        cameras.append(camera_from_fields(intri_path, name, fields))
    try:
        return CameraGroup(cameras)
    except ValueError as err:
        raise CalibrationError(f"{intri_path}: {err}") from None


def write_intri_extri(group: CameraGroup, directory: str | Path) -> tuple[Path, Path]:
    """Write intri.yml and extri.yml into `directory`; returns their paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    intri_path, extri_path = directory / "intri.yml", directory / "extri.yml"
    intri = cv2.FileStorage(str(intri_path), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(extri_path), cv2.FILE_STORAGE_WRITE)
    try:
        intri.write("names", group.names)
        extri.write("names", group.names)
        for camera in group:
            intri.write(f"K_{camera.name}", np.array(camera.matrix))
            intri.write(f"dist_{camera.name}", np.array(camera.distortions).reshape(1, 5))
            intri.write(f"H_{camera.name}", int(camera.size[1]))
            intri.write(f"W_{camera.name}", int(camera.size[0]))
            extri.write(f"R_{camera.name}", np.array(camera.rotation).reshape(3, 1))
            extri.write(f"Rot_{camera.name}", np.array(camera.rotation_matrix))
            extri.write(f"T_{camera.name}", np.array(camera.translation).reshape(3, 1))
    finally:
        intri.release()
        extri.release()
    return intri_path, extri_path
