"""Everyone from full-frame bottom-up heatmaps: peaks, per-joint 3D matches, skeleton assembly, the
association of the 2D people it gives, and one person's masked heatmaps."""

import shutil

import numpy as np
import pytest
import zarr
from pydantic import ValidationError

from harvest_tasks.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine, invert_affine
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.multiperson.association import associate_frame
from harvest_tasks.multiperson.bottom_up import (
    assemble_people,
    bottom_up_people,
    joint_candidates,
    limb_length_ranges,
    person_masked_heatmaps,
)
from harvest_tasks.session.keypoints import render_keypoint_heatmaps
from harvest_tasks.synthetic.multiperson import ViewNoise, full_frame_roi, make_multiperson_session, view_people
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.configs import HUMAN_LIMB_RANGES, BottomUpConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
NUM_JOINTS = SKELETON.num_joints
CONFIG = BottomUpConfig()
# Measured on the sessions below (3 people x 6 frames, and the pair passing 0.5 m apart): per person and
# frame at most 4.3 cm, 2.4 cm on average; the generator's own 2D people give 2.3 cm and 1.9 cm.
FRAME_BOUND, MEAN_BOUND = 0.06, 0.035


def standing(position, yaw, phase=0.3, scale=1.0) -> np.ndarray:
    """(J, 3) the walking body at `phase`, turned by `yaw` about z, pelvis above `position`."""
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return scale * body_frame_pose(phase, SKELETON) @ rotation.T + np.asarray(position, dtype=float)


def session_arrays(tmp_path, **kwargs):
    session = make_multiperson_session(tmp_path / "session", form="heatmaps", **kwargs)
    store = zarr.open_group(str(session.path / "heatmaps.zarr"), mode="r")
    return session, store["heatmaps"][:], store["rois"][:]


def frame_people(session, heatmaps, rois, frame):
    candidates = [joint_candidates(heatmaps[frame, c], rois[frame, c], CONFIG.min_score, CONFIG.nms_radius)
                  for c in range(len(session.rig))]
    return associate_frame(bottom_up_people(candidates, session.rig, SKELETON, CONFIG), session.rig,
                           SKELETON.edge_indices)


def person_errors(found, truth) -> np.ndarray:
    """(found, P) mean joint distance of each found person to each true one (inf where absent)."""
    return np.array([[np.nanmean(np.linalg.norm(person.joints - pose, axis=-1)) if np.isfinite(pose).all() else np.inf
                      for pose in truth] for person in found]).reshape(len(found), len(truth))


def assert_everyone_once(found, truth) -> np.ndarray:
    """Each present true person is found exactly once (none split, merged or invented): -> their errors."""
    present = np.flatnonzero(np.isfinite(truth).all(axis=(-1, -2)))
    errors = person_errors(found, truth)
    assert len(found) == len(present), f"found {len(found)} people, {len(present)} present"
    assert sorted(errors.argmin(1)) == list(present)
    return errors.min(1)


# --- candidates -----------------------------------------------------------------------------------------------


def test_candidates_are_every_local_maximum_subpixel_in_image_pixels():
    v, u = np.mgrid[0:40, 0:40]
    peaks = [(12.3, 20.7, 0.9), (27.6, 8.2, 0.6), (30.0, 30.0, 0.05)]  # heatmap u, v, amplitude
    heatmap = np.max([a * np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * 1.5**2)) for pu, pv, a in peaks], axis=0)
    plateau = np.zeros((40, 40))
    plateau[5:7, 30:33] = 0.7  # a flat top of six cells is one candidate
    roi = np.array([[0.25, 0.0, -5.0], [0.0, 0.25, 2.0]])  # heatmap = image / 4 + offset
    found = joint_candidates(np.stack([heatmap, plateau, np.zeros((40, 40))]), roi, min_score=0.1)
    assert [len(c) for c in found] == [2, 1, 0]  # the 0.05 peak is under min_score
    expected = apply_affine(invert_affine(roi), np.array([p[:2] for p in peaks[:2]]))
    assert np.abs(found[0][:, :2] - expected).max() < 0.1 * 4  # a tenth of a heatmap cell, best first
    assert found[0][:, 2] == pytest.approx([heatmap[21, 12], heatmap[8, 28]])  # the peak cell's value
    assert found[1][0, 2] == pytest.approx(0.7)
    with pytest.raises(HarvestError, match="bottom-up heatmaps"):
        joint_candidates(heatmap, roi, 0.1)


