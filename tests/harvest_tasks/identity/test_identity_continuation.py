"""Which candidate continues a known identity after a gap (continuation.py), against hand-made
scenes: the speed veto, the prediction from the path, the gate grown with the gap, ambiguity (and
who may rival whom), partial poses, and a 2e-4 nudge of the candidates leaving every choice as it
was."""

import numpy as np
import pytest

from harvest_tasks.identity.continuation import continue_identity
from harvest_tasks.identity.link_costs import link_costs
from harvest_tasks.identity.tracklets import Tracklet
from harvest_tasks.synthetic.identity_scenes import straight_walk
from storage_schemas.configs import TrackingConfig

CONFIG = TrackingConfig()
FPS = 30.0
BODY = straight_walk(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))[0]  # (17, 3) a standing body
# Walking along x at 1.5 m/s: 0.05 m a frame, the last of its 6 frames at x = 0.25.
PATH = BODY + np.arange(6)[:, None, None] * np.array([0.05, 0.0, 0.0])
GAP = 10  # frames: 1/3 s, the speed limit 3 m/s x 1/3 s + 0.2 m = 1.2 m from the last pose
# The path predicts x = 0.25 + 10 x 0.05 = 0.75. The expected miss grows from 0.1 + 0.5/30 m
# (one frame) to 0.1 + 0.5/3 m: the one-frame gate of 0.5 m and margin of 0.3 m become 1.14 m and
# 0.69 m here.
SCALE = (0.1 + 0.5 / 3) / (0.1 + 0.5 / 30)


def _at(x: float, y: float = 0.0) -> np.ndarray:
    return BODY + np.array([x, y, 0.0])


def _continue(candidates, path=PATH, gap=GAP):
    return continue_identity(path, gap, np.stack(candidates), FPS, CONFIG)


SCENES = {  # name: (candidates, the one chosen, ambiguous)
    "on the path": ([_at(0.77), _at(0.75, 1.5)], 0, False),
    "nearer but too fast": ([_at(1.55), _at(-0.25)], 1, False),
    "two within the margin": ([_at(0.75, 0.2), _at(0.75, -0.6)], 0, True),
    "the rival beyond the margin": ([_at(0.75, 0.2), _at(0.75, -0.95)], 0, False),
}


@pytest.mark.parametrize("name", SCENES)
def test_the_candidate_on_the_path_continues_it(name):
    candidates, chosen, ambiguous = SCENES[name]
    decision = _continue(candidates)
    assert decision.chosen == chosen
    assert decision.ambiguous is ambiguous


def test_a_candidate_beyond_max_speed_across_the_gap_is_vetoed():
    too_far = _at(0.25 + 1.3)  # 1.3 m from the last pose in 1/3 s; 0.8 m from the prediction, inside its gate
    decision = _continue([too_far, _at(0.25 - 1.5)])
    assert decision.chosen is None and not decision.ambiguous
    assert decision.too_fast.tolist() == [True, True]
    # the same move over a gap twice as long is a walk, and it continues the identity
    assert _continue([too_far], gap=2 * GAP).chosen == 0
    # the veto is the links' own: a tracklet so far after the path's end is no link at all
    tracklets = [Tracklet(0, np.zeros(6, int), PATH), Tracklet(5 + GAP, np.zeros(1, int), too_far[None])]
    assert link_costs(tracklets, [], FPS, CONFIG).vetoed == 1


def test_a_nearer_but_impossible_candidate_loses_to_a_farther_feasible_one():
    nearer, farther = _at(1.55), _at(-0.25)  # 0.8 m and 1.0 m from the prediction
    decision = _continue([nearer, farther])
    assert decision.misses[0] < decision.misses[1]
    assert decision.too_fast.tolist() == [True, False]
    assert decision.chosen == 1 and not decision.ambiguous  # an impossible candidate is no rival


def test_only_candidates_that_could_be_two_people_rival_each_other():
    candidates, _, _ = SCENES["two within the margin"]
    one_reading = np.array([[True, False], [False, True]])  # two readings of the same detections
    decision = continue_identity(PATH, GAP, np.stack(candidates), FPS, CONFIG, distinct=one_reading)
    assert decision.chosen == 0 and not decision.ambiguous
    decision = continue_identity(PATH, GAP, np.stack(candidates), FPS, CONFIG, distinct=~np.eye(2, dtype=bool))
    assert decision.ambiguous


def test_the_gate_and_the_margin_grow_with_the_gap():
    # back towards the last pose: within the speed limit, just beyond (then within) the grown gate
    beyond, within = _at(0.75 - 0.5 * SCALE - 0.02), _at(0.75 - 0.5 * SCALE + 0.02)
    assert not _continue([beyond]).too_fast[0]
    assert _continue([beyond]).chosen is None
    assert _continue([within]).chosen == 0
    rival = _at(0.75 - 0.3 * SCALE + 0.02)  # within the grown margin of a candidate on the prediction
    assert _continue([_at(0.75), rival]).ambiguous
    assert not _continue([_at(0.75), _at(0.75 - 0.3 * SCALE - 0.02)]).ambiguous
    # one frame after the path's end: the tracklets' own margin (the prediction at x = 0.30)
    assert _continue([_at(0.30), _at(0.01)], gap=1).ambiguous
    assert not _continue([_at(0.30), _at(-0.01)], gap=1).ambiguous


def test_the_prediction_carries_the_velocity_at_most_the_horizon():
    late = 60  # 2 s: the path's velocity is carried 0.5 s, 0.75 m, not 3 m
    decision = _continue([_at(0.25 + 0.75), _at(0.25 + 3.0)], gap=late)
    assert decision.chosen == 0
    np.testing.assert_allclose(decision.misses[0], 0.0, atol=1e-9)


def test_partial_poses_are_compared_on_the_points_both_know():
    torso = [11, 12, 5, 6]  # hips and shoulders only, as a tracker's detections give
    partial_path = np.full_like(PATH, np.nan)
    partial_path[:, torso] = PATH[:, torso]
    candidate = np.full_like(BODY, np.nan)
    candidate[torso] = _at(0.75)[torso]
    bystander = _at(-0.05)  # every joint known, nearer the last pose, off the path
    decision = _continue([bystander, candidate], path=partial_path)
    assert decision.chosen == 1 and not decision.ambiguous
    np.testing.assert_allclose(decision.misses, [0.8, 0.0], atol=1e-9)
    nothing_shared = np.full_like(BODY, np.nan)
    nothing_shared[:4] = _at(0.75)[:4]  # head joints only: nothing the path knows
    decision = _continue([nothing_shared], path=partial_path)
    assert decision.chosen is None and decision.too_fast.tolist() == [True]
    with pytest.raises(ValueError, match="at least one frame"):
        _continue([candidate], gap=0)


@pytest.mark.parametrize("name", SCENES)
def test_a_nudge_of_the_candidates_leaves_the_choice_as_it_was(name):
    candidates, chosen, ambiguous = SCENES[name]
    rng = np.random.default_rng(7)
    for _ in range(5):
        nudged = [c + rng.choice([-2e-4, 2e-4], c.shape) for c in candidates]
        decision = _continue(nudged)
        assert (decision.chosen, decision.ambiguous) == (chosen, ambiguous)
