"""Pose2Sim / Anipose camera-group TOML, read and written.

One table per camera with `name`, `size = [w, h]`, `matrix` (3x3 K), `distortions` (k1 k2 p1 p2,
or five with k3), `rotation` (Rodrigues, world to camera), `translation` (world to camera) and
`fisheye`; plus a `[metadata]` table. Table keys vary between tools (`[cam_01]`, `[int_cam01_img]`,
`[cam01]`): the camera is its `name` field, falling back to the table key when it has none.

The writer lays files out like Pose2Sim's and prints every float with Python's shortest round-trip
repr, so write -> read -> write gives the same bytes and the same floats.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import tomli_w

from harvest_tasks.geometry.camera import Camera, CameraGroup
from harvest_tasks.session.calibration._fields import camera_from_fields, where
from harvest_tasks.session.calibration.errors import CalibrationError

METADATA_KEY = "metadata"
DEFAULT_METADATA = {"adjusted": False, "error": 0.0}
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def parse_toml_calibration(text: str, source: str | Path = "<toml>") -> CameraGroup:
    """A camera group from TOML text; `source` names it in error messages."""
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"{source}: not valid TOML: {err}") from None
    cameras = []
    metadata: dict[str, object] = {}
    for key, table in document.items():
        if key == METADATA_KEY:
            if not isinstance(table, dict):
                raise CalibrationError(f"{source}: [metadata] must be a table, got {table!r}")
            metadata = table
            continue
        if not isinstance(table, dict):
            raise CalibrationError(f"{source}: top-level key {key!r} is not a camera table")
        name = table.get("name", key)
        cameras.append(camera_from_fields(source, name, table))
    if not cameras:
        raise CalibrationError(f"{source}: no camera tables")
    try:
        return CameraGroup(cameras, metadata)
    except ValueError as err:
        raise CalibrationError(f"{source}: {err}") from None


def read_toml_calibration(path: str | Path) -> CameraGroup:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read: {err}") from None
    return parse_toml_calibration(text, path)


def _string(value: str) -> str:
    # JSON string escapes are a subset of TOML basic-string escapes; DEL must be escaped too.
    return json.dumps(value).replace("\x7f", "\\u007f")


def _float(value: float) -> str:
    return repr(float(value))


def _vector(values) -> str:
    return "[ " + ", ".join(_float(v) for v in values) + "]"


def _table_keys(group: CameraGroup) -> list[str]:
    """The camera's name where it is a bare key, else a generated `camera_<i>` that collides with
    nothing (a camera named "metadata" must not become the metadata table)."""
    taken = set(group.names) | {METADATA_KEY}
    keys = []
    for i, name in enumerate(group.names, start=1):
        if _BARE_KEY.match(name) and name != METADATA_KEY:
            keys.append(name)
            continue
        key, suffix = f"camera_{i:02d}", 0
        while key in taken:
            suffix += 1
            key = f"camera_{i:02d}_{suffix}"
        taken.add(key)
        keys.append(key)
    return keys


def format_camera_table(key: str, camera: Camera) -> str:
    spec = camera.to_spec()
    return (
        f"[{key}]\n"
        f"name = {_string(spec.name)}\n"
        f"size = [ {spec.size[0]}, {spec.size[1]}]\n"
        f"matrix = [ {', '.join(_vector(row) for row in spec.matrix)}]\n"
        f"distortions = {_vector(spec.distortions)}\n"
        f"rotation = {_vector(spec.rotation)}\n"
        f"translation = {_vector(spec.translation)}\n"
        f"fisheye = {'true' if spec.fisheye else 'false'}\n"
    )


def format_toml_calibration(group: CameraGroup) -> str:
    """The TOML text of a camera group (metadata defaults: adjusted = false, error = 0.0)."""
    tables = [format_camera_table(key, camera) for key, camera in zip(_table_keys(group), group)]
    metadata = {**DEFAULT_METADATA, **group.metadata}
    try:
        tables.append(tomli_w.dumps({METADATA_KEY: metadata}))
    except TypeError as err:
        raise CalibrationError(f"metadata cannot be written as TOML: {err}") from None
    return "\n".join(tables)


def save_calibration_toml(group: CameraGroup, path: str | Path) -> Path:
    """Write `group` as a Pose2Sim/Anipose TOML file; returns the path."""
    path = Path(path)
    text = format_toml_calibration(group)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"{where(path)}: cannot write: {err}") from None
    return path
