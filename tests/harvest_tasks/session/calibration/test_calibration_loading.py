"""Finding the calibration in a directory and dispatching on its format."""

import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from harvest_tasks.geometry.camera import CameraGroup, random_rig
from harvest_tasks.session.calibration import (
    CalibrationError,
    check_video_sizes,
    find_calibration,
    load_calibration,
    save_calibration,
    save_calibration_toml,
)
from tests.conftest import TEST_DATA

DATA = TEST_DATA / "calibration"


@pytest.fixture()
def rig():
    return random_rig(2, seed=0)


def test_directory_with_calibration_toml(tmp_path, rig):
    save_calibration_toml(rig, tmp_path / "calibration.toml")
    (tmp_path / "session.toml").write_text('session_id = "x"\n')
    assert find_calibration(tmp_path) == tmp_path / "calibration.toml"
    assert load_calibration(tmp_path).names == rig.names


def test_directory_with_qca_or_json(tmp_path, rig):
    shutil.copy(DATA / "pose2sim_demo_Calib.qca.txt", tmp_path / "Calib.qca.txt")
    assert load_calibration(tmp_path).names == ["cam01", "cam02", "cam03", "cam04"]
    save_calibration(rig, tmp_path / "cameras.json")
    assert load_calibration(tmp_path).names == rig.names  # cameras.json ranks above *.qca.txt


def test_pose2sim_project_layout_prefers_converted_toml(tmp_path):
    (tmp_path / "Config.toml").write_text("[project]\n")
    calibration = tmp_path / "calibration"
    calibration.mkdir()
    shutil.copy(DATA / "pose2sim_demo_Calib.qca.txt", calibration / "Calib.qca.txt")
    assert find_calibration(tmp_path) == calibration / "Calib.qca.txt"
    shutil.copy(DATA / "pose2sim_demo_Calib_qualisys.toml", calibration / "Calib_qualisys.toml")
    assert find_calibration(tmp_path) == calibration / "Calib_qualisys.toml"
    shutil.copy(DATA / "pose2sim_demo_Calib_scene.toml", calibration / "Calib_scene.toml")
    with pytest.raises(CalibrationError, match="several calibration files"):
        find_calibration(tmp_path)


def test_missing_and_unknown(tmp_path):
    with pytest.raises(CalibrationError, match="no calibration found"):
        load_calibration(tmp_path)
    with pytest.raises(CalibrationError, match="no such file"):
        load_calibration(tmp_path / "nope.toml")
    (tmp_path / "calib.txt").write_text("hello")
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_calibration(tmp_path / "calib.txt")
    (tmp_path / "other.yml").write_text("%YAML:1.0\n")
    with pytest.raises(CalibrationError, match="intri.yml \\+ extri.yml pair"):
        load_calibration(tmp_path / "other.yml")


def test_qca_is_sniffed_without_its_extension(tmp_path):
    shutil.copy(DATA / "pose2sim_demo_Calib.qca.txt", tmp_path / "calibration.xml")
    assert len(load_calibration(tmp_path / "calibration.xml")) == 4


def test_check_video_sizes_over_a_group(rig):
    sizes = {"cam01": (1920, 1080), "cam02": (1280, 720), "unknown": (1, 1)}
    warnings = check_video_sizes(rig, sizes)
    assert len(warnings) == 1
    assert "cam02" in warnings[0]


@pytest.mark.parametrize("bad", ["../../x", "sub/cam", "..", "cam\\01", "cam\n01", " cam01"])
@pytest.mark.parametrize("file_name", ["calibration.toml", "cameras.json"])  # YAML keys cannot hold them
def test_camera_name_that_is_not_a_plain_file_name_is_refused_at_load(tmp_path, rig, file_name, bad):
    renamed = CameraGroup([replace(rig.cameras[0], name=bad), rig.cameras[1]])
    path = save_calibration(renamed, tmp_path / file_name)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(str(path))
    assert f"camera name {bad!r}" in message


def test_qualisys_serial_that_is_a_path_is_refused_at_load(tmp_path):
    text = (DATA / "pose2sim_demo_Calib.qca.txt").read_text()
    path = tmp_path / "Calib.qca.txt"
    path.write_text(text.replace('serial="cam02"', 'serial="../../x"', 1))
    with pytest.raises(CalibrationError, match=r"Calib\.qca\.txt: camera name '\.\./\.\./x' contains a path separator"):
        load_calibration(path)


@pytest.mark.parametrize("calibrated_size, shown", [((640, 480), True), ((320, 248), False), ((320, 240), False)])
def test_a_run_checks_video_sizes_against_the_calibration(tmp_path, caplog, calibrated_size, shown):
    """Before anything is computed, every video's size is compared with its calibration: a resampled
    video is a warning (shown by the CLI); encoder padding at the right/bottom is only logged."""
    import logging

    import numpy as np
    from tests.conftest import write_noise_video_session

    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext
    from storage_schemas.configs import PipelineConfig

    rig = random_rig(2, radius=4.5, height=1.6, size=calibrated_size, focal=180.0, seed=1, target=(0.0, 0.0, 0.9))
    root = write_noise_video_session(tmp_path / "session", rig, 3, np.random.default_rng(0))
    ctx = HarvestContext(load_session(root), str(tmp_path / "store"), PipelineConfig())
    with caplog.at_level(logging.INFO, logger="harvest_tasks"):
        ctx.check_inputs()
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    mismatch = [r.getMessage() for r in caplog.records if "video is 320x240" in r.getMessage()]
    assert len(warnings) == (2 if shown else 0), warnings
    assert len(mismatch) == (0 if calibrated_size == (320, 240) else 2), mismatch
    assert not (tmp_path / "store").exists()  # a check, nothing written
