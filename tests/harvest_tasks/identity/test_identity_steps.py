"""Each step of the identity model against a closed form: pose measures, doubles, tracklets (ending on
ambiguity), link costs (speed veto, motion, signature, no overlap) and the linking's rewards."""

import numpy as np
import pytest
from scipy.stats import norm

from harvest_tasks.identity.doubles import double_pairs, merge_doubles
from harvest_tasks.identity.link_costs import Signature, link_costs, signature, signature_costs
from harvest_tasks.identity.linking import frame_reward, link_tracklets
from harvest_tasks.identity.poses import limb_lengths, mean_shift, pose_distances
from harvest_tasks.identity.tracklets import Tracklet, build_tracklets, end_velocity
from harvest_tasks.synthetic.identity_scenes import straight_walk
from storage_schemas.configs import TrackingConfig

CONFIG = TrackingConfig()
BODY = straight_walk(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))[0]  # (17, 3) a standing body


def test_pose_measures_use_the_joints_both_know():
    first = np.zeros((1, 3, 3))
    second = np.zeros((2, 3, 3))
    second[0, 0] = [3.0, 4.0, 0.0]
    second[1, :2] = np.nan
    second[1, 2] = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(pose_distances(first, second), [[5.0 / 3, 1.0]])
    assert pose_distances(first, np.full((1, 3, 3), np.nan))[0, 0] == np.inf
    np.testing.assert_allclose(mean_shift(first[0], second[1]), [1.0, 0.0, 0.0])
    assert np.isnan(mean_shift(first[0], np.full((3, 3), np.nan))).all()
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 3.0, 4.0], [np.nan, 0.0, 0.0]])
    np.testing.assert_allclose(limb_lengths(pose, [(0, 1), (1, 2)]), [5.0, np.nan])


def test_a_double_is_most_joints_within_a_few_cm_and_close_people_are_not():
    rng = np.random.default_rng(0)
    double = BODY + rng.normal(0, 0.02, BODY.shape)
    double[:3] += 0.5  # a few joints of the wrong association far off: still most within 10 cm
    neighbour = BODY + np.array([0.0, 0.2, 0.0])  # someone standing 0.2 m to the side
    pairs = double_pairs(np.stack([BODY, double, neighbour]), CONFIG)
    np.testing.assert_array_equal(pairs, [[False, True, False], [True, False, False], [False, False, False]])
    half = BODY.copy()
    half[:, 0] += np.where(np.arange(len(BODY)) < 9, 0.0, 0.3)  # 8 of 17 joints the same: under the 60 %
    assert not double_pairs(np.stack([BODY, half]), CONFIG)[0, 1]
    few = np.full_like(BODY, np.nan)
    few[:3] = BODY[:3]  # 3 shared joints: too few to tell
    assert not double_pairs(np.stack([BODY, few]), CONFIG)[0, 1]


def test_a_double_is_merged_into_its_best_seen_pose():
    rng = np.random.default_rng(1)
    poses = np.stack([BODY + rng.normal(0, 0.02, BODY.shape) for _ in range(3)] + [BODY + 1.0])
    poses[0, :4] = np.nan
    np.testing.assert_array_equal(merge_doubles(poses, config=CONFIG), [1, -1, 1, -1])  # most joints known
    np.testing.assert_array_equal(merge_doubles(poses, np.array([1, 1, 5, 0]), CONFIG), [2, 2, -1, -1])  # support
    assert merge_doubles(poses[:1], config=CONFIG).tolist() == [-1]


