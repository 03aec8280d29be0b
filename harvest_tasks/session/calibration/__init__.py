"""Reading and writing camera calibrations: Pose2Sim/Anipose TOML, Qualisys .qca.txt,
OpenCV/EasyMocap intri.yml + extri.yml and cameras.json, all to a `CameraGroup`."""

from harvest_tasks.session.calibration.cameras_json import read_cameras_json, write_cameras_json
from harvest_tasks.session.calibration.easymocap import read_intri_extri, write_intri_extri
from harvest_tasks.session.calibration.errors import CalibrationError
from harvest_tasks.session.calibration.loading import find_calibration, load_calibration, save_calibration
from harvest_tasks.session.calibration.pose2sim_toml import (
    format_toml_calibration,
    parse_toml_calibration,
    read_toml_calibration,
    save_calibration_toml,
)
from harvest_tasks.session.calibration.qualisys import read_qca
from harvest_tasks.session.calibration.video_size import check_video_size, check_video_sizes

__all__ = [
    "CalibrationError",
    "check_video_size",
    "check_video_sizes",
    "find_calibration",
    "format_toml_calibration",
    "load_calibration",
    "parse_toml_calibration",
    "read_cameras_json",
    "read_intri_extri",
    "read_qca",
    "read_toml_calibration",
    "save_calibration",
    "save_calibration_toml",
    "write_cameras_json",
    "write_intri_extri",
]
