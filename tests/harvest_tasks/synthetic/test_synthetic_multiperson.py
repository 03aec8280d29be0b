"""Synthetic multi-person sessions: the walks, the keypoint JSON and bottom-up heatmaps they are written as."""

import tomllib

import numpy as np
import pytest
import zarr

from harvest_tasks.fusion.peaks import apply_affine, heatmap_peaks
from harvest_tasks.session.keypoints import KEYPOINT_LAYOUTS, read_pose_folders
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.multiperson import (
    ViewNoise,
    default_presence,
    full_frame_roi,
    layout_joints,
    make_multiperson_session,
    multiperson_walks,
    pelvis,
)
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
SMALL = dict(image_size=(320, 240), focal=200.0)  # same field of view as the default, a quarter of the pixels


def pelvis_distances(walks: np.ndarray) -> np.ndarray:
    """(F, P, P) pelvis distances, inf on the diagonal."""
    roots = pelvis(walks, SKELETON)
    distances = np.linalg.norm(roots[:, :, None] - roots[:, None], axis=-1)
    distances[:, np.arange(walks.shape[1]), np.arange(walks.shape[1])] = np.inf
    return distances


@pytest.mark.parametrize("min_separation", [0.3, 0.5, 0.8])
def test_the_pair_passes_exactly_min_separation_apart_at_the_pass_frame(min_separation):
    walks = multiperson_walks(40, 4, 30.0, SKELETON, seed=5, min_separation=min_separation, pass_frame=17)
    pair = pelvis_distances(walks)[:, 0, 1]
    assert int(np.nanargmin(pair)) == 17
    assert pair[17] == pytest.approx(min_separation, abs=1e-9)
    # they walk past each other: well apart a second before and after
    assert pair[0] > min_separation + 0.5 and pair[-1] > min_separation + 0.5


@pytest.mark.parametrize("seed", range(4))
def test_nobody_else_comes_as_close_as_the_pair(seed):
    distances = pelvis_distances(multiperson_walks(90, 8, 30.0, SKELETON, seed=seed, min_separation=0.5))
    distances[:, 0, 1] = distances[:, 1, 0] = np.inf
    assert np.nanmin(distances) > 0.5


def test_people_stay_in_a_four_metre_square_and_keep_their_own_limb_lengths():
    walks = multiperson_walks(60, 8, 30.0, SKELETON, seed=1)
    assert np.nanmax(np.abs(pelvis(walks, SKELETON)[..., :2])) < 2.0
    parent, child = SKELETON.index("left_knee"), SKELETON.index("left_ankle")
    shins = np.linalg.norm(walks[:, :, parent] - walks[:, :, child], axis=-1)  # (F, P)
    assert np.nanmax(np.nanstd(shins, axis=0)) < 1e-9  # rigid over time
    assert np.ptp(np.nanmean(shins, axis=0)) > 0.02  # but not the same for everyone


def test_absent_frames_are_nan_and_present_ones_finite():
    walks = multiperson_walks(12, 3, 30.0, SKELETON, seed=0)
    assert default_presence(12, 3) == [(0, 12), (0, 12), (3, 9)]
    present = np.isfinite(walks).all(axis=(-1, -2))
    assert np.isnan(walks[:3, 2]).all() and np.isnan(walks[9:, 2]).all()
    assert present[3:9, 2].all() and present[:, :2].all()
    walks = multiperson_walks(12, 3, 30.0, SKELETON, seed=0, present=[(0, 12), (2, 12), (0, 5)])
    assert np.isnan(walks[:2, 1]).all() and np.isfinite(walks[2:, 1]).all()
    assert np.isnan(walks[5:, 2]).all() and np.isfinite(walks[:5, 2]).all()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="pass frame"):
        multiperson_walks(12, 2, 30.0, SKELETON, seed=0, present=[(0, 12), (8, 12)])
    with pytest.raises(ValueError, match="ranges for 3 people"):
        multiperson_walks(12, 3, 30.0, SKELETON, seed=0, present=[(0, 12)])
    with pytest.raises(ValueError, match="form"):
        make_multiperson_session("unused", form="video")


def test_walks_are_deterministic_for_a_seed():
    first = multiperson_walks(10, 5, 30.0, SKELETON, seed=3)
    assert np.array_equal(first, multiperson_walks(10, 5, 30.0, SKELETON, seed=3), equal_nan=True)
    assert not np.allclose(first, multiperson_walks(10, 5, 30.0, SKELETON, seed=4), equal_nan=True)


