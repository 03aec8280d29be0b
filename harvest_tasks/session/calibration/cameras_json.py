"""`cameras.json`: a list of {name, size, matrix, distortions, rotation, translation} objects,
conventions as in the TOML (Rodrigues rotation and translation, world to camera). An object
{"cameras": [...], "metadata": {...}} is read too. Floats are written with their shortest
round-trip repr, so write -> read -> write is exact.
"""

from __future__ import annotations

import json
from pathlib import Path

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.session.calibration._fields import camera_from_fields, read_json_document, where
from harvest_tasks.session.calibration.errors import CalibrationError


def read_cameras_json(path: str | Path) -> CameraGroup:
    path = Path(path)
    document = read_json_document(path)
    metadata: dict = {}
    if isinstance(document, dict):
        metadata = document.get("metadata", {})
        if not isinstance(metadata, dict):
            raise CalibrationError(f"{where(path, field='metadata')}: expected an object")
        if "cameras" not in document:
            raise CalibrationError(f"{where(path, field='cameras')}: missing")
        document = document["cameras"]
    if not isinstance(document, list) or not document:
        raise CalibrationError(f"{path}: expected a non-empty list of camera objects")
    cameras = []
    for index, entry in enumerate(document):
        if not isinstance(entry, dict):
            raise CalibrationError(f"{where(path, f'#{index + 1}')}: expected an object, got {entry!r}")
        if "name" not in entry:
            raise CalibrationError(f"{where(path, f'#{index + 1}', 'name')}: missing")
        cameras.append(camera_from_fields(path, entry["name"], entry))
    try:
        return CameraGroup(cameras, metadata)
    except ValueError as err:
        raise CalibrationError(f"{path}: {err}") from None


def format_cameras_json(group: CameraGroup) -> str:
    entries = []
    for camera in group:
        spec = camera.to_spec()
        entries.append({
            "name": spec.name,
            "size": list(spec.size),
            "matrix": [list(row) for row in spec.matrix],
            "distortions": list(spec.distortions),
            "rotation": list(spec.rotation),
            "translation": list(spec.translation),
        })
    return json.dumps(entries, indent=2) + "\n"


def write_cameras_json(group: CameraGroup, path: str | Path) -> Path:
    path = Path(path)
    try:
        path.write_text(format_cameras_json(group), encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"{path}: cannot write: {err}") from None
    return path
