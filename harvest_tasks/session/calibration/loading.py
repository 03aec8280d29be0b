"""Find and read a calibration in whatever format it comes, and write one by file name."""

from __future__ import annotations

from pathlib import Path

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.session.calibration.cameras_json import read_cameras_json, write_cameras_json
from harvest_tasks.session.calibration.easymocap import read_intri_extri, write_intri_extri
from harvest_tasks.session.calibration.errors import CalibrationError
from harvest_tasks.session.calibration.pose2sim_toml import read_toml_calibration, save_calibration_toml
from harvest_tasks.session.calibration.qualisys import read_qca

# TOML files of a Pose2Sim project or a session that are not calibrations.
NOT_CALIBRATIONS = {"config.toml", "session.toml", "pyproject.toml"}


def _is_qca(path: Path) -> bool:
    name = path.name.lower()
    return name.endswith(".qca.txt") or name.endswith(".qca")


def _candidates(directory: Path, any_toml: bool) -> list[Path]:
    """Calibration files directly in `directory`, best first. The first present of these wins:
    calibration.toml, cameras.json, intri.yml (+ extri.yml), then any *.toml (when `any_toml`),
    then *.qca.txt. Several files of the last kind found are an error (ambiguous)."""
    for name in ("calibration.toml", "cameras.json"):
        if (directory / name).is_file():
            return [directory / name]
    for name in ("intri.yml", "intri.yaml"):
        if (directory / name).is_file():
            return [directory / name]
    if any_toml:
        tomls = sorted(p for p in directory.glob("*.toml") if p.name.lower() not in NOT_CALIBRATIONS)
        if tomls:
            return tomls
    return sorted(p for p in directory.iterdir() if p.is_file() and _is_qca(p))


def find_calibration(directory: str | Path) -> Path:
    """The calibration file of a session or Pose2Sim project directory.

    Looks in the directory itself (calibration.toml, cameras.json, intri.yml + extri.yml,
    *.qca.txt), then in its `calibration/` subdirectory (Pose2Sim's layout, where any *.toml such
    as Calib_qualisys.toml also counts and is preferred over the .qca.txt it was converted from).
    """
    directory = Path(directory)
    for folder, any_toml in ((directory, False), (directory / "calibration", True)):
        if not folder.is_dir():
            continue
        found = _candidates(folder, any_toml)
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            names = ", ".join(p.name for p in found)
            raise CalibrationError(f"{folder}: several calibration files ({names}); name one")
    raise CalibrationError(
        f"{directory}: no calibration found (calibration.toml, *.qca.txt, intri.yml + extri.yml, cameras.json)"
    )


def load_calibration(path: str | Path) -> CameraGroup:
    """A camera group from a calibration file, or from the directory holding one.

    Formats by file name: *.toml (Pose2Sim/Anipose), *.qca.txt (Qualisys), intri.yml/extri.yml
    (OpenCV/EasyMocap; either names the pair), *.json (cameras.json). Raises CalibrationError.
    """
    path = Path(path)
    if path.is_dir():
        path = find_calibration(path)
    if not path.exists():
        raise CalibrationError(f"{path}: no such file or directory")
    name = path.name.lower()
    if name.endswith(".toml"):
        return read_toml_calibration(path)
    if _is_qca(path):
        return read_qca(path)
    if name.endswith(".json"):
        return read_cameras_json(path)
    if name.endswith((".yml", ".yaml")):
        if name.startswith("intri"):
            return read_intri_extri(path)
        if name.startswith("extri"):
            return read_intri_extri(path.with_name(path.name.replace("extri", "intri", 1)), path)
        raise CalibrationError(f"{path}: a YAML calibration is an intri.yml + extri.yml pair")
    try:
        with open(path, "rb") as f:
            head = f.read(256).lstrip()
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err}") from None
    if head.startswith(b"<") and b"calibration" in head:
        return read_qca(path)
    raise CalibrationError(f"{path}: unknown calibration format (expected .toml, .qca.txt, intri.yml, .json)")


def save_calibration(group: CameraGroup, path: str | Path) -> Path:
    """Write `group` in the format the path names: *.toml, *.json, or a directory / intri.yml
    (for intri.yml + extri.yml). Returns the path written (the intri.yml for the YAML pair)."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".toml"):
        return save_calibration_toml(group, path)
    if name.endswith(".json"):
        return write_cameras_json(group, path)
    if name in ("intri.yml", "extri.yml"):
        return write_intri_extri(group, path.parent)[0]
    if path.is_dir() or not path.suffix:
        return write_intri_extri(group, path)[0]
    raise CalibrationError(f"{path}: cannot write this format (use .toml, .json, or intri.yml)")