def test_candidates_recover_the_generators_2d_people(tmp_path):
    session, heatmaps, rois = session_arrays(tmp_path, num_people=3, num_frames=6)
    # The 2D people the generator drew its heatmaps from: its own random stream, replayed.
    people, _ = view_people(session.truth, SKELETON, session.rig, SKELETON.joint_names, ViewNoise(),
                            np.random.default_rng([0, 1]))
    cell = 640 / 96  # image px per heatmap cell (the whole width onto the heatmap)
    nearest, isolated = [], []
    for frame in range(len(heatmaps)):
        for view in range(len(session.rig)):
            found = joint_candidates(heatmaps[frame, view], rois[frame, view], CONFIG.min_score)
            for joint in range(NUM_JOINTS):
                truth = people[frame][view][:, joint]
                truth = truth[truth[:, 2] > 0, :2]
                if not len(truth):
                    continue
                distance = np.linalg.norm(found[joint][:, None, :2] - truth[None], axis=-1)  # (N, T)
                nearest.extend(distance.min(1) if len(found[joint]) else [])
                apart = np.linalg.norm(truth[:, None] - truth[None], axis=-1) + np.eye(len(truth)) * 1e9
                alone = apart.min(1) > 4 * cell  # its peak cannot merge with another person's
                isolated.extend(distance.min(0)[alone] if len(found[joint]) else [np.inf] * int(alone.sum()))
    nearest, isolated = np.array(nearest), np.array(isolated)
    assert len(isolated) > 500 and isolated.max() < 1.0  # every lone joint found, within a pixel
    assert (nearest < 2.0).mean() > 0.97 and nearest.max() < 6.0  # the others are merged peaks


# --- grouping -------------------------------------------------------------------------------------------------


def test_limb_ranges_name_every_coco_limb_and_hold_small_and_tall_bodies():
    ranges = limb_length_ranges(SKELETON, BottomUpConfig(default_limb_range=(0.0, 99.0)))
    root = SKELETON.index(SKELETON.root)
    assert np.isnan(ranges[root]).all() and (np.delete(ranges, root, axis=0)[:, 1] < 99.0).all()
    for scale in (0.8, 1.2):
        body = standing((0, 0, 0), 0.0, scale=scale)
        for child, parent in enumerate(SKELETON.parents):
            if parent >= 0:
                length = np.linalg.norm(body[child] - body[parent])
                assert ranges[child, 0] <= length <= ranges[child, 1], SKELETON.joint_names[child]
    with pytest.raises(ValidationError):
        BottomUpConfig(limb_ranges={**HUMAN_LIMB_RANGES, "hip-knee": (0.6, 0.3)})


def test_assembly_keeps_two_bodies_half_a_metre_apart_and_survives_a_missing_root():
    rng = np.random.default_rng(0)
    # Facing opposite ways, right sides towards each other, as two people passing.
    bodies = [standing((0.0, 0.25, 0.0), 0.0, 0.4), standing((0.0, -0.25, 0.0), np.pi, 0.4, scale=1.05)]
    root = SKELETON.index(SKELETON.root)
    points, owners = [], []
    for joint in range(NUM_JOINTS):
        who = [p for p in range(2) if not (joint == root and p == 1)]  # person 1 has no root joint
        order = rng.permutation(len(who))
        points.append(np.stack([bodies[who[i]][joint] + rng.normal(0, 0.02, 3) for i in order]))
        owners.append([who[i] for i in order])
    people = assemble_people(points, SKELETON, CONFIG)
    assert people.shape == (2, NUM_JOINTS)
    for row in people:
        seen = [owners[j][row[j]] for j in range(NUM_JOINTS) if row[j] >= 0]
        assert len(set(seen)) == 1  # nobody holds another's joint
        assert len(seen) == NUM_JOINTS - (seen[0] == 1)
    assert len(assemble_people([np.zeros((0, 3))] * NUM_JOINTS, SKELETON, CONFIG)) == 0


