"""Qualisys .qca.txt: Pose2Sim's demo file against Pose2Sim's own conversion and an independent
checkerboard calibration of the same rig, plus a handwritten file for the corner cases."""

import logging
from pathlib import Path

import numpy as np
import pytest

from harvest_tasks.session.calibration import CalibrationError, check_video_size, load_calibration, read_qca
from tests.conftest import TEST_DATA

DATA = TEST_DATA / "calibration"
DEMO_QCA = DATA / "pose2sim_demo_Calib.qca.txt"


@pytest.fixture(scope="module")
def demo():
    return read_qca(DEMO_QCA)


@pytest.mark.model
def test_demo_reads_four_portrait_cameras(demo):
    assert demo.names == ["cam01", "cam02", "cam03", "cam04"]
    assert all(c.size == (1088, 1920) for c in demo)  # fov_video 0..1087 x 0..1919
    cam01 = demo["cam01"]
    np.testing.assert_allclose(cam01.matrix, [[107599.671875 / 64, 0, 34110.316406 / 64],
                                              [0, 107588.828125 / 64, 60680.792969 / 64], [0, 0, 1]])
    np.testing.assert_array_equal(cam01.distortions, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])
    np.testing.assert_allclose(cam01.center, [1.4602323709212087, -1.9091590482454608, 1.8965058524092062], atol=1e-12)
    assert demo.metadata["qualisys_avg_residual"]["cam01"] == pytest.approx(0.402)


@pytest.mark.model
def test_demo_matches_pose2sim_conversion_in_compatibility_mode():
    ours = read_qca(DEMO_QCA, pose2sim_distortions=True)
    theirs = load_calibration(DATA / "pose2sim_demo_Calib_qualisys.toml")
    assert ours.names == theirs.names
    for a, b in zip(ours, theirs):
        assert a.size == b.size
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_array_equal(a.distortions, b.distortions)
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-14)
        np.testing.assert_allclose(a.translation, b.translation, atol=1e-14)


@pytest.mark.model
def test_demo_extrinsics_agree_with_independent_scene_calibration(demo):
    scene = load_calibration(DATA / "pose2sim_demo_Calib_scene.toml")
    for a, b in zip(demo, scene):
        assert np.linalg.norm(a.center - b.center) < 0.15  # metres
        cos_angle = (np.trace(a.rotation_matrix @ b.rotation_matrix.T) - 1) / 2
        assert np.degrees(np.arccos(min(cos_angle, 1.0))) < 3.0
        # Both put the person (near the origin, 0 to 1.8 m up) in front, upright in the image.
        head, feet = a.project(np.array([[0, 0, 1.7], [0, 0, 0]]))
        assert head[1] < feet[1]
        assert (a.depth(np.zeros((1, 3))) > 0).all()


def radial_shift_px(camera, radius):
    """Pixel displacement of the radial distortion at a normalized radius."""
    k1, k2, _, _, k3 = camera.distortions
    return camera.matrix[0, 0] * radius * (k1 * radius**2 + k2 * radius**4 + k3 * radius**6)


@pytest.mark.model
def test_raw_distortions_match_checkerboard_calibration_better_than_pose2sim(demo):
    # Why we do not divide the distortions by 64 as Pose2Sim does: the checkerboard calibration of
    # the same lenses shows about -3 px of barrel distortion at radius 0.4; the raw qca
    # coefficients reproduce it, the divided ones leave almost none.
    scene = load_calibration(DATA / "pose2sim_demo_Calib_scene.toml")
    divided = read_qca(DEMO_QCA, pose2sim_distortions=True)
    for raw, checker, pose2sim in zip(demo, scene, divided):
        for radius in (0.2, 0.4):
            reference = radial_shift_px(checker, radius)
            assert abs(radial_shift_px(raw, radius) - reference) < 0.6
            assert abs(radial_shift_px(pose2sim, radius)) < 0.05
        assert abs(radial_shift_px(checker, 0.4)) > 2.5


@pytest.mark.model
def test_demo_videos_are_narrower_than_calibrated(demo):
    # The demo videos are 1080x1920: a warning, not an error, and the calibration is kept.
    warning = check_video_size(demo["cam01"], (1080, 1920))
    assert warning
    assert "1080x1920" in warning
    assert "1088x1920" in warning
    assert "cropping" in warning
    assert check_video_size(demo["cam01"], (1088, 1920)) is None
    assert "resized" in check_video_size(demo["cam01"], (544, 960))
    assert "cropped" in check_video_size(demo["cam01"], (1000, 1000))


