"""Everyone from full-frame bottom-up heatmaps: peaks, per-joint 3D matches, skeleton assembly, the
association of the 2D people it gives, and one person's masked heatmaps."""

import shutil

import numpy as np
import pytest
import zarr
from pydantic import ValidationError
from scipy.ndimage import map_coordinates

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine, invert_affine
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.multiperson.assembly import Assembler, JointCandidates, tree_assembly
from harvest_tasks.multiperson.association import associate_frame
from harvest_tasks.multiperson.limbs import limb_length_ranges
from harvest_tasks.multiperson.bottom_up import bottom_up_people
from harvest_tasks.multiperson.full_frame_crops import view_crop, view_people_crops
from harvest_tasks.multiperson.full_frame_peaks import joint_candidates, local_maxima
from harvest_tasks.session.keypoints import render_keypoint_heatmaps
from harvest_tasks.synthetic.multiperson import ViewNoise, full_frame_roi, make_multiperson_session, view_people
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.configs import HUMAN_LIMB_RANGES, BottomUpConfig, PersonPSConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
NUM_JOINTS = SKELETON.num_joints
CONFIG = BottomUpConfig()
# Measured on the sessions below (3 people x 6 frames, and the pair passing 0.5 m apart) with the
# default assembly: per person and frame at most 4.3 cm, 2.4 cm on average; the generator's own 2D
# people give 2.3 cm and 1.9 cm. The torso-first assembly gives 6.6 cm at most (the frame after the
# pass, where the two right forearms, both within reach of either shoulder, are swapped), 2.8 cm
# on average.
FRAME_BOUND, MEAN_BOUND = 0.06, 0.035
TORSO_CONFIG = BottomUpConfig(assembly="torso")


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
    return associate_frame(bottom_up_people(candidates, session.rig, SKELETON, CONFIG)[0], session.rig,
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


@pytest.mark.parametrize("radius", [1, 2])
def test_local_maxima_are_those_of_a_max_pool_with_minus_infinity_padding(radius):
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(radius)
    # Coarse values make plateaus and ties between neighbours; peaks touch every border.
    maps = np.round(rng.random((3, 23, 31)) * 6).astype(np.float32) / 6
    maps[2] = 0.5  # one flat map: every cell is the maximum of its window
    pooled = F.max_pool2d(torch.from_numpy(maps)[None], 2 * radius + 1, stride=1, padding=radius)[0].numpy()
    expected = (maps == pooled) & (maps > 0.3)
    assert expected[:2].sum() > 20 and expected[:, 0].any() and expected[:, :, -1].any()
    found = np.zeros(maps.shape, bool)
    found[local_maxima(maps, 0.3, radius)] = True
    np.testing.assert_array_equal(found, expected)
    assert not any(len(index) for index in local_maxima(maps, 1.0, radius))
    # float16 maps, as a whole frame's are stored, with a score float16 cannot hold (0.3 rounds up to
    # 0.30004 there): the same cells as in float64, and negative values are no peaks.
    half = (maps - 0.2).astype(np.float16)
    wide = half.astype(np.float64)
    pooled = F.max_pool2d(torch.from_numpy(wide)[None], 2 * radius + 1, stride=1, padding=radius)[0].numpy()
    for score in (0.0, 0.3, float(np.float16(0.3))):
        found = np.zeros(maps.shape, bool)
        found[local_maxima(half, score, radius)] = True
        np.testing.assert_array_equal(found, (wide == pooled) & (wide > score))


@pytest.mark.slow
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


def joint_candidates_of(points: list[np.ndarray], support: float = 1.0) -> list[JointCandidates]:
    """JointCandidates of per-joint (M_j, 3) points, each seen in one view of its own (peak
    identities never shared), of equal support."""
    out = []
    for joint_points in points:
        joint_points = np.asarray(joint_points, dtype=float).reshape(-1, 3)
        count = len(joint_points)
        out.append(JointCandidates(joint_points, np.full((1, count, 3), np.nan), np.arange(count)[None],
                                   np.full(count, support)))
    return out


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
    for people in (tree_assembly(joint_candidates_of(points), SKELETON, CONFIG),
                   Assembler(joint_candidates_of(points), SKELETON, TORSO_CONFIG).people()):
        assert len(people) == 2
        for row in people:
            seen = [owners[j][row[j]] for j in range(NUM_JOINTS) if row[j] >= 0]
            assert len(set(seen)) == 1  # nobody holds another's joint
            assert len(seen) == NUM_JOINTS - (seen[0] == 1)
    assert tree_assembly(joint_candidates_of([np.zeros((0, 3))] * NUM_JOINTS), SKELETON, CONFIG) == []
    assert Assembler(joint_candidates_of([np.zeros((0, 3))] * NUM_JOINTS), SKELETON, TORSO_CONFIG).people() == []


def _brute_force_arms(candidates, torso_choice, config):
    """The best score of the arms (shoulder -> elbow -> wrist on each side) over every choice of an
    elbow and a wrist candidate or none, the torso fixed: the assembly's objective written out (a
    wrist without an elbow only within the arm's longest reach of the shoulder)."""
    ranges = limb_length_ranges(SKELETON, config)
    typical = ranges.mean(1)
    best_total = 0.0
    for side in ("left", "right"):
        shoulder, elbow, wrist = (SKELETON.index(f"{side}_{name}") for name in ("shoulder", "elbow", "wrist"))
        origin = candidates[shoulder].points[torso_choice[shoulder]]
        best = 0.0
        for e in [-1, *range(len(candidates[elbow].points))]:
            for w in [-1, *range(len(candidates[wrist].points))]:
                total, feasible = 0.0, True
                for joint, pick, parent_point in ((elbow, e, origin), (wrist, w, None)):
                    if pick < 0:
                        continue
                    point = candidates[joint].points[pick]
                    if joint == wrist:
                        if e < 0:
                            # No elbow: the wrist is bound by its reach from the shoulder alone.
                            reach = ranges[elbow, 1] + ranges[wrist, 1] + config.limb_tolerance
                            feasible = np.linalg.norm(point - origin) <= reach
                            total += candidates[joint].support[pick] if feasible else 0.0
                            continue
                        parent_point = candidates[elbow].points[e]
                    length = np.linalg.norm(point - parent_point)
                    low, high = ranges[joint]
                    if not (low - config.limb_tolerance <= length <= high + config.limb_tolerance):
                        feasible = False
                        break
                    total += candidates[joint].support[pick] - config.limb_cost * (length - typical[joint]) ** 2
                if feasible:
                    best = max(best, total)
        best_total += best
    return best_total


def test_assembly_of_the_limbs_is_exact_against_brute_force():
    """One torso (a candidate per torso joint), three candidates per elbow and wrist at random
    around it, of random support: the assembly's arms score what the exhaustive search finds best."""
    rng = np.random.default_rng(3)
    body = standing((0.0, 0.0, 0.0), 0.3)
    torso = [SKELETON.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
    arms = [SKELETON.index(f"{side}_{name}") for side in ("left", "right") for name in ("elbow", "wrist")]
    for trial in range(20):
        points = [np.zeros((0, 3))] * NUM_JOINTS
        for joint in torso:
            points[joint] = body[joint][None]
        for joint in arms:
            points[joint] = body[joint] + rng.normal(0, 0.15, (3, 3))
        candidates = joint_candidates_of(points)
        candidates = [JointCandidates(c.points, c.peaks, c.cells, rng.uniform(0.2, 3.0, len(c.points)))
                      for c in candidates]
        assembler = Assembler(candidates, SKELETON, CONFIG)
        chosen, score = assembler.person(torso[0], 0)
        torso_score = assembler.torso_of(torso[0], 0)[1]
        assert (chosen[torso] == 0).all()
        assert score - torso_score == pytest.approx(_brute_force_arms(candidates, chosen, CONFIG), abs=1e-9), trial


def test_assembly_follows_the_previous_frames_people():
    """Two people side by side and one elbow candidate between them that either could take: it goes
    to the one whose elbow was there in the previous frame."""
    bodies = [standing((0.0, 0.25, 0.0), 0.0, 0.4), standing((0.0, -0.25, 0.0), 0.0, 0.4)]
    elbow = SKELETON.index("right_elbow")
    points = []
    for joint in range(NUM_JOINTS):
        points.append(np.stack([bodies[0][joint], bodies[1][joint]]) if joint != elbow else
                      ((bodies[0][joint] + bodies[1][joint]) / 2)[None])
    candidates = joint_candidates_of(points)
    for owner in range(2):
        previous = np.stack(bodies).copy()
        previous[1 - owner, elbow] = np.nan
        previous[owner, elbow] = points[elbow][0]
        people = Assembler(candidates, SKELETON, CONFIG).people(previous)
        holder = [p for p, row in enumerate(people) if row[elbow] == 0]
        assert len(holder) == 1
        holder_body = people[holder[0]][SKELETON.index("left_hip")]
        assert np.allclose(candidates[SKELETON.index("left_hip")].points[holder_body], bodies[owner][SKELETON.index("left_hip")])


@pytest.mark.slow
def test_three_people_found_once_each_with_small_error(tmp_path):
    session, heatmaps, rois = session_arrays(tmp_path, num_people=3, num_frames=6)
    errors = [assert_everyone_once(frame_people(session, heatmaps, rois, frame), session.truth[frame])
              for frame in range(len(heatmaps))]
    assert max(e.max() for e in errors) < FRAME_BOUND
    assert np.mean(np.concatenate(errors)) < MEAN_BOUND


@pytest.mark.slow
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
    people2d, _ = bottom_up_people(candidates, rig, SKELETON, CONFIG)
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
    people2d, _ = bottom_up_people(candidates, rig, SKELETON, CONFIG)
    assert [view.shape for view in people2d] == [(0, NUM_JOINTS, 3)] * 5
    assert associate_frame(people2d, rig, SKELETON.edge_indices) == []
    with pytest.raises(HarvestError, match="bottom-up candidates"):
        bottom_up_people(candidates[:4], rig, SKELETON, CONFIG)


# --- one person's heatmaps ------------------------------------------------------------------------------------


def _two_peak_views():
    v, u = np.mgrid[0:32, 0:32]
    roi = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])  # two image px per heatmap cell
    peaks = np.array([[8.0, 10.0], [11.0, 10.0]])  # heatmap u, v: three cells apart, inside each other's radius
    heatmap = np.max([np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * 1.5**2)) for pu, pv in peaks], axis=0)
    heatmaps = np.stack([heatmap, heatmap])[:, None]  # (C=2, J=1, H, W)
    rois = np.stack([roi, roi])
    joints = np.concatenate([apply_affine(invert_affine(roi), peaks), np.ones((2, 1))], axis=-1)  # image px
    own = [np.stack([joints[p], joints[p]])[:, None] for p in range(2)]  # (C, J=1, 3)
    own[1][1] = np.nan  # person 1 has no joint in view 1
    return heatmap, heatmaps, rois, peaks, own, np.stack([u, v], axis=-1)