def test_three_people_found_once_each_with_small_error(tmp_path):
    session, heatmaps, rois = session_arrays(tmp_path, num_people=3, num_frames=6)
    errors = [assert_everyone_once(frame_people(session, heatmaps, rois, frame), session.truth[frame])
              for frame in range(len(heatmaps))]
    assert max(e.max() for e in errors) < FRAME_BOUND
    assert np.mean(np.concatenate(errors)) < MEAN_BOUND


def test_the_pair_passing_half_a_metre_apart_is_kept_apart(tmp_path):
    session, heatmaps, rois = session_arrays(tmp_path, num_people=2, num_frames=5, pass_frame=2, min_separation=0.5)
    errors = [assert_everyone_once(frame_people(session, heatmaps, rois, frame), session.truth[frame])
              for frame in range(len(heatmaps))]
    assert errors[2].max() < FRAME_BOUND and max(e.max() for e in errors) < FRAME_BOUND
    assert np.mean(np.concatenate(errors)) < MEAN_BOUND


def test_a_person_two_cameras_see_and_joints_some_views_miss(tmp_path):
    rig = random_rig(5, radius=5.0, height=1.6, size=(640, 480), focal=400.0, seed=0, target=(0.0, 0.0, 0.9))
    truth = np.stack([standing((0.3, 0.2, 0.0), 0.7), standing((-0.8, -0.6, 0.0), 2.0, 1.5)])
    rng = np.random.default_rng(4)
    pixels = rig.project(truth)  # (C, P, J, 2)
    wrist, knee = SKELETON.index("left_wrist"), SKELETON.index("right_knee")
    heatmaps, rois = [], []
    for view, camera in enumerate(rig):
        people = np.concatenate([pixels[view] + rng.normal(0, 1.0, pixels[view].shape),
                                 rng.uniform(0.6, 1.0, (2, NUM_JOINTS, 1))], axis=-1)
        if view not in (1, 3):
            people[1] = np.nan  # person 1 is seen by cameras 1 and 3 only
        if view in (0, 2):
            people[0, wrist] = np.nan
        if view in (1, 3, 4):
            people[0, knee] = np.nan  # two views left to triangulate it from
        rois.append(full_frame_roi(camera.size, 96))
        heatmaps.append(render_keypoint_heatmaps(people, rois[-1], 96, 1.5))
    candidates = [joint_candidates(h, r, CONFIG.min_score) for h, r in zip(heatmaps, rois)]
    people2d = bottom_up_people(candidates, rig, SKELETON, CONFIG)
    assert [len(view) for view in people2d] == [1, 2, 1, 2, 1]
    found = associate_frame(people2d, rig, SKELETON.edge_indices)
    assert assert_everyone_once(found, truth).max() < 0.03
    two_view = found[int(person_errors(found, truth)[:, 1].argmin())]
    assert sorted(two_view.members) == [1, 3]
    everyone = found[int(person_errors(found, truth)[:, 0].argmin())]
    assert np.linalg.norm(everyone.joints[[wrist, knee]] - truth[0, [wrist, knee]], axis=-1).max() < 0.05


def test_empty_heatmaps_give_nobody(tmp_path):
    rig = random_rig(5, radius=5.0, height=1.6, size=(640, 480), focal=400.0, seed=0, target=(0.0, 0.0, 0.9))
    roi = full_frame_roi((640, 480), 96)
    candidates = [joint_candidates(np.zeros((NUM_JOINTS, 96, 96), np.float16), roi, CONFIG.min_score) for _ in rig]
    assert all(len(joint) == 0 for view in candidates for joint in view)
    people2d = bottom_up_people(candidates, rig, SKELETON, CONFIG)
    assert [view.shape for view in people2d] == [(0, NUM_JOINTS, 3)] * 5
    assert associate_frame(people2d, rig, SKELETON.edge_indices) == []
    with pytest.raises(HarvestError, match="bottom-up candidates"):
        bottom_up_people(candidates[:4], rig, SKELETON, CONFIG)


# --- one person's heatmaps ------------------------------------------------------------------------------------


