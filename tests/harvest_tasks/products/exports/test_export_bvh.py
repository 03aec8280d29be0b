"""BVH export: the rotation helpers against closed forms, and every file read back by an
independent BVH reader (bvhio) and run through its forward kinematics: the root where the
harvest's hip midpoint is, every bone pointing where the harvest's joints point, each bone the
person's own limb length; frames held where the person is absent or a joint is missing; both up
axes and both units; a real finished multi-person round; the command line's one-line refusals."""

from __future__ import annotations

import bvhio
import numpy as np
import pytest

from flows.cli import main
from harvest_tasks.products.exports import ExportError, export_round
from harvest_tasks.products.exports.bvh import bvh_hierarchy, export_bvh_persons, hold_last, person_bvh
from harvest_tasks.synthetic.scenes import walking_sequence
from storage_schemas.skeleton import Skeleton, load_skeleton
from tests.harvest_tasks.geometry.test_bone_rotation import elementary
from tests.harvest_tasks.products.exports.conftest import ROOM_FRAMES
from tests.harvest_tasks.products.exports.conftest import ROOM_PERSON_IDS as PERSON_IDS

COCO = load_skeleton("coco17")
FPS = 30.0
NUM_FRAMES = 48
ABSENT = [*range(0, 5), *range(30, 36)]  # leading frames and a gap
WRIST_MISSING = [10, 11, 12]
SHOULDERS_MISSING = [20]


def vertical_turn(points: np.ndarray, centre: np.ndarray, degrees: float) -> np.ndarray:
    return (points - centre) @ elementary(2, degrees).T + centre


def test_hold_last_fills_forward_then_the_leading_frames_backward():
    valid = np.array([False, True, False, False, True, False])
    np.testing.assert_array_equal(hold_last(np.arange(6.0), valid, np.array(-1.0)), [1, 1, 1, 1, 4, 4])
    np.testing.assert_array_equal(hold_last(np.arange(3.0), np.zeros(3, bool), np.array(-1.0)), [-1, -1, -1])


# --- reading a file back ---------------------------------------------------------------------------


def file_to_world(points: np.ndarray, up: str, units: str) -> np.ndarray:
    """File coordinates -> world: Y up is file (X, Y, Z) = world (y, z, x); Z up the world's axes."""
    points = points / {"m": 1.0, "cm": 100.0}[units]
    return points[..., [2, 0, 1]] if up == "y" else points


def read_back(path, up: str = "y", units: str = "m") -> tuple[dict[str, np.ndarray], bvhio.BvhContainer]:
    """Every joint's (F, 3) world position by bvhio's forward kinematics, and the parsed file."""
    container = bvhio.readAsBvh(str(path))
    root = bvhio.readAsHierarchy(str(path))
    layout = [joint for joint, _, _ in root.layout()]
    positions = {joint.Name: np.empty((container.FrameCount, 3)) for joint in layout}
    for frame in range(container.FrameCount):
        root.loadPose(frame)
        for joint in layout:
            positions[joint.Name][frame] = np.array(joint.PositionWorld)
    return {name: file_to_world(p, up, units) for name, p in positions.items()}, container


