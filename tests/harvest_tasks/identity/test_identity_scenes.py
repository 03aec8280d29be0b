"""Who is who on synthetic scenes, scored by motmetrics against the true person of each detection:
close crossings (also with one missed, then the other), a person out of every view and back, a
double, one person leaving as another enters, ghosts, `persons = N`, and a 2e-4 change of every
coordinate."""

import numpy as np
import pytest

from harvest_tasks.identity import identify_people
from harvest_tasks.products.evaluation.identity_metrics import identity_score
from harvest_tasks.synthetic.identity_scenes import absent, scene_detections, straight_walk, with_double, with_ghost
from harvest_tasks.synthetic.multiperson import multiperson_walks
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
EDGES = SKELETON.edge_indices
FPS = 30.0


def score(truth, frames, identities):
    present = [np.flatnonzero(np.isfinite(truth[f]).all(-1).any(-1)) for f in range(len(truth))]
    return identity_score(present, [truth[f, p] for f, p in enumerate(present)], identities.ids, frames)


def assert_one_identity_per_person(truth, frames, identities):
    result = score(truth, frames, identities)
    people = int(np.isfinite(truth).all(-1).any(-1).any(0).sum())
    assert result.id_switches == 0, result
    assert result.identities_per_person == dict.fromkeys(range(people), 1), result
    assert result.unmatched_identities == (), result
    assert len(identities.persons) == people, identities.lineage
    assert result.idf1 > 0.97 and result.mota > 0.95, result
    return result


def crossing(separation, seed=0):
    truth = multiperson_walks(60, 2, FPS, SKELETON, seed=seed, min_separation=separation)
    return truth, *scene_detections(truth, seed)


def crossing_missed_in_turn(separation, seed=0):
    # At the pass one is missed, then the other the frame after: the tracklet of the one missed
    # second must not go on with the first, whom only their own missed tracklet claims.
    truth = multiperson_walks(60, 2, FPS, SKELETON, seed=seed, min_separation=separation)
    truth[30, 0] = truth[31, 1] = np.nan
    return truth, *scene_detections(truth, seed)


def overtaking(seed=0):
    # The faster one passes the slower 0.25 m to its side at about frame 50.
    truth = np.stack([straight_walk(90, (-1.5, 0.0, 0.0), (1.2, 0.0, 0.0), FPS, 1.0),
                      straight_walk(90, (-0.5, 0.25, 0.0), (0.6, 0.0, 0.0), FPS, 0.96, phase=1.0)], axis=1)
    return truth, *scene_detections(truth, seed)


def out_of_view(gap, seed=0):
    truth = multiperson_walks(150, 3, FPS, SKELETON, seed=seed)
    truth[20:20 + gap, 0] = np.nan
    return truth, *scene_detections(truth, seed)


def side_by_side(separation, frames=40, seed=0):
    truth = np.stack([straight_walk(frames, (0.0, 0.0, 0.0), (0.8, 0.0, 0.0), FPS, 1.0),
                      straight_walk(frames, (0.0, separation, 0.0), (0.8, 0.0, 0.0), FPS, 1.03, phase=0.5)], axis=1)
    return truth, *scene_detections(truth, seed)


def handover(second_scale, seed=0):
    # One person walks out of the scene at frame 40; at frame 44 someone walks in where they would be.
    first = straight_walk(80, (-2.0, 0.0, 0.0), (1.2, 0.0, 0.0), FPS, 0.93)
    second = straight_walk(80, (-2.0, 0.0, 0.0), (1.2, 0.0, 0.0), FPS, second_scale)
    truth = np.stack([absent(first, slice(40, None)), absent(second, slice(None, 44))], axis=1)
    return truth, *scene_detections(truth, seed)


@pytest.mark.parametrize("separation", [0.2, 0.25, 0.3])
def test_two_people_crossing_close_keep_their_ids(separation):
    truth, frames, _ = crossing(separation)
    identities = identify_people(frames, EDGES, FPS)
    assert_one_identity_per_person(truth, frames, identities)
    assert identities.lineage.doubles_merged == 0


@pytest.mark.parametrize("separation", [0.2, 0.3, 0.4])
@pytest.mark.parametrize("seed", [0, 1])
def test_two_people_crossing_close_and_missed_in_turn_keep_their_ids(separation, seed):
    truth, frames, _ = crossing_missed_in_turn(separation, seed)
    assert_one_identity_per_person(truth, frames, identify_people(frames, EDGES, FPS))


def test_one_overtaking_another_close_keeps_their_ids():
    truth, frames, _ = overtaking()
    assert_one_identity_per_person(truth, frames, identify_people(frames, EDGES, FPS))


