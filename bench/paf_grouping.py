"""OpenPose's greedy part-affinity parsing: one view's unassociated joint candidates -> 2D people.

For each limb (a, b) in the order given (OpenPose's starts at the torso, so people grow from it),
the candidate pairs with a positive part-affinity score are taken best first, no candidate of a or
b twice for that limb. A taken pair then:

* starts a person when neither end belongs to one yet;
* adds its free end to the person holding the other end, when that person has no joint of that
  type yet;
* merges the two people holding its ends, when they share no joint type (OpenPose's merge);
* is dropped otherwise (a conflict: the people already have other candidates there).

People with fewer than `min_joints` joints are dropped at the end: OpenPose drops those under 3,
4D Association (whose detection files Shelf comes in) those under 5, the default here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from harvest_tasks.session.keypoints import to_coco17

# (17,) indices into a BODY_25 person of each coco17 joint: person[BODY25_TO_COCO17] is coco17.
BODY25_TO_COCO17: np.ndarray = to_coco17("body_25")
BODY25_TO_COCO17.setflags(write=False)
DEFAULT_MIN_JOINTS = 5


def _limb_connections(scores: np.ndarray, valid_a: np.ndarray, valid_b: np.ndarray,
                      min_paf_score: float) -> list[tuple[int, int]]:
    """Candidate pairs (i, j) of one limb, best part-affinity score first, each candidate once.

    scores (n_a, n_b); valid_a (n_a,), valid_b (n_b,) bool: candidates with a positive score.
    """
    usable = (scores > min_paf_score) & valid_a[:, None] & valid_b[None, :]
    rows, cols = np.nonzero(usable)
    order = np.argsort(-scores[rows, cols], kind="stable")
    used_a, used_b, taken = set(), set(), []
    for i, j in zip(rows[order].tolist(), cols[order].tolist()):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            taken.append((i, j))
    return taken


def group_candidate_indices(candidates: Sequence[np.ndarray], pafs: Mapping[tuple[int, int], np.ndarray],
                            pairs: Sequence[tuple[int, int]],
                            min_joints: int = DEFAULT_MIN_JOINTS,
                            min_paf_score: float = 0.0) -> list[np.ndarray]:
    """People as candidate indices: each a (J,) int array, -1 for a joint not found.

    candidates: J arrays (n_j, 3) of x, y, score; pafs: (a, b) -> (n_a, n_b) scores for each pair
    of `pairs` (a missing or empty matrix is a limb with no connection).
    """
    num_joints = len(candidates)
    valid = [np.asarray(c, np.float64).reshape(-1, 3)[:, 2] > 0 for c in candidates]
    # owner[j][i]: the person holding candidate i of joint j, or -1.
    owner = [np.full(len(v), -1, dtype=np.int64) for v in valid]
    people: list[np.ndarray | None] = []
    for a, b in pairs:
        scores = pafs.get((a, b))
        if scores is None or np.size(scores) == 0:
            continue
        scores = np.asarray(scores, np.float64)
        if scores.shape != (len(valid[a]), len(valid[b])):
            raise ValueError(f"part affinities {a}-{b}: shape {scores.shape}, expected "
                             f"{(len(valid[a]), len(valid[b]))} (candidates of joints {a} and {b})")
        for i, j in _limb_connections(scores, valid[a], valid[b], min_paf_score):
            holder_a, holder_b = owner[a][i], owner[b][j]
            if holder_a < 0 and holder_b < 0:
                person = np.full(num_joints, -1, dtype=np.int64)
                person[a], person[b] = i, j
                owner[a][i] = owner[b][j] = len(people)
                people.append(person)
            elif holder_b < 0 or holder_a < 0:
                holder, joint, index = (holder_a, b, j) if holder_a >= 0 else (holder_b, a, i)
                if people[holder][joint] < 0:
                    people[holder][joint] = index
                    owner[joint][index] = holder
            elif holder_a != holder_b:
                kept, merged = min(holder_a, holder_b), max(holder_a, holder_b)
                if not ((people[kept] >= 0) & (people[merged] >= 0)).any():
                    for joint in np.flatnonzero(people[merged] >= 0):
                        people[kept][joint] = people[merged][joint]
                        owner[joint][people[merged][joint]] = kept
                    people[merged] = None
    return [person for person in people if person is not None and (person >= 0).sum() >= min_joints]


def group_people(candidates: Sequence[np.ndarray], pafs: Mapping[tuple[int, int], np.ndarray],
                 pairs: Sequence[tuple[int, int]], min_joints: int = DEFAULT_MIN_JOINTS,
                 min_paf_score: float = 0.0) -> list[np.ndarray]:
    """One view's people, each a (J, 3) array of x, y, score; x, y NaN and score 0 where a joint
    was not found. J = len(candidates); see `group_candidate_indices` for the arguments."""
    people = []
    for indices in group_candidate_indices(candidates, pafs, pairs, min_joints, min_paf_score):
        person = np.full((len(candidates), 3), np.nan)
        person[:, 2] = 0.0
        for joint in np.flatnonzero(indices >= 0):
            person[joint] = np.asarray(candidates[joint], np.float64).reshape(-1, 3)[indices[joint]]
        people.append(person)
    return people