def test_handwritten_window_offset_resolution_and_marker_cameras(caplog):
    with caplog.at_level(logging.WARNING):
        group = read_qca(DATA / "handwritten.qca.txt")
    assert group.names == ["2", "10"]  # natural order; the Miqus M3 marker camera is skipped
    ten = group["10"]
    assert ten.size == (1920, 1080)  # fov_video 8..1927 x 4..1083
    np.testing.assert_allclose(ten.matrix, [[1000, 0, 968 - 8], [0, 1001, 544 - 4], [0, 0, 1]])
    np.testing.assert_array_equal(ten.distortions, [-0.1, 0.05, 0.001, -0.002, 0.01])  # k3 kept
    np.testing.assert_allclose(ten.center, [1.0, -2.0, 1.5], atol=1e-12)
    # The transform was written looking at (0, 0, 1): it projects to the principal point.
    np.testing.assert_allclose(ten.project(np.array([[0, 0, 1.0]]))[0], [960, 540], atol=1e-6)
    two = group["2"]
    assert two.size == (1280, 720)  # video_resolution="720p" scales the 1920x1080 window by 2/3
    np.testing.assert_allclose(two.matrix, [[800, 0, 959.5 * 2 / 3], [0, 800, 539.5 * 2 / 3], [0, 0, 1]])
    np.testing.assert_allclose(two.project(np.array([[0, 0, 1.0]]))[0], [959.5 * 2 / 3, 539.5 * 2 / 3], atol=1e-6)
    assert any("viewrotation=90 ignored" in r.message for r in caplog.records)


def test_pose2sim_mode_divides_distortions_and_drops_k3():
    group = read_qca(DATA / "handwritten.qca.txt", pose2sim_distortions=True)
    np.testing.assert_allclose(group["10"].distortions, [-0.1 / 64, 0.05 / 64, 0.001 / 64, -0.002 / 64, 0.0])


QCA = """<?xml version="1.0"?>
<calibration>
  <cameras>
    <camera active="1" model="Miqus Video" serial="c1" viewrotation="0" avg-residual="0.3">
      <fov_video left="0" top="0" right="1919" bottom="1079"/>
      <transform x="0" y="-3000" z="1000" r11="1" r12="0" r13="0" r21="0" r22="0" r23="1" r31="0" r32="-1" r33="0"/>
      <intrinsic focalLengthU="64000" focalLengthV="64000" centerPointU="61408" centerPointV="34528" skew="0"
        radialDistortion1="0" radialDistortion2="0" radialDistortion3="0" tangentalDistortion1="0" tangentalDistortion2="0"/>
    </camera>
  </cameras>
</calibration>
"""


def test_minimal_qca_geometry(tmp_path):
    # Camera at y = -3 m looking along +y (r3 = (0, -1, 0) is Qualisys' backwards axis), z up.
    path = tmp_path / "Calib.qca.txt"
    path.write_text(QCA)
    camera = load_calibration(path)["c1"]
    np.testing.assert_allclose(camera.rotation_matrix, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(camera.project(np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.5]])),
                               [[959.5, 539.5], [959.5 + 1000 * 0.5 / 3, 539.5 - 1000 * 0.5 / 3]], atol=1e-9)


@pytest.mark.parametrize("edit,message", [
    (lambda t: t.replace('focalLengthU="64000" ', ""), "camera 'c1': field 'intrinsic.focalLengthU': missing"),
    (lambda t: t.replace('x="0"', 'x="abc"'), "camera 'c1': field 'transform.x': expected a number"),
    (lambda t: t.replace('y="-3000"', 'y="nan"'), "camera 'c1': field 'transform.y': non-finite"),
    (lambda t: t.replace('r11="1"', 'r11="2"'), "camera 'c1': field 'transform': r11..r33 is not a rotation"),
    (lambda t: t.replace("<fov_video", "<fov_other"), "camera 'c1': field 'fov_video': missing"),
    (lambda t: t.replace('serial="c1" ', ""), "field 'serial': missing"),
    (lambda t: t.replace('model="Miqus Video"', 'model="Miqus M5"'), "no video cameras"),
    (lambda t: t.replace("</calibration>", ""), "not valid XML"),
    (lambda t: t.replace('focalLengthV="64000"', 'focalLengthV="-64000"'), "field 'matrix': focal lengths must be positive"),
])
def test_qca_errors(tmp_path, edit, message):
    path = tmp_path / "Calib.qca.txt"
    path.write_text(edit(QCA))
    with pytest.raises(CalibrationError) as caught:
        load_calibration(path)
    assert message in str(caught.value)
    assert str(path) in str(caught.value)
    assert "\n" not in str(caught.value)