@pytest.mark.parametrize("gap", [15, 30, 60])
def test_a_person_out_of_every_view_comes_back_with_their_id(gap):
    truth, frames, who = out_of_view(gap)
    identities = identify_people(frames, EDGES, FPS)
    assert_one_identity_per_person(truth, frames, identities)
    person = {int(i) for ids, people in zip(identities.ids, who) for i, p in zip(ids, people) if p == 0}
    (identity,) = person
    assert len(identities.lineage.identities[identity]) >= 2  # its tracklets before and after the gap, linked
    assert any(link.gap == gap + 1 for link in identities.lineage.links)


def test_a_double_is_merged_into_one_identity():
    truth, frames, who = side_by_side(0.8)
    frames, who = with_double(frames, who, person=0, during=range(10, 30))
    identities = identify_people(frames, EDGES, FPS)
    assert identities.lineage.doubles_merged == 20
    assert_one_identity_per_person(truth, frames, identities)
    for f in range(10, 30):
        first, second = np.flatnonzero(who[f] == 0)
        merged = identities.merged_into[f]
        assert (merged[first], merged[second]) in ((-1, first), (second, -1))  # one kept, the other merged into it


@pytest.mark.parametrize("separation", [0.2, 0.25, 0.3])
def test_two_people_standing_close_are_not_merged(separation):
    truth, frames, _ = side_by_side(separation)
    identities = identify_people(frames, EDGES, FPS)
    assert identities.lineage.doubles_merged == 0
    assert_one_identity_per_person(truth, frames, identities)


def test_someone_entering_where_another_left_is_someone_else():
    truth, frames, _ = handover(second_scale=1.07)
    identities = identify_people(frames, EDGES, FPS)
    assert_one_identity_per_person(truth, frames, identities)
    assert identities.lineage.links == ()


def test_the_same_person_leaving_and_entering_again_is_linked():
    first = straight_walk(80, (-2.0, 0.0, 0.0), (1.2, 0.0, 0.0), FPS, 0.93)
    truth = absent(first, slice(40, 44))[:, None]
    frames, _ = scene_detections(truth)
    identities = identify_people(frames, EDGES, FPS)
    assert_one_identity_per_person(truth, frames, identities)
    (link,) = identities.lineage.links
    assert link.gap == 5 and link.signature == 0  # alike limbs: nothing against the link


def test_a_ghost_of_a_few_frames_is_no_identity():
    truth, frames, who = side_by_side(0.8)
    ghost = straight_walk(1, (2.0, 2.0, 0.0), (0.0, 0.0, 0.0), FPS)[0]
    frames, who = with_ghost(frames, who, ghost, range(12, 15))
    identities = identify_people(frames, EDGES, FPS)
    assert_one_identity_per_person(truth, frames, identities)  # the ghost, id -1, is no identity to score
    assert all(ids[w < 0] == -1 for ids, w in zip(identities.ids, who) if (w < 0).any())


def test_the_capacity_links_pieces_rather_than_keeping_the_longest_tracks():
    # Person 1 is out of view for 2 s and comes back measured 10 % larger (as a far camera's
    # triangulation can): a link dearer than a birth. A ghost stands for 8 frames meanwhile.
    # Uncapped: 4 identities. With persons = 2, person 1's pieces are linked and the ghost left out,
    # where keeping the 2 longest tracks would have kept the first piece alone.
    before = straight_walk(120, (-2.0, 1.0, 0.0), (1.25, 0.0, 0.0), FPS, 0.95)
    after = straight_walk(120, (-2.0, 1.0, 0.0), (1.25, 0.0, 0.0), FPS, 1.05)
    person = np.where(np.arange(120)[:, None, None] < 40, before, after)
    truth = np.stack([straight_walk(120, (0.0, -1.0, 0.0), (0.0, 0.0, 0.0), FPS, 0.95), absent(person, slice(40, 100))],
                     axis=1)
    frames, who = scene_detections(truth)
    ghost = straight_walk(1, (-2.5, -3.0, 0.0), (0.0, 0.0, 0.0), FPS)[0]
    frames, who = with_ghost(frames, who, ghost, range(60, 68))
    uncapped = identify_people(frames, EDGES, FPS)
    assert len(uncapped.persons) == 4
    capped = identify_people(frames, EDGES, FPS, capacity=2)
    assert len(capped.persons) == 2
    given = {int(i) for ids, w in zip(capped.ids, who) for i in ids[w == 1]}
    assert len(given) == 1 and -1 not in given
    assert all(ids[w < 0] == -1 for ids, w in zip(capped.ids, who) if (w < 0).any())
    assert sorted(len(path) for path in capped.lineage.identities) == [1, 2]