def bone_angles(fk: dict[str, np.ndarray], joints: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Degrees between each read-back bone and the harvest's, every limb of the tree and frame
    where the harvest has both joints (NaN elsewhere): (F, limbs)."""
    angles = []
    for p, c in skeleton.edge_indices:
        ours = fk[skeleton.joint_names[c]] - fk[skeleton.joint_names[p]]
        theirs = joints[:, c] - joints[:, p]
        cosine = np.sum(ours * theirs, -1) / (np.linalg.norm(ours, axis=-1) * np.linalg.norm(theirs, axis=-1))
        angles.append(np.degrees(np.arccos(np.clip(cosine, -1, 1))))
    return np.stack(angles, -1)


def bone_lengths_read(fk: dict[str, np.ndarray], skeleton: Skeleton) -> np.ndarray:
    """(F, limbs) length of each read-back limb of the tree."""
    return np.stack([np.linalg.norm(fk[skeleton.joint_names[c]] - fk[skeleton.joint_names[p]], axis=-1)
                     for p, c in skeleton.edge_indices], -1)


def own_lengths(limb_lengths: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    return np.array([limb_lengths[c] for _, c in skeleton.edge_indices])


def hip_midpoint(joints: np.ndarray) -> np.ndarray:
    return (joints[:, COCO.index("left_hip")] + joints[:, COCO.index("right_hip")]) / 2


def assert_agrees(fk, joints, present, limb_lengths, skeleton=COCO, root="pelvis"):
    """The must-hold: root within 1 mm, bones within 1 degree (median), the person's own lengths;
    this exporter is exact, so every bone of every known frame is within 0.01 degree."""
    seen = present & np.isfinite(joints).all((-1, -2))
    root_at = hip_midpoint(joints) if root == "pelvis" else joints[:, skeleton.index(root)]
    assert np.abs(fk[root] - root_at)[seen].max() < 1e-3
    angles = bone_angles(fk, joints, skeleton)[present]
    known = angles[np.isfinite(angles)]
    assert np.median(known) < 1.0 and known.max() < 0.01
    np.testing.assert_allclose(bone_lengths_read(fk, skeleton), np.broadcast_to(own_lengths(limb_lengths, skeleton),
                               (len(joints), len(skeleton.edges))), rtol=1e-4)


# --- synthetic poses -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def twisting_person():
    """A walk round a circle (the body turning about the vertical), the torso twisting on the hips,
    the body leaning, the left arm pointing across the chest (against its rest direction) in one
    frame; absent in the leading frames and a gap, its left wrist and its shoulders missing in
    a few frames; limb lengths apart from the observed ones, so that the file's can only be its own."""
    rng = np.random.default_rng(3)
    joints = walking_sequence(NUM_FRAMES, FPS, COCO, seed=2)
    upper = [COCO.index(n) for n in COCO.joint_names if not n.endswith(("hip", "knee", "ankle"))]
    for f in range(NUM_FRAMES):
        centre = hip_midpoint(joints[f:f + 1])[0]
        joints[f, upper] = vertical_turn(joints[f, upper], centre, 70.0 * np.sin(f / 5))
        joints[f] = (joints[f] - centre) @ elementary(0, 25.0 * np.sin(f / 7)).T + centre
    f, shoulder, elbow, wrist = 40, COCO.index("left_shoulder"), COCO.index("left_elbow"), COCO.index("left_wrist")
    across = joints[f, COCO.index("right_shoulder")] - joints[f, shoulder]
    across /= np.linalg.norm(across)
    joints[f, elbow] = joints[f, shoulder] + 0.3 * across
    joints[f, wrist] = joints[f, elbow] + 0.26 * across
    present = np.ones(NUM_FRAMES, bool)
    present[ABSENT] = False
    joints[~present] = np.nan
    joints[WRIST_MISSING, wrist] = np.nan
    joints[SHOULDERS_MISSING, shoulder] = np.nan
    joints[SHOULDERS_MISSING, COCO.index("right_shoulder")] = np.nan
    limb_lengths = np.full(COCO.num_joints, np.nan)
    for p, c in COCO.edge_indices:
        limb_lengths[c] = np.nanmedian(np.linalg.norm(joints[:, c] - joints[:, p], axis=-1)) * rng.uniform(0.9, 1.1)
    return joints, present, limb_lengths


@pytest.fixture(scope="module", params=[("y", "m"), ("z", "cm")], ids=["y-up-m", "z-up-cm"])
def twisting_file(request, twisting_person, tmp_path_factory):
    up, units = request.param
    joints, present, limb_lengths = twisting_person
    path = tmp_path_factory.mktemp("bvh") / "person.bvh"
    path.write_text(person_bvh(joints, present, limb_lengths, COCO, FPS, up=up, units=units))
    fk, container = read_back(path, up, units)
    return {"up": up, "units": units, "path": path, "fk": fk, "container": container}


def test_read_back_root_bones_and_lengths_agree(twisting_file, twisting_person):
    joints, present, limb_lengths = twisting_person
    assert_agrees(twisting_file["fk"], joints, present, limb_lengths)


def test_file_axes_and_units_are_the_ones_asked_for(twisting_file, twisting_person):
    """Read in the file's own coordinates: Y up is world (y, z, x), Z up the world's axes, cm x 100;
    the rest pose stands along the file's up axis (head above the hips above the ankles)."""
    joints, present, _ = twisting_person
    root = bvhio.readAsHierarchy(str(twisting_file["path"]))
    root.loadPose(10)
    expected = hip_midpoint(joints)[10] * (100.0 if twisting_file["units"] == "cm" else 1.0)
    expected = expected[[1, 2, 0]] if twisting_file["up"] == "y" else expected
    np.testing.assert_allclose(np.array(root.PositionWorld), expected, atol=1e-4)
    rest = bvhio.readAsHierarchy(str(twisting_file["path"])).loadRestPose()
    height = {joint.Name: np.array(joint.PositionWorld)[1 if twisting_file["up"] == "y" else 2]
              for joint, _, _ in rest.layout()}
    assert height["nose"] > height["left_shoulder"] > height["left_hip"] > height["left_knee"] > height["left_ankle"]
    assert height["left_wrist"] == pytest.approx(height["left_shoulder"])  # T-pose: arms out sideways


def test_channels_frames_and_frame_time(twisting_file):
    container = twisting_file["container"]
    assert container.FrameCount == NUM_FRAMES
    assert container.FrameTime == pytest.approx(1 / FPS)
    assert container.Root.Name == "pelvis"
    assert container.Root.Channels == ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    assert all(joint.Channels == ["Zrotation", "Xrotation", "Yrotation"] for joint, _, _ in container.Root.layout()[1:])
    names = [joint.Name for joint, _, _ in container.Root.layout()]
    assert set(COCO.joint_names) <= set(names) and len(names) == len(set(names))
    # the zero-offset joints of the branches: every further bone out of a joint has its own
    assert {"left_hip_to_left_shoulder", "right_hip_to_right_shoulder", "left_shoulder_to_nose",
            "nose_to_right_eye"} == set(names) - set(COCO.joint_names) - {"pelvis"}


def test_angles_are_unwrapped_between_frames(twisting_file):
    lines = twisting_file["path"].read_text().split("Frame Time:")[1].splitlines()[1:]
    values = np.array([[float(v) for v in line.split()] for line in lines])
    assert np.abs(np.diff(values[:, 3:], axis=0)).max() < 180.0


def test_absent_frames_hold_the_last_pose_and_the_leading_ones_the_first(twisting_file):
    fk = twisting_file["fk"]
    for frames, held in ((range(0, 5), 5), (range(30, 36), 29)):
        for name, positions in fk.items():
            np.testing.assert_allclose(positions[list(frames)], positions[[held] * len(frames)], atol=1e-5,
                                       err_msg=name)


def test_a_missing_joint_holds_its_bones_rotation_in_its_parents_frame(twisting_file):
    """The left wrist is missing in frames 10-12: the forearm keeps its angle to the upper arm of frame 9."""
    fk = twisting_file["fk"]
    upper = fk["left_elbow"] - fk["left_shoulder"]
    fore = fk["left_wrist"] - fk["left_elbow"]
    cosine = np.sum(upper * fore, -1) / (np.linalg.norm(upper, axis=-1) * np.linalg.norm(fore, axis=-1))
    np.testing.assert_allclose(cosine[WRIST_MISSING], cosine[9], atol=1e-6)
    assert np.abs(cosine[9] - cosine[14:30]).max() > 1e-3  # it does move where the wrist is seen


def test_a_limb_without_a_length_takes_its_median_observed_length(tmp_path):
    joints = walking_sequence(6, FPS, COCO, seed=4)
    limb_lengths = np.array([np.nan if p < 0 else np.linalg.norm(joints[0, c] - joints[0, p])
                             for c, p in enumerate(COCO.parents)])
    knee = COCO.index("left_knee")
    observed = np.median(np.linalg.norm(joints[:, knee] - joints[:, COCO.index("left_hip")], axis=-1))
    limb_lengths[knee] = np.nan
    path = tmp_path / "p.bvh"
    path.write_text(person_bvh(joints, np.ones(6, bool), limb_lengths, COCO, FPS))
    fk, _ = read_back(path)
    np.testing.assert_allclose(np.linalg.norm(fk["left_knee"] - fk["left_hip"], axis=-1), observed, rtol=1e-5)


def test_a_skeleton_without_a_hip_pair_is_rooted_at_its_root_joint(tmp_path):
    """A branching chain of joints whose names the T-pose does not know: the root is a real joint,
    each further bone of the branch still has its own joint."""
    skeleton = Skeleton(name="fork", joint_names=("base", "mid", "tip_a", "tip_b"), root="base",
                        edges=(("base", "mid"), ("mid", "tip_a"), ("mid", "tip_b")))
    rng = np.random.default_rng(5)
    joints = np.cumsum(rng.normal(size=(10, 4, 3)), axis=1)
    joints[:, 3] = joints[:, 1] + rng.normal(size=(10, 3))
    limb_lengths = np.array([np.nan, 1.0, 0.5, 2.0])
    names = [j.name for j in bvh_hierarchy(skeleton).joints]
    assert names == ["base", "mid", "tip_a", "mid_to_tip_b", "tip_b"]
    path = tmp_path / "fork.bvh"
    path.write_text(person_bvh(joints, np.ones(10, bool), limb_lengths, skeleton, FPS, up="z"))
    fk, _ = read_back(path, "z")
    assert_agrees(fk, joints, np.ones(10, bool), limb_lengths, skeleton, root="base")


def test_bad_options_are_one_line_export_errors(twisting_person):
    joints, present, limb_lengths = twisting_person
    for options, fragment in (({"up": "x"}, "up axis"), ({"units": "mm"}, "units"), ({"fps": 0.0}, "frame rate")):
        arguments = {"up": "y", "units": "m", "fps": FPS, **options}
        with pytest.raises(ExportError, match=fragment):
            person_bvh(joints, present, limb_lengths, COCO, arguments["fps"], up=arguments["up"],
                       units=arguments["units"])


# --- a finished multi-person round (the room of conftest.py) --------------------------------------


@pytest.mark.slow
def test_every_person_of_a_finished_round_reads_back_as_its_harvest(room, tmp_path):
    paths = export_round("bvh", room["store"], room["session"], tmp_path / "bvh")
    assert [p.name for p in paths] == [f"room_P{i}.bvh" for i in PERSON_IDS]
    for path, data in zip(paths, room["persons"]):
        fk, container = read_back(path)
        assert container.FrameCount == ROOM_FRAMES
        assert container.FrameTime == pytest.approx(1 / room["session"].manifest.fps)
        assert_agrees(fk, data.mean, data.present, data.limb_lengths)


@pytest.mark.slow
def test_cli_writes_a_file_per_person_in_the_units_asked_for(room, tmp_path, capfd):
    out = tmp_path / "bvh"
    code = main(["export", str(room["path"]), "--store", room["store"], "--format", "bvh", "--out", str(out),
                 "--bvh-up", "z", "--bvh-units", "cm"])
    assert code == 0, capfd.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted(f"room_P{i}.bvh" for i in PERSON_IDS)
    fk, _ = read_back(out / f"room_P{PERSON_IDS[0]}.bvh", "z", "cm")
    data = room["persons"][0]
    assert_agrees(fk, data.mean, data.present, data.limb_lengths)


def one_line_error(capfd) -> str:
    lines = [line for line in capfd.readouterr().err.splitlines() if line.startswith("harvest: error:")]
    assert len(lines) == 1
    return lines[0]


def test_cli_refuses_an_out_that_is_a_file_and_bvh_options_of_other_formats(room, tmp_path, capfd):
    taken = tmp_path / "taken"
    taken.write_text("mine")
    arguments = ["export", str(room["path"]), "--store", room["store"], "--out"]
    assert main([*arguments, str(taken), "--format", "bvh"]) == 2
    assert "is a file" in one_line_error(capfd)
    assert taken.read_text() == "mine"
    assert main([*arguments, str(tmp_path / "x.trc"), "--format", "trc", "--bvh-up", "z"]) == 2
    assert "--bvh-up is for --format bvh" in one_line_error(capfd)
    assert not (tmp_path / "x.trc").exists()


def test_a_session_without_a_frame_rate_is_refused_before_writing(room, tmp_path):
    with pytest.raises(ExportError, match="frame rate"):
        export_bvh_persons(room["store"], room["session"].session_id, tmp_path / "bvh")
    assert not (tmp_path / "bvh").exists()
