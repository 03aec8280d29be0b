"""Pose2Sim TOML, EasyMocap intri/extri YAML and cameras.json: reading, exact round trips, errors."""

import json
from pathlib import Path

import numpy as np
import pytest

from harvest_tasks.geometry.camera import Camera, CameraGroup, random_rig
from harvest_tasks.session.calibration import (
    CalibrationError,
    format_toml_calibration,
    load_calibration,
    parse_toml_calibration,
    read_intri_extri,
    save_calibration,
    save_calibration_toml,
)
from tests.conftest import TEST_DATA

DATA = TEST_DATA / "calibration"


def assert_same_group(a: CameraGroup, b: CameraGroup):
    assert a.names == b.names
    for x, y in zip(a, b):
        assert x.size == y.size
        for field in ("matrix", "distortions", "rotation", "translation"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=f"{x.name} {field}")


@pytest.fixture()
def rig() -> CameraGroup:
    group = random_rig(3, seed=4)
    # A k3, awkward floats and a name that is not a bare TOML key.
    odd = Camera('side "left" 1', (1280, 720), [[1000.1 / 3, 0.1, 640.0], [0, 1000.2 / 7, 360.5], [0, 0, 1]],
                 [1e-17, -0.0, 1 / 3, 2.5e-300, 0.01], [0.0, 1e-12, -2.0], [123456789.125, -1e-5, 3.0])
    return CameraGroup([*group, odd], group.metadata)


# --- TOML --------------------------------------------------------------------------------------------

def test_toml_round_trip_is_exact(tmp_path, rig):
    first = save_calibration_toml(rig, tmp_path / "a.toml").read_bytes()
    again = load_calibration(tmp_path / "a.toml")
    assert_same_group(again, rig)
    second = save_calibration_toml(again, tmp_path / "b.toml").read_bytes()
    assert first == second


def test_toml_layout_is_pose2sim_like(rig):
    text = format_toml_calibration(rig.subset(["cam01"]))
    lines = text.splitlines()
    assert lines[0] == "[cam01]"
    assert lines[1] == 'name = "cam01"'
    assert lines[2] == "size = [ 1920, 1080]"
    assert lines[4].startswith("distortions = [ ")
    assert lines[4].count(",") == 3  # k1 k2 p1 p2
    assert "fisheye = false" in lines
    assert "[metadata]" in lines
    assert "adjusted = false" in lines


def test_toml_uses_name_not_table_key():
    group = load_calibration(DATA / "pose2sim_demo_Calib_scene.toml")
    assert group.names == ["int_cam01_img", "int_cam02_img", "int_cam03_img", "int_cam04_img"]
    renamed = parse_toml_calibration((DATA / "pose2sim_demo_Calib_qualisys.toml").read_text())
    assert renamed.names == ["cam01", "cam02", "cam03", "cam04"]  # tables are [cam_1] ...
    assert renamed["cam01"].size == (1088, 1920)  # Pose2Sim writes sizes as floats
    assert renamed.metadata == {"adjusted": False, "error": 0.0}


def test_toml_camera_named_metadata_survives(tmp_path):
    group = CameraGroup([Camera("metadata", (100, 100), np.diag([80.0, 80.0, 1.0]))])
    save_calibration_toml(group, tmp_path / "m.toml")
    assert load_calibration(tmp_path / "m.toml").names == ["metadata"]


TOML_CAMERA = """[cam_01]
name = "cam01"
size = [ 1920, 1080]
matrix = [ [ 1000.0, 0.0, 960.0], [ 0.0, 1000.0, 540.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.0, 0.0, 0.0, 0.0]
rotation = [ 0.0, 0.0, 0.0]
translation = [ 0.0, 0.0, 3.0]
fisheye = false
"""