def test_masked_heatmaps_keep_each_person_its_own_peak():
    v, u = np.mgrid[0:32, 0:32]
    roi = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])  # two image px per heatmap cell
    peaks = np.array([[8.0, 10.0], [11.0, 10.0]])  # heatmap u, v: three cells apart, inside each other's radius
    heatmap = np.max([np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * 1.5**2)) for pu, pv in peaks], axis=0)
    heatmaps = np.stack([heatmap, heatmap])[:, None]  # (C=2, J=1, H, W)
    rois = np.stack([roi, roi])
    joints = np.concatenate([apply_affine(invert_affine(roi), peaks), np.ones((2, 1))], axis=-1)  # image px
    own = [np.stack([joints[p], joints[p]])[:, None] for p in range(2)]  # (C, J=1, 3)
    own[1][1] = np.nan  # person 1 has no joint in view 1
    masked = [person_masked_heatmaps(heatmaps, rois, own[p], own[1 - p][:, None], CONFIG) for p in range(2)]
    assert masked[0].shape == heatmaps.shape and masked[0].dtype == np.float32
    cells = np.stack([u, v], axis=-1)
    for p in range(2):
        nearer = np.linalg.norm(cells - peaks[p], axis=-1) < np.linalg.norm(cells - peaks[1 - p], axis=-1)
        within = np.linalg.norm(cells - peaks[p], axis=-1) <= CONFIG.mask_radius
        assert np.array_equal(masked[p][0, 0], np.where(nearer & within, heatmap, 0).astype(np.float32))
        pu, pv = peaks[p].astype(int)
        qu, qv = peaks[1 - p].astype(int)
        assert masked[p][0, 0, pv, pu] == pytest.approx(1.0) and masked[p][0, 0, qv, qu] == 0.0
    assert not (masked[0][0, 0] * masked[1][0, 0]).any()  # no cell serves both
    assert not masked[1][1].any()  # no joint in the view, no map
    # Where the other person has no joint, the radius alone cuts: its peak, 3 cells away, stays.
    within = np.linalg.norm(cells - peaks[0], axis=-1) <= CONFIG.mask_radius
    assert np.array_equal(masked[0][1, 0], np.where(within, heatmap, 0).astype(np.float32))
    with pytest.raises(HarvestError, match="person heatmaps"):
        person_masked_heatmaps(heatmaps, rois, own[0][0], own[1][:, None], CONFIG)


@pytest.fixture(scope="module")
def bottom_up_harvest(tmp_path_factory):
    """A bottom-up heatmaps.zarr session of 3 people (the pair passing 0.5 m apart at frame 4),
    harvested through the stages. Shared by the module's tests: a test that changes the session
    changes a copy of it."""
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from storage_schemas.configs import FusionConfig, PipelineConfig

    session = make_multiperson_session(tmp_path_factory.mktemp("sessions") / "bottom-up", num_frames=8,
                                       num_people=3, form="heatmaps", pass_frame=4)
    ctx = HarvestContext(load_session(session.path), str(tmp_path_factory.mktemp("store")),
                         PipelineConfig(fusion=FusionConfig(grid_size=32)))
    run_all_stages(ctx)
    return session, ctx


def test_full_frame_heatmaps_are_harvested_for_everyone(bottom_up_harvest):
    from harvest_tasks.products.rounds import read_finished_persons

    session, ctx = bottom_up_harvest
    assert ctx.session.full_frame_heatmaps and ctx.session.evidence == "full-frame"
    assert {"heatmaps", "rois", "keypoints2d"} <= set(ctx.round.array_keys())
    persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
    assert len(persons) == session.truth.shape[1]
    for person in persons:
        # each track is one true person throughout, within a few cm (PS on masked heatmaps, 32^3 grid)
        errors = []
        for truth in np.moveaxis(session.truth, 1, 0):
            both = person.present & np.isfinite(truth).all(-1).all(-1)
            errors.append(np.nanmean(np.linalg.norm(person.mean[both] - truth[both], axis=-1)) if both.any() else np.inf)
        assert min(errors) < 0.06
        assert person.present.sum() == np.isfinite(session.truth[:, int(np.argmin(errors))]).all(-1).all(-1).sum()


def test_persons_one_reads_full_frame_heatmaps_as_one_subject(bottom_up_harvest, tmp_path):
    from harvest_tasks.session.loading import load_session

    session, _ = bottom_up_harvest
    copy = shutil.copytree(session.path, tmp_path / session.path.name)
    with open(copy / "session.toml", "a") as manifest:
        manifest.write("persons = 1\n")
    one = load_session(copy)
    assert one.full_frame_heatmaps and one.evidence == "subject"
