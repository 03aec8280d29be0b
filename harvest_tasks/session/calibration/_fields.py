"""Checks shared by the readers: raw field values -> a validated Camera, or a CalibrationError
naming the file, the camera and the field."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from harvest_tasks.geometry.camera import Camera
from storage_schemas.file_names import check_name
from harvest_tasks.session.calibration.errors import CalibrationError
from storage_schemas.camera import CameraSpec

REQUIRED_FIELDS = ("size", "matrix", "distortions", "rotation", "translation")


def where(source: str | Path, camera: str | None = None, field: str | None = None) -> str:
    parts = [str(source)]
    if camera is not None:
        parts.append(f"camera {camera!r}")
    if field is not None:
        parts.append(f"field {field!r}")
    return ": ".join(parts)


def numbers(value, shape: tuple[int, ...] | None, source, camera, field) -> np.ndarray:
    """A numeric array of the given shape (None: any 1-D length), finite, no booleans or strings."""
    def flat(v):
        if isinstance(v, (list, tuple, np.ndarray)):
            for item in v:
                yield from flat(item)
        else:
            yield v

    try:
        items = list(flat(value))
        if any(isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating))
               for v in items):
            raise TypeError
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where(source, camera, field)}: expected numbers, got {value!r}") from None
    if shape is None:
        if array.ndim != 1:
            raise CalibrationError(f"{where(source, camera, field)}: expected a list of numbers, got shape {array.shape}")
    elif array.shape != shape:
        wanted = "x".join(map(str, shape))
        raise CalibrationError(f"{where(source, camera, field)}: expected {wanted} numbers, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise CalibrationError(f"{where(source, camera, field)}: non-finite value in {array.tolist()}")
    return array


def image_size(value, source, camera, field="size") -> tuple[int, int]:
    array = numbers(value, (2,), source, camera, field)
    if not all(float(v).is_integer() and v > 0 for v in array):
        raise CalibrationError(f"{where(source, camera, field)}: expected two positive whole numbers (width, height), got {array.tolist()}")
    return int(array[0]), int(array[1])


def camera_from_fields(source: str | Path, name: str, fields: Mapping[str, object]) -> Camera:
    """Validate raw per-camera values (as read from any format) into a Camera.

    fields: size (2,), matrix (3, 3), distortions (4 or 5,), rotation (3,) Rodrigues,
    translation (3,), optional fisheye (bool).
    """
    if not isinstance(name, str) or not name:
        raise CalibrationError(f"{where(source, str(name))}: camera name must be a non-empty string")
    check_name("camera", name, where(source), error=CalibrationError)
    for key in REQUIRED_FIELDS:
        if key not in fields:
            raise CalibrationError(f"{where(source, name, key)}: missing")
    size = image_size(fields["size"], source, name)
    matrix = numbers(fields["matrix"], (3, 3), source, name, "matrix")
    distortions = numbers(fields["distortions"], None, source, name, "distortions")
    if len(distortions) not in (4, 5):
        raise CalibrationError(f"{where(source, name, 'distortions')}: expected k1 k2 p1 p2 [k3] (4 or 5 numbers), got {len(distortions)}")
    rotation = numbers(fields["rotation"], (3,), source, name, "rotation")
    translation = numbers(fields["translation"], (3,), source, name, "translation")
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise CalibrationError(f"{where(source, name, 'matrix')}: focal lengths must be positive, got fx={matrix[0, 0]}, fy={matrix[1, 1]}")
    if matrix[1, 0] != 0 or tuple(matrix[2]) != (0.0, 0.0, 1.0):
        raise CalibrationError(f"{where(source, name, 'matrix')}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {matrix.tolist()}")
    fisheye = fields.get("fisheye", False)
    if not isinstance(fisheye, (bool, np.bool_)):
        raise CalibrationError(f"{where(source, name, 'fisheye')}: expected true or false, got {fisheye!r}")
    if fisheye:
        raise CalibrationError(f"{where(source, name, 'fisheye')}: fisheye cameras are not supported")
    try:
        spec = CameraSpec(
            name=name,
            size=size,
            matrix=tuple(tuple(float(v) for v in row) for row in matrix),
            distortions=tuple(float(v) for v in distortions),
            rotation=tuple(float(v) for v in rotation),
            translation=tuple(float(v) for v in translation),
            fisheye=bool(fisheye),
        )
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or None
        message = first["msg"].removeprefix("Value error, ").removeprefix(f"camera {name!r}: ")
        raise CalibrationError(f"{where(source, name, field)}: {message}") from None
    return Camera.from_spec(spec)


def finite_float(value: str | None, source, camera, field) -> float:
    """A finite float from an attribute string (XML and the like)."""
    if value is None:
        raise CalibrationError(f"{where(source, camera, field)}: missing")
    try:
        number = float(value)
    except ValueError:
        raise CalibrationError(f"{where(source, camera, field)}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise CalibrationError(f"{where(source, camera, field)}: non-finite value {value!r}")
    return number


def read_json_document(path: Path):
    """A calibration file's JSON, or a one-line CalibrationError naming the file."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{path}: not valid JSON: {err}") from None
