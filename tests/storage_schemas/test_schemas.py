import pytest
from pydantic import ValidationError

from storage_schemas import CameraSpec, RigSpec, Skeleton, load_skeleton
from storage_schemas.configs import PipelineConfig, load_config
from storage_schemas.manifest import FrameRange

K = ((1000.0, 0.0, 640.0), (0.0, 1000.0, 360.0), (0.0, 0.0, 1.0))


def test_coco17_tree_spans_all_joints():
    skeleton = load_skeleton("coco17")
    assert skeleton.num_joints == 17
    assert skeleton.parents.count(-1) == 1
    assert skeleton.joint_names[skeleton.parents.index(-1)] == "left_hip"
    flip = skeleton.flip_permutation
    assert [flip[flip[j]] for j in range(17)] == list(range(17))
    assert skeleton.joint_names[flip[skeleton.index("left_wrist")]] == "right_wrist"


def test_skeleton_rejects_cycle_and_unknown_joint():
    with pytest.raises(ValidationError, match="does not reach the root"):
        Skeleton(name="bad", joint_names=("a", "b", "c"), root="a", edges=(("b", "c"), ("c", "b")))
    with pytest.raises(ValidationError, match="unknown joint 'z'"):
        Skeleton(name="bad", joint_names=("a", "b"), root="a", edges=(("a", "z"),))


def test_missing_skeleton_lists_bundled():
    with pytest.raises(FileNotFoundError, match="coco17"):
        load_skeleton("nope")


def test_camera_spec_names_bad_field():
    with pytest.raises(ValidationError, match="focal lengths must be positive"):
        CameraSpec(name="c", size=(10, 10), matrix=((-1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)))
    with pytest.raises(ValidationError, match="distortions"):
        CameraSpec(name="c", size=(10, 10), matrix=K, distortions=(0.0, 0.0))
    with pytest.raises(ValidationError, match="non-finite"):
        CameraSpec(name="c", size=(10, 10), matrix=K, translation=(0.0, float("nan"), 0.0))
    camera = CameraSpec(name="c", size=(10, 10), matrix=K)
    with pytest.raises(ValidationError, match="repeated"):
        RigSpec(cameras=(camera, camera))


def test_config_digest_changes_with_field(tmp_path):
    base = PipelineConfig()
    path = tmp_path / "c.toml"
    path.write_text("[ps]\neps_voxels = 2.0\n")
    changed = load_config(path)
    assert changed.ps.eps_voxels == 2.0
    assert changed.ps.digest() != base.ps.digest()
    assert changed.fusion.digest() == base.fusion.digest()
    path.write_text("[ps]\neps_voxels = -1\n")
    with pytest.raises(ValueError, match="field ps.eps_voxels"):
        load_config(path)


def test_selection_soft_band_is_a_selection_setting(tmp_path):
    base = PipelineConfig()
    assert base.selection.soft_band == 0.005
    path = tmp_path / "c.toml"
    path.write_text("[selection]\nsoft_band = 0\n")  # 0: the hard cut
    hard = load_config(path)
    assert hard.selection.soft_band == 0.0
    assert hard.selection.digest() != base.selection.digest() and hard.ps.digest() == base.ps.digest()
    path.write_text("[selection]\nsoft_band = -0.1\n")
    with pytest.raises(ValueError, match="field selection.soft_band"):
        load_config(path)


def test_frame_range_parse():
    assert FrameRange.parse("3:10") == FrameRange(start=3, stop=10)
    assert FrameRange.parse(":5").stop == 5
    with pytest.raises(ValueError, match="A:B"):
        FrameRange.parse("7")
    with pytest.raises(ValueError, match="after start"):
        FrameRange.parse("9:4")