def test_layout_joints_add_the_neck_mid_hip_and_feet():
    walks = multiperson_walks(10, 2, 30.0, SKELETON, seed=0)
    joints = layout_joints(walks, SKELETON, KEYPOINT_LAYOUTS["body_25"])
    names = KEYPOINT_LAYOUTS["body_25"]

    def at(name):
        return joints[..., names.index(name), :]

    for name in SKELETON.joint_names:
        assert np.array_equal(at(name), walks[..., SKELETON.index(name), :])
    assert np.allclose(at("neck"), (at("left_shoulder") + at("right_shoulder")) / 2)
    assert np.allclose(at("mid_hip"), pelvis(walks, SKELETON))
    heading = np.diff(pelvis(walks, SKELETON), axis=0)  # (F - 1, P, 3) the way each person walks
    for side in ("left", "right"):
        assert (at(f"{side}_heel")[..., 2] < at(f"{side}_ankle")[..., 2]).all()
        toe_ahead = np.sum((at(f"{side}_big_toe") - at(f"{side}_heel"))[1:] * heading, axis=-1)
        assert (toe_ahead > 0).all()


@pytest.fixture(scope="module", params=["coco17", "body_25"])
def keypoint_session(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"keypoints-{request.param}")
    noise = ViewNoise(occlusion=0.15, false_person=0.3)
    return make_multiperson_session(root / "walk", num_frames=8, num_people=4, form="keypoints", seed=2,
                                    layout=request.param, noise=noise, **SMALL), request.param, noise


def test_keypoint_json_holds_every_visible_person_within_the_noise(keypoint_session):
    session, layout, noise = keypoint_session
    tracks = read_pose_folders(session.path / "pose", session.rig.names, layout)
    names = KEYPOINT_LAYOUTS[layout]
    projected = session.rig.project(layout_joints(session.truth, SKELETON, names))  # (C, F, P, K, 2)
    num_frames, num_cameras, num_people = session.visible.shape
    orders = []
    for c, camera in enumerate(session.rig.names):
        track = tracks[camera]
        assert track.keypoints.shape[2] == len(names) and len(track.people) == num_frames
        for f in range(num_frames):
            rows = track.keypoints[f, : track.people[f]]  # (P', K, 3)
            assert track.people[f] >= session.visible[f, c].sum()
            dropped = rows[..., 2] == 0
            assert (rows[dropped][:, :2] == 0).all()  # as OpenPose writes a joint it did not find
            found = ~dropped
            errors = np.linalg.norm(rows[None, :, :, :2] - projected[c, f, :, None], axis=-1)  # (P, P', K)
            within = np.where(found[None], errors < 5 * noise.pixel_noise, True).all(-1)
            within &= found.sum(-1) >= len(names) // 3  # (P, P')
            visible = session.visible[f, c]
            explained = within[visible].any(axis=0)  # rows that are a visible person
            rows_of_people = []
            for p in range(num_people):
                matches = np.flatnonzero(within[p])
                if visible[p]:
                    assert len(matches) >= 1, (camera, f, p)
                    rows_of_people.append(int(matches[0]))
                else:  # an occluded or absent person is no row, unless it stands right behind a visible one
                    assert explained[matches].all(), (camera, f, p)
            orders.append(bool(np.all(np.diff(rows_of_people) > 0)))
    assert not all(orders)  # people are shuffled per view: not always in the truth's order
    assert (~session.visible[:, :, :3]).any()  # somebody present is occluded somewhere


def test_false_people_are_written_beside_the_real_ones(keypoint_session):
    session, layout, _ = keypoint_session
    tracks = read_pose_folders(session.path / "pose", session.rig.names, layout)
    rows = np.stack([tracks[camera].people for camera in session.rig.names], axis=1)  # (F, C)
    assert (rows > session.visible.sum(axis=-1)).any()


def test_ground_truth_and_manifest(keypoint_session):
    session, _, _ = keypoint_session
    with np.load(session.path / "groundtruth.npz") as groundtruth:
        assert groundtruth["joints3d"].shape == session.truth.shape == (8, 4, 17, 3)
        assert np.allclose(groundtruth["joints3d"], session.truth, atol=1e-6, equal_nan=True)
        assert groundtruth["person_ids"].tolist() == [0, 1, 2, 3]
        assert tuple(groundtruth["joint_names"]) == SKELETON.joint_names
    manifest = tomllib.loads((session.path / "session.toml").read_text())
    assert manifest["groundtruth"] == "groundtruth.npz" and "heatmaps" not in manifest