def _full_frame_cells(crop_rois: np.ndarray, rois: np.ndarray, size: int) -> np.ndarray:
    """(S, S, 2) the full-frame cell (u, v) of each crop cell of one view."""
    v, u = np.mgrid[0:size, 0:size]
    image = apply_affine(invert_affine(crop_rois), np.stack([u, v], axis=-1).astype(np.float64))
    return apply_affine(rois, image)


def _person_views(heatmaps, rois, people, person, config, crop=PersonPSConfig()):
    """The PS's views of `person` among people (P, C, J, 3) (NaN where unseen), as a full-frame
    round makes them: each view's 2D people's crops (`view_people_crops`), then the person's own
    (`member_crops`: blank, identity roi, where it has no joint) -> (C, J, S, S), (C, 2, 3)."""
    from harvest_tasks.evidence.people import member_crops

    crops, crop_rois = zip(*[view_people_crops(heatmaps[c], rois[c], people[:, c], config, crop)
                             for c in range(len(rois))])
    seen = np.isfinite(people[person, ..., :2]).all(-1).any(-1)  # (C,)
    return member_crops(np.stack(crops), np.stack(crop_rois), np.where(seen, person, -1))


def test_crop_heatmaps_keep_each_person_its_own_peak():
    heatmap, heatmaps, rois, peaks, own, cells = _two_peak_views()
    crop = PersonPSConfig(heatmap_size=16, heatmap_sigma=1e-3)  # no widening: the cells themselves
    masked = [_person_views(heatmaps, rois, np.stack(own), p, CONFIG, crop) for p in range(2)]
    assert masked[0][0].shape == (2, 1, 16, 16) and masked[0][0].dtype == np.float32
    for p in range(2):
        maps, crop_rois = masked[p]
        # A small person: the crop is a copy of whole full-frame cells, its roi says which.
        full = _full_frame_cells(crop_rois[0], rois[0], 16)
        assert np.allclose(full, np.round(full), atol=1e-9)
        fu, fv = np.round(full).astype(int).transpose(2, 0, 1)
        nearer = np.linalg.norm(cells - peaks[p], axis=-1) < np.linalg.norm(cells - peaks[1 - p], axis=-1)
        within = np.linalg.norm(cells - peaks[p], axis=-1) <= CONFIG.mask_radius
        expected = np.where(nearer & within, heatmap, 0)
        assert np.allclose(maps[0, 0], expected[fv, fu], atol=1e-6)
        # Every kept cell of the full frame is inside the crop: nothing of the person is cut off.
        assert np.isclose(maps[0, 0].sum(), expected.sum(), rtol=1e-5)
    assert not masked[1][0][1].any() and np.array_equal(masked[1][1][1], np.eye(2, 3))  # no joint: blank view
    # Where the other person has no joint, the radius alone cuts: its peak, 3 cells away, stays.
    maps, crop_rois = masked[0]
    full = np.round(_full_frame_cells(crop_rois[1], rois[1], 16)).astype(int)
    within = np.linalg.norm(cells - peaks[0], axis=-1) <= CONFIG.mask_radius
    assert np.allclose(maps[1, 0], np.where(within, heatmap, 0)[full[..., 1], full[..., 0]], atol=1e-6)