def test_ids_run_in_order_of_first_appearance_and_repeat():
    truth = multiperson_walks(60, 4, FPS, SKELETON, seed=2)  # the last one enters at frame 15
    frames, _ = scene_detections(truth, seed=2)
    identities = identify_people(frames, EDGES, FPS)
    firsts = [p.first for p in identities.persons]
    assert [p.id for p in identities.persons] == [0, 1, 2, 3] and firsts == sorted(firsts) and firsts[-1] == 15
    again = identify_people([f.copy() for f in frames], EDGES, FPS)
    assert all(np.array_equal(a, b) for a, b in zip(identities.ids, again.ids))


SCENES = {
    "crossing 0.2 m": lambda: crossing(0.2),
    "crossing 0.25 m": lambda: crossing(0.25, seed=1),
    "crossing 0.3 m, missed in turn": lambda: crossing_missed_in_turn(0.3),
    "overtaking": overtaking,
    "out of view 30": lambda: out_of_view(30),
    "out of view 60": lambda: out_of_view(60, seed=1),
    "handover": lambda: handover(1.07),
    "side by side 0.2 m": lambda: side_by_side(0.2),
}


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_a_tiny_change_of_every_coordinate_leaves_the_ids(scene):
    truth, frames, _ = SCENES[scene]()
    rng = np.random.default_rng(7)
    nudged = [f + rng.uniform(-2e-4, 2e-4, f.shape) for f in frames]
    before, after = identify_people(frames, EDGES, FPS), identify_people(nudged, EDGES, FPS)
    assert all(np.array_equal(a, b) for a, b in zip(before.ids, after.ids))
    assert len(before.lineage.identities) == len(after.lineage.identities)


def test_a_tiny_change_leaves_the_ids_of_a_double():
    truth, frames, who = side_by_side(0.8)
    frames, who = with_double(frames, who, person=0, during=range(10, 30))
    rng = np.random.default_rng(8)
    before = identify_people(frames, EDGES, FPS)
    after = identify_people([f + rng.uniform(-2e-4, 2e-4, f.shape) for f in frames], EDGES, FPS)
    assert all(np.array_equal(a, b) for a, b in zip(before.ids, after.ids))
    assert all(np.array_equal(a, b) for a, b in zip(before.merged_into, after.merged_into))


def _split_estimate(pose: np.ndarray, spread: float = 0.4) -> np.ndarray:
    """The same body estimated otherwise: every joint `spread` off along x, half one way and half
    the other (the nose not), so its mean position is the body's but no joint is where it was."""
    signs = np.zeros(len(pose))
    signs[1::2], signs[2::2] = 1.0, -1.0
    return pose + spread * signs[:, None] * np.array([1.0, 0.0, 0.0])


@pytest.mark.parametrize("capacity", [1, None])
def test_one_body_seen_as_two_people_for_a_while_stays_one_identity(capacity):
    """Frame 20 holds two 3D people of one body (the association split it: the same mean place,
    joints 0.4 m apart, so no double test can merge them), each starting a tracklet; frames 21-27
    only the split estimate, frames 28 on the body again: the identity takes the split tracklet,
    which shares frame 20 with the one before it, rather than lose frames 21-27 (seen on
    Demo_MultiPerson's frames 54-61)."""
    walk = straight_walk(60, (0.0, 0.0, 0.0), (0.8, 0.0, 0.0))
    frames = [pose[None] for pose in walk]
    frames[20] = np.stack([walk[20], _split_estimate(walk[20])])
    for f in range(21, 28):
        frames[f] = _split_estimate(walk[f])[None]
    identities = identify_people(frames, SKELETON.edge_indices, 30.0, capacity)
    assert len(identities.persons) == 1
    person = identities.persons[0]
    assert (person.first, person.last, person.frames) == (0, 59, 60)
    assert identities.ids[20].tolist() == [0, -1]  # the earlier tracklet's detection kept
    assert identities.merged_into[20].tolist() == [-1, 0]  # the other merged into it, a double
    assert any(link.gap <= 0 for link in identities.lineage.links)


def test_a_person_leaving_as_another_arrives_a_step_away_is_not_linked_across_the_shared_frame():
    """Overlap is for one body: someone starting 1 m from where another is, in a frame both are
    seen in, is someone else, whatever the capacity."""
    first = absent(straight_walk(40, (0.0, 0.0, 0.0), (0.8, 0.0, 0.0)), slice(21, None))
    second = absent(straight_walk(40, (1.0, 1.0, 0.0), (0.8, 0.0, 0.0), phase=1.0), slice(0, 20))
    frames, _ = scene_detections(np.stack([first, second], axis=1), seed=2)
    identities = identify_people(frames, SKELETON.edge_indices, 30.0, None)
    assert [(p.first, p.last) for p in identities.persons] == [(0, 20), (20, 39)]