def test_sessions_are_deterministic_for_a_seed(tmp_path):
    first = make_multiperson_session(tmp_path / "a", num_frames=4, num_people=3, seed=7, **SMALL)
    second = make_multiperson_session(tmp_path / "b", num_frames=4, num_people=3, seed=7, **SMALL)
    assert np.array_equal(first.visible, second.visible)
    for camera in first.rig.names:
        for path in sorted((first.path / "pose" / camera).iterdir()):
            assert path.read_bytes() == (second.path / "pose" / camera / path.name).read_bytes()


def test_full_frame_roi_letterboxes_the_image_into_the_heatmap():
    roi = full_frame_roi((320, 240), 64)
    corners = np.array([[-0.5, -0.5], [319.5, 239.5], [159.5, 119.5]])  # image edges and centre
    assert np.allclose(apply_affine(roi, corners), [[-0.5, 7.5], [63.5, 55.5], [31.5, 31.5]])


@pytest.fixture(scope="module")
def heatmap_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("heatmaps")
    noise = ViewNoise(drop=0.0, false_person=0.0)
    return make_multiperson_session(root / "walk", num_frames=4, num_people=3, form="heatmaps", seed=4,
                                    heatmap_size=64, noise=noise, **SMALL)


def test_heatmap_store_is_what_the_session_loader_reads(heatmap_session):
    group = zarr.open_group(str(heatmap_session.path / "heatmaps.zarr"), mode="r")
    assert group["heatmaps"].shape == (4, 5, 17, 64, 64)
    assert list(group.attrs["camera_names"]) == heatmap_session.rig.names
    assert list(group.attrs["joint_names"]) == list(SKELETON.joint_names)
    rois = group["rois"][:]
    assert np.allclose(rois, full_frame_roi((320, 240), 64))
    session = load_session(heatmap_session.path)
    assert session.external_heatmaps is not None and session.rig.names == heatmap_session.rig.names


def test_heatmaps_peak_at_every_visible_persons_projection(heatmap_session):
    group = zarr.open_group(str(heatmap_session.path / "heatmaps.zarr"), mode="r")
    heatmaps, rois = group["heatmaps"][:].astype(np.float32), group["rois"][:]
    projected = heatmap_session.rig.project(heatmap_session.truth)  # (C, F, P, J, 2)
    num_frames, num_cameras, num_people = heatmap_session.visible.shape
    occluded = ~heatmap_session.visible & np.isfinite(heatmap_session.truth).all(axis=(-1, -2))[:, None]
    assert occluded.any()  # so that the quiet check below checks something
    for f in range(num_frames):
        for c in range(num_cameras):
            visible = heatmap_session.visible[f, c]
            uv = apply_affine(rois[f, c], projected[c, f])  # (P, J, 2) heatmap pixels
            cells = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(int)
            u, v = cells[..., 0], cells[..., 1]
            inside = (u >= 0) & (u < 64) & (v >= 0) & (v < 64)  # (P, J); False for NaN (absent)
            u, v = np.where(inside, u, 0), np.where(inside, v, 0)
            joints = np.arange(17)
            for p in np.flatnonzero(visible):
                assert inside[p].sum() >= 9
                # the lowest confidence is 0.6; the nearest cell is at most ~1 heatmap pixel off
                scores = heatmaps[f, c, joints, v[p], u[p]][inside[p]]
                assert (scores > 0.6 * 0.7).all(), (f, c, p)
            for p in np.flatnonzero(~visible):
                others_near = (np.abs(uv[visible] - uv[p]).max(-1) < 6).any(0)  # another's blob overlaps
                quiet = inside[p] & ~others_near
                assert (heatmaps[f, c, joints, v[p], u[p]][quiet] < 0.05).all(), (f, c, p)
            # each map's highest peak is one of the visible people's joints
            peaks, _ = heatmap_peaks(heatmaps[f, c], rois[f, c])  # (J, 2) image pixels
            errors = np.linalg.norm(peaks[None] - projected[c, f][visible], axis=-1)  # (P', J)
            assert (errors.min(axis=0) < 6.0).all(), (f, c)  # 1.2 heatmap pixels