def test_a_joint_the_grouping_found_nowhere_keeps_the_unowned_cells_of_its_box():
    """A person's joint 2 the grouping gave it in no view: its crop keeps the cells of the person's
    box (its own joints' extent, widened by mask_radius) farther than twice mask_radius from
    another person's same joint, so its own missed peak stays, the other's peak and a peak outside
    the box do not. A joint found in 3D but not in this view stays blank here."""
    v, u = np.mgrid[0:64, 0:64]

    def peak(pu, pv):
        return np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * 1.5**2))

    roi = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # one image px per cell
    own = np.array([[20.0, 20.0, 1.0], [20.0, 40.0, 1.0], [np.nan, np.nan, np.nan]])  # joint 2 unseen
    other = np.full((1, 3, 3), np.nan)
    other[0, 2] = [22.0, 42.0, 1.0]  # the other person's joint 2, inside own's box
    heatmaps = np.stack([peak(20, 20), peak(20, 40), np.max([peak(22, 30), peak(22, 42), peak(40, 30)], axis=0)])
    crop = PersonPSConfig(heatmap_size=64, heatmap_sigma=1e-3)  # whole cells, no widening
    maps, crop_roi = view_crop(heatmaps, roi, own, other, CONFIG, crop, grouped=np.array([True, True, False]))
    full = np.round(_full_frame_cells(crop_roi, roi, 64)).astype(int)  # (S, S, 2) full-frame u, v
    in_box = ((full >= np.array([20, 20]) - CONFIG.mask_radius) & (full <= np.array([20, 40]) + CONFIG.mask_radius)).all(-1)
    far = np.linalg.norm(full - other[0, 2, :2], axis=-1) > 2 * CONFIG.mask_radius
    inside = ((full >= 0) & (full < 64)).all(-1)
    expected = np.where(in_box & far & inside, heatmaps[2][np.clip(full[..., 1], 0, 63), np.clip(full[..., 0], 0, 63)], 0)
    assert np.allclose(maps[2], expected, atol=1e-6)
    at = apply_affine(crop_roi, np.array([[22.0, 30.0]]))[0].round().astype(int)
    assert maps[2][at[1], at[0]] == pytest.approx(1.0, abs=1e-6)  # its own missed peak
    assert maps[2].max() == pytest.approx(1.0, abs=1e-6) and (maps[2] < 0.5)[expected == 0].all()
    # Without a 3D joint per person (grouped None), a joint unseen in this view counts as not found.
    assert np.array_equal(view_crop(heatmaps, roi, own, other, CONFIG, crop)[0], maps)
    # Found in 3D (other views place it): blank here; and nothing unowned when the option is off.
    assert not view_crop(heatmaps, roi, own, other, CONFIG, crop, grouped=np.ones(3, bool))[0][2].any()
    off = CONFIG.model_copy(update={"unowned_evidence": False})
    assert not view_crop(heatmaps, roi, own, other, off, crop, grouped=np.array([True, True, False]))[0][2].any()
    assert np.array_equal(view_crop(heatmaps, roi, own, other, off, crop)[0][:2], maps[:2])