def test_a_tracklet_continues_where_it_is_sure_and_ends_on_ambiguity():
    walk = straight_walk(6, (0.0, 0.0, 0.0), (0.6, 0.0, 0.0))
    other = BODY + np.array([3.0, 0.0, 0.0])
    frames = [np.stack([walk[f], other]) for f in range(6)]
    # Frame 3: a second detection 6 cm beside the walker (the model merges such doubles before;
    # here none is): within the margin of the best, so the walker's tracklet ends there.
    rival = walk[3] + np.array([0.0, 0.06, 0.0])
    frames[3] = np.stack([walk[3], other, rival])
    tracklets, ambiguity_ends = build_tracklets(frames, config=CONFIG)
    spans = sorted((t.start, t.last, tuple(t.detections)) for t in tracklets)
    # The two tracklets the frame starts are each other's rival in frame 4: one ends there on the
    # ambiguity, the other, left without a detection, as a miss. A missed tracklet claims the
    # detection nearest its prediction until a tracklet starts there: the walker's of frame 4 ends
    # on that claim in frame 5, and the one frame 5 starts goes on.
    assert ambiguity_ends == 3
    assert spans == [(0, 2, (0, 0, 0)), (0, 5, (1,) * 6), (3, 3, (0,)), (3, 3, (2,)), (4, 4, (0,)), (5, 5, (0,))]
    far = [frames[0][:1], frames[0][:1] + np.array([0.6, 0.0, 0.0])]  # beyond the gate
    assert [t.length for t in build_tracklets(far, config=CONFIG)[0]] == [1, 1]
    assert [t.length for t in build_tracklets(far, [np.array([True]), np.array([False])], CONFIG)[0]] == [1]


def test_a_missed_person_claims_the_detection_near_their_prediction():
    # Two walk side by side 0.4 m apart: A is missed in frame 3, B in frame 4, where A is back.
    # B's tracklet, 0.4 m from A (inside the gate), must not go on with A: A's missed tracklet
    # claims A's detection, so B's ends there and A's detection starts a tracklet of its own.
    a = straight_walk(8, (0.0, 0.0, 0.0), (0.6, 0.0, 0.0))
    b = straight_walk(8, (0.0, 0.4, 0.0), (0.6, 0.0, 0.0))
    frames = [np.stack([a[f], b[f]]) for f in range(8)]
    frames[3], frames[4] = b[3:4], a[4:5]
    tracklets, ambiguity_ends = build_tracklets(frames, config=CONFIG)
    spans = sorted((t.start, t.last, tuple(t.detections)) for t in tracklets)
    assert spans == [(0, 2, (0, 0, 0)), (0, 3, (1, 1, 1, 0)), (4, 7, (0,) * 4), (5, 7, (1,) * 3)]
    assert ambiguity_ends == 1
    # A claim lasts velocity_horizon_s: A missed in frames 1..5 is no one's rival in frame 6 any
    # more with a horizon of 4 frames, and B's tracklet goes on with A as it did without claims.
    late = [np.stack([a[f], b[f]]) for f in range(8)]
    late[1:7] = [b[f:f + 1] for f in range(1, 6)] + [a[6:7]]
    spans = {horizon: [(t.start, t.last, tuple(t.detections)) for t in
                       build_tracklets(late, config=TrackingConfig(velocity_horizon_s=horizon / 30), fps=30.0)[0]]
             for horizon in (4, 6)}
    assert (0, 7, (1,) + (0,) * 7) in spans[4]
    assert (0, 5, (1,) + (0,) * 5) in spans[6] and (6, 7, (0, 0)) in spans[6]