@pytest.mark.parametrize("edit,message", [
    (lambda t: t.replace("size = [ 1920, 1080]\n", ""), "camera 'cam01': field 'size': missing"),
    (lambda t: t.replace("[ 0.0, 0.0, 1.0]]", "]"), "field 'matrix': expected 3x3 numbers"),
    (lambda t: t.replace("translation = [ 0.0, 0.0, 3.0]", "translation = [ 0.0, nan, 3.0]"), "field 'translation': non-finite"),
    (lambda t: t.replace("rotation = [ 0.0, 0.0, 0.0]", 'rotation = [ 0.0, "a", 0.0]'), "field 'rotation': expected numbers"),
    (lambda t: t.replace("distortions = [ 0.0, 0.0, 0.0, 0.0]", "distortions = [ 0.0, 0.0]"), "field 'distortions': expected k1 k2 p1 p2"),
    (lambda t: t.replace("[ 0.0, 0.0, 1.0]]", "[ 0.0, 0.0, 2.0]]"), "field 'matrix': expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
    (lambda t: t.replace("1000.0, 0.0, 960.0", "-1000.0, 0.0, 960.0"), "field 'matrix': focal lengths must be positive"),
    (lambda t: t.replace("fisheye = false", "fisheye = true"), "field 'fisheye': fisheye cameras are not supported"),
    (lambda t: t.replace("size = [ 1920, 1080]", "size = [ 1920.5, 1080]"), "field 'size': expected two positive whole"),
    (lambda t: t.replace("[cam_01]", "[cam_01"), "not valid TOML"),
    (lambda t: "stray = 1\n" + t, "top-level key 'stray' is not a camera table"),
    (lambda t: t + t.replace("[cam_01]", "[cam_02]"), "camera names must be unique"),
    (lambda t: "[metadata]\nerror = 0.0\n", "no camera tables"),
])
def test_toml_errors_name_file_camera_and_field(tmp_path, edit, message):
    path = tmp_path / "calibration.toml"
    path.write_text(edit(TOML_CAMERA))
    with pytest.raises(CalibrationError) as caught:
        load_calibration(path)
    text = str(caught.value)
    assert message in text
    assert str(path) in text
    assert "\n" not in text
    assert isinstance(caught.value, ValueError)


# --- EasyMocap YAML ----------------------------------------------------------------------------------

def test_easymocap_fixture_reads(caplog):
    group = load_calibration(DATA / "easymocap" / "intri.yml")
    assert group.names == ["01", "02"]
    first, second = group
    assert first.size == (1920, 1080)
    np.testing.assert_array_equal(first.rotation, [0.1, -0.2, 0.3])  # R_ (Rodrigues) is preferred over Rot_
    np.testing.assert_array_equal(first.distortions, [-0.1, 0.02, 0.001, -0.001, 0.0])
    np.testing.assert_allclose(second.rotation_matrix, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)  # from Rot_
    assert second.size == (1280, 720)  # no H_/W_: twice the principal point, with a warning
    assert any("no H_/W_" in r.message for r in caplog.records)
    assert load_calibration(DATA / "easymocap" / "extri.yml").names == group.names


def test_easymocap_round_trip_is_exact(tmp_path, rig):
    group = rig.subset(rig.names[:3])
    intri = save_calibration(group, tmp_path / "intri.yml")
    again = read_intri_extri(intri)
    assert_same_group(again, group)
    save_calibration(again, tmp_path / "second")
    assert (tmp_path / "intri.yml").read_bytes() == (tmp_path / "second" / "intri.yml").read_bytes()
    assert (tmp_path / "extri.yml").read_bytes() == (tmp_path / "second" / "extri.yml").read_bytes()
    assert_same_group(load_calibration(tmp_path), group)  # the directory is found too


def test_easymocap_errors(tmp_path):
    (tmp_path / "intri.yml").write_text((DATA / "easymocap" / "intri.yml").read_text().replace("K_02", "Kx_02"))
    (tmp_path / "extri.yml").write_text((DATA / "easymocap" / "extri.yml").read_text())
    with pytest.raises(CalibrationError, match=r"camera '02': field 'K_02': missing"):
        load_calibration(tmp_path / "intri.yml")
    (tmp_path / "extri.yml").unlink()
    with pytest.raises(CalibrationError, match="extri.yml: no such file"):
        load_calibration(tmp_path / "intri.yml")
    (tmp_path / "extri.yml").write_text("%YAML:1.0\n---\nnames: [ [ ] ")
    with pytest.raises(CalibrationError, match="extri.yml: not a readable OpenCV"):
        load_calibration(tmp_path / "intri.yml")


# --- cameras.json ------------------------------------------------------------------------------------

def test_cameras_json_round_trip_is_exact(tmp_path, rig):
    first = save_calibration(rig, tmp_path / "cameras.json").read_bytes()
    again = load_calibration(tmp_path / "cameras.json")
    assert_same_group(again, rig)
    assert save_calibration(again, tmp_path / "again.json").read_bytes() == first
    document = json.loads(first)
    assert isinstance(document, list)
    assert set(document[0]) == {"name", "size", "matrix", "distortions", "rotation", "translation"}


def test_cameras_json_object_form_and_errors(tmp_path, rig):
    entries = json.loads((save_calibration(rig, tmp_path / "c.json")).read_text())
    (tmp_path / "o.json").write_text(json.dumps({"cameras": entries, "metadata": {"units": "m"}}))
    group = load_calibration(tmp_path / "o.json")
    assert group.metadata == {"units": "m"}
    assert group.names == rig.names
    del entries[1]["matrix"]
    (tmp_path / "bad.json").write_text(json.dumps(entries))
    with pytest.raises(CalibrationError, match=r"bad.json: camera 'cam02': field 'matrix': missing"):
        load_calibration(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("[{")
    with pytest.raises(CalibrationError, match="broken.json: not valid JSON"):
        load_calibration(tmp_path / "broken.json")