def test_crop_heatmaps_of_a_large_person_sample_the_full_frame_maps():
    """A person larger than the crop: the crop is coarser than the maps, each cell the bilinear
    sample of the full-frame map where its roi puts it."""
    v, u = np.mgrid[0:64, 0:64]
    heatmap = np.exp(-((u - 20.0) ** 2 + (v - 30.0) ** 2) / (2 * 3.0**2)) + np.exp(
        -((u - 50.0) ** 2 + (v - 12.0) ** 2) / (2 * 3.0**2))
    rois = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    own = np.array([[[20.0, 30.0, 1.0], [50.0, 12.0, 1.0]]])  # two joints 36 cells apart
    heatmaps = np.stack([heatmap, heatmap])[None]  # (C=1, J=2, H, W)
    config = CONFIG.model_copy(update={"mask_radius": 100.0})
    maps, crop_rois = _person_views(heatmaps, rois, own[None], 0, config,
                                    PersonPSConfig(heatmap_size=16, crop_margin=0.25, heatmap_sigma=1e-3))
    full = _full_frame_cells(crop_rois[0], rois[0], 16)
    assert (np.diff(full[0, :, 0]) > 1).all()  # coarser than the maps
    expected = map_coordinates(heatmap, [full[..., 1], full[..., 0]], order=1, mode="grid-constant", cval=0.0)
    assert np.allclose(maps[0, 0], expected, atol=1e-5)
    # Both joints lie inside the crop.
    assert (apply_affine(crop_rois[0], own[0, :, :2]) >= 0).all() and (apply_affine(crop_rois[0], own[0, :, :2]) <= 15).all()