def test_end_velocity_is_the_mean_move_per_frame():
    poses = np.stack([BODY + np.array([0.1 * f, 0.0, 0.0]) for f in range(8)])
    np.testing.assert_allclose(end_velocity(poses, 5), [0.1, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(end_velocity(poses[:1], 5), 0.0)


def still(start, length, where, scale=1.0):
    poses = np.stack([scale * BODY + np.asarray(where, dtype=float)] * length)
    return Tracklet(start, np.zeros(length, dtype=np.int64), poses)


def test_link_costs_veto_speed_and_overlap_and_price_the_miss():
    edges = [(0, 1)]
    tracklets = [still(0, 1, (0, 0, 0)), still(2, 1, (0.3, 0, 0)), still(2, 1, (0.5, 0, 0)), still(0, 3, (9, 9, 0))]
    costs = link_costs(tracklets, edges, fps=30.0, config=CONFIG)
    pairs = set(zip(costs.before.tolist(), costs.after.tolist()))
    # Over 2 frames, 1/15 s, a link may move 3 m/s x 1/15 s + 2 x 0.1 m = 0.4 m: 0 -> 1 (0.3 m) is
    # priced, 0 -> 2 (0.5 m) vetoed; 1 and 2 overlap 3 in time and each other: no pair.
    assert pairs == {(0, 1)} and costs.vetoed == 1
    sigma = CONFIG.motion_sigma + CONFIG.motion_sigma_per_s * 2 / 30
    assert costs.motion[0] == pytest.approx(0.5 * (0.3 / sigma) ** 2)
    assert costs.gaps.tolist() == [2]


def test_a_signature_weighs_each_limb_as_one_person_against_two():
    first = Signature(np.array([0.40, 0.30, 0.20]), np.array([0.01, 0.01, 0.01]))
    second = Signature(np.array([0.40, 0.35, 0.60]), np.array([0.01, 0.01, 0.01]))
    same = np.sqrt(2) * 0.01
    wrong, outlier = np.hypot(same, CONFIG.limb_outlier_spread), CONFIG.limb_outlier

    def likelihood(difference, spread):
        return (1 - outlier) * norm.pdf(difference, 0, spread) + outlier * norm.pdf(difference, 0, wrong)

    expected = [np.log(likelihood(d, np.hypot(same, np.sqrt(2) * CONFIG.limb_spread)) / likelihood(d, same))
                for d in (0.0, 0.05, 0.4)]
    assert signature_costs(first, second, CONFIG) == pytest.approx(sum(expected))
    assert expected[0] < 0 < expected[1]  # alike limbs speak for one person, 5 cm apart for two
    assert abs(expected[2]) < 0.05  # 40 cm apart: a wrong median, which speaks for neither
    unknown = Signature(np.array([np.nan, 0.30, np.nan]), np.array([np.nan, 0.01, np.nan]))
    assert signature_costs(first, unknown, CONFIG) == pytest.approx(expected[0])


def test_a_signature_is_the_median_limb_uncertain_by_its_spread():
    rng = np.random.default_rng(2)
    poses = np.zeros((400, 2, 3))
    poses[:, 1, 0] = 0.4 + rng.normal(0, 0.02, 400)
    measured = signature(poses, [(0, 1)], CONFIG)
    assert measured.medians[0] == pytest.approx(0.4, abs=0.005)
    spread = np.sqrt((3 * CONFIG.limb_noise**2 + 400 * 0.02**2) / 403)
    assert measured.sigmas[0] == pytest.approx(np.sqrt(CONFIG.limb_floor**2 + np.pi / 2 * spread**2 / 400), rel=0.1)


def test_an_identity_needs_confirm_frames_and_a_link_below_a_birth():
    assert frame_reward(100, CONFIG) == pytest.approx(CONFIG.birth_cost / (CONFIG.confirm_frames - 0.5))
    assert frame_reward(3, CONFIG) == pytest.approx(CONFIG.birth_cost / 2.5)  # a session shorter than confirm_frames
    edges = [(0, 1)]
    short = [still(0, CONFIG.confirm_frames - 1, (0, 0, 0))]
    assert link_tracklets(short, link_costs(short, edges, 30.0, CONFIG), 100, None, CONFIG)[0] == []
    enough = [still(0, CONFIG.confirm_frames, (0, 0, 0))]
    assert link_tracklets(enough, link_costs(enough, edges, 30.0, CONFIG), 100, None, CONFIG)[0] == [[0]]
    # Two pieces of one still person, 10 frames apart: linked; a one-frame piece beside is brought in.
    pieces = [still(0, 20, (0, 0, 0)), still(30, 1, (0.01, 0, 0)), still(31, 20, (0, 0, 0))]
    paths, links = link_tracklets(pieces, link_costs(pieces, edges, 30.0, CONFIG), 100, None, CONFIG)
    assert paths == [[0, 1, 2]] and [(link.before, link.after, link.gap) for link in links] == [(0, 1, 11), (1, 2, 1)]