def test_crop_heatmaps_widen_narrow_peaks_keeping_their_place_and_height():
    """A full-frame peak narrower than the PS voxels is widened to `heatmap_sigma` crop cells: its
    maximum stays where and how high it was."""
    v, u = np.mgrid[0:32, 0:32]
    heatmap = 0.8 * np.exp(-((u - 12.0) ** 2 + (v - 15.0) ** 2) / (2 * 0.5**2))
    rois = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    own = np.array([[[12.0, 15.0, 0.8]]])
    maps, crop_rois = _person_views(heatmap[None, None], rois, own[None], 0, CONFIG,
                                    PersonPSConfig(heatmap_size=16, heatmap_sigma=2.0))
    peak = np.unravel_index(maps[0, 0].argmax(), maps[0, 0].shape)
    assert np.allclose(apply_affine(crop_rois[0], own[0, :, :2])[0], peak[::-1])
    assert maps[0, 0].max() == pytest.approx(0.8, rel=1e-5)
    # Two cells from the peak the map is the widened Gaussian's, not the narrow one's (~0).
    assert maps[0, 0][peak[0], peak[1] + 2] == pytest.approx(0.8 * np.exp(-4 / (2 * (2.0**2 + 0.5**2))), rel=0.05)


@pytest.fixture(scope="module")
def bottom_up_harvest(tmp_path_factory):
    """A bottom-up heatmaps.zarr session of 3 people (the pair passing 0.5 m apart at frame 4),
    harvested through the stages. Shared by the module's tests: a test that changes the session
    changes a copy of it."""
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from storage_schemas.configs import FusionConfig, PersonsConfig, PipelineConfig, TrackingConfig

    session = make_multiperson_session(tmp_path_factory.mktemp("sessions") / "bottom-up", num_frames=8,
                                       num_people=3, form="heatmaps", pass_frame=4)
    # The third person is seen in 4 frames of the 8, fewer than an identity needs by default (5).
    tracking = TrackingConfig(confirm_frames=3)
    ctx = HarvestContext(load_session(session.path), str(tmp_path_factory.mktemp("store")),
                         PipelineConfig(fusion=FusionConfig(grid_size=32), persons=PersonsConfig(tracking=tracking)))
    run_all_stages(ctx)
    return session, ctx


@pytest.mark.slow
def test_full_frame_heatmaps_are_harvested_for_everyone(bottom_up_harvest):
    from harvest_tasks.products.rounds import read_finished_persons

    session, ctx = bottom_up_harvest
    assert ctx.session.full_frame_heatmaps and ctx.session.evidence == "full-frame"
    # The round holds each view's 2D people and their crops, not a copy of the full-frame maps.
    arrays = set(ctx.round.array_keys())
    assert {"keypoints2d", "crop_heatmaps", "crop_rois"} <= arrays and not {"heatmaps", "rois"} & arrays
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


@pytest.mark.slow
def test_persons_one_reads_full_frame_heatmaps_as_one_subject(bottom_up_harvest, tmp_path):
    from harvest_tasks.session.loading import load_session

    session, _ = bottom_up_harvest
    copy = shutil.copytree(session.path, tmp_path / session.path.name)
    with open(copy / "session.toml", "a") as manifest:
        manifest.write("persons = 1\n")
    one = load_session(copy)
    assert one.full_frame_heatmaps and one.evidence == "subject"


# --- bad input to the full-frame path ------------------------------------------------------------------------


def _copy_with_heatmaps(session_path, tmp_path, fill):
    """A copy of a bottom-up session whose heatmaps are replaced by fill(heatmaps) -> its path."""
    copy = shutil.copytree(session_path, tmp_path / session_path.name)
    group = zarr.open_group(str(copy / "heatmaps.zarr"), mode="r+")
    group["heatmaps"][:] = fill(group["heatmaps"][:]).astype(np.float16)
    return copy


@pytest.mark.slow
def test_heatmaps_of_zeros_are_a_harvest_of_nobody_in_one_line(bottom_up_harvest, tmp_path):
    """Maps of zeros: the first stage finds nobody in any frame, and the persons stage says so in one
    line; what the first stage computed stays done, nothing of the persons stage is written."""
    from harvest_tasks.session.loading import SessionError, load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from storage_schemas.configs import FusionConfig, PipelineConfig

    session, _ = bottom_up_harvest
    copy = _copy_with_heatmaps(session.path, tmp_path, np.zeros_like)
    ctx = HarvestContext(load_session(copy), str(tmp_path / "store"), PipelineConfig(fusion=FusionConfig(grid_size=32)))
    with pytest.raises(SessionError, match="no person found") as error:
        run_all_stages(ctx)
    assert "\n" not in str(error.value)
    assert np.isnan(ctx.round["keypoints2d"][:]).all()
    assert "persons" not in set(ctx.round.array_keys())


@pytest.mark.slow
def test_a_thousand_peaks_per_map_are_bounded_by_max_candidates():
    """Noise with a thousand peaks per map: each joint keeps its best max_candidates, the best first,
    and the grouping over five such views finds no body in it."""
    rng = np.random.default_rng(5)
    rig = random_rig(5, radius=5.0, height=1.6, size=(640, 480), focal=400.0, seed=0, target=(0.0, 0.0, 0.9))
    roi = full_frame_roi((640, 480), 96)
    views = []
    for _ in rig:
        maps = np.zeros((NUM_JOINTS, 96, 96), np.float32)
        cells = rng.choice(96 * 96, size=(NUM_JOINTS, 1000), replace=True)
        for joint in range(NUM_JOINTS):
            maps[joint].flat[cells[joint]] = rng.uniform(0.2, 1.0, 1000)
        views.append(joint_candidates(maps, roi, CONFIG.min_score, CONFIG.nms_radius, CONFIG.max_candidates))
    assert all(len(joint) == CONFIG.max_candidates for view in views for joint in view)
    assert all((np.diff(joint[:, 2]) <= 0).all() for view in views for joint in view)
    people2d, joints = bottom_up_people(views, rig, SKELETON, CONFIG)
    assert len(joints) <= CONFIG.max_people and all(len(view) <= len(joints) for view in people2d)


def test_a_rig_whose_cameras_share_no_view_is_refused_before_anything_is_written(bottom_up_harvest, tmp_path):
    """Cameras turned to look out of the ring (a wrong rotation in the calibration): one line naming
    the problem, before the first stage writes anything."""
    import torch

    from harvest_tasks.geometry.camera import CameraGroup
    from harvest_tasks.geometry.capture_volume import shared_view_fraction
    from harvest_tasks.geometry.rotation import matrix_to_rodrigues
    from harvest_tasks.session.calibration import save_calibration_toml
    from harvest_tasks.session.loading import SessionError, load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from harvest_tasks.store.done import done_flags
    from storage_schemas.configs import PipelineConfig

    session, _ = bottom_up_harvest
    copy = shutil.copytree(session.path, tmp_path / session.path.name)
    about_face = np.diag([-1.0, 1.0, -1.0])  # half a turn about the camera's own y axis
    cameras = []
    for camera in session.rig:
        rotation = about_face @ camera.rotation_matrix
        cameras.append(camera._replace(rotation=matrix_to_rodrigues(torch.as_tensor(rotation)).numpy(),
                                       translation=-rotation @ camera.center))
    away = CameraGroup(cameras)
    assert shared_view_fraction(away) == 0 and shared_view_fraction(session.rig) > 0
    save_calibration_toml(away, copy / "calibration.toml")
    ctx = HarvestContext(load_session(copy), str(tmp_path / "store"), PipelineConfig())
    with pytest.raises(SessionError, match="no two cameras") as error:
        run_all_stages(ctx)
    assert "\n" not in str(error.value)
    assert not done_flags(ctx.round, "evidence", ctx.plan.num_chunks).any()
    assert np.isnan(ctx.round["keypoints2d"][:]).all() and not ctx.round["crop_heatmaps"][:].any()
