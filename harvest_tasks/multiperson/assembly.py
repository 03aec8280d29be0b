"""Everyone in one frame from the 3D candidates of their joints (docs/method.md, Several people),
in one of two ways (`persons.bottom_up.assembly`):

* "tree" (the default, `tree_assembly`): joint type by joint type along the skeleton tree from its
  root, each given to the people so far by an optimal assignment;
* "torso" (`Assembler`): people found in 3D, a torso first, then the limbs that hang from it, as
  follows.

* A torso: the candidate (or none) of each torso joint (shoulders, hips) near an anchor candidate,
  every two present ones at a plausible distance (the skeleton's limbs and TORSO_SPANS: all six
  distances, so two people's shoulders and hips side by side do not make one torso).
* Its limbs: each subtree hanging from a torso joint (arms, legs, head) by exact max-sum over the
  tree from that joint's candidate, or from the torso's centre, further by the torso's size, when
  that joint is missing (a missing joint never unties the rest: below a missing elbow, the wrist is
  still bound by the arm's longest reach from the shoulder). A person's score is its candidates'
  support (summed heatmap scores of the views that see them), less `limb_cost` per squared metre a
  limb is off the middle of its plausible range (a body's usual proportions over a mix of two).
* People in turn: the previous frame's people first, each through a torso candidate near its own
  torso, its candidates near its previous joints worth more (people move little between frames);
  then, strongest first, the best person through any torso candidate left. A person's peaks are
  then nobody else's, and the search stops when the best has fewer than `min_joints` joints (a
  crossing of rays, not a body).
* Then the limbs are given again to all the people found at once, joint type by joint type from the
  torso outwards, by an optimal assignment: a person taken early has no first claim on a
  neighbour's better-seen elbow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from storage_schemas.errors import HarvestError
from harvest_tasks.multiperson.limbs import limb_length_ranges, tree_distances
from storage_schemas.configs import BottomUpConfig
from storage_schemas.skeleton import Skeleton

TORSO_JOINTS = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")


@dataclass(frozen=True)
class JointCandidates:
    """One joint type's 3D candidates: points (M, 3) world, their peaks (C, M, 3) in each view
    (x, y px, score; NaN where a view does not support it), each peak's identity in its view (C, M)
    (its index among the view's candidates, -1 where none: a peak serves one person) and their
    support (M,), the peaks' summed scores."""

    points: np.ndarray
    peaks: np.ndarray
    cells: np.ndarray
    support: np.ndarray


# Distances between torso joints that no limb of the tree joins (world units, as HUMAN_LIMB_RANGES):
# across the shoulders and diagonally from a shoulder to the other hip.
TORSO_SPANS = {("left_shoulder", "right_shoulder"): (0.2, 0.55), ("left_shoulder", "right_hip"): (0.3, 0.9),
               ("right_shoulder", "left_hip"): (0.3, 0.9)}


def _torso_ranges(skeleton: Skeleton, ranges: np.ndarray, torso: list[int]) -> np.ndarray:
    """(T, T, 2) the plausible distance between every two torso joints: the tree's limbs between
    them (`ranges`), else TORSO_SPANS; (0, inf) for a pair neither names."""
    names = skeleton.joint_names
    spans = np.tile(np.array([0.0, np.inf]), (len(torso), len(torso), 1))
    for a, joint_a in enumerate(torso):
        for b, joint_b in enumerate(torso):
            if skeleton.parents[joint_b] == joint_a:
                spans[a, b] = spans[b, a] = ranges[joint_b]
            key = (names[joint_a], names[joint_b])
            if key in TORSO_SPANS:
                spans[a, b] = spans[b, a] = TORSO_SPANS[key]
    return spans


def _limb_value(length: np.ndarray, low: float, high: float, typical: float, config: BottomUpConfig) -> np.ndarray:
    """A limb's score term: minus `limb_cost` per squared metre off `typical`, -inf outside
    [low, high] widened by the tolerance."""
    inside = (length >= low - config.limb_tolerance) & (length <= high + config.limb_tolerance)
    return np.where(inside, -config.limb_cost * (length - typical) ** 2, -np.inf)


class Assembler:
    """One frame's people from its 3D joint candidates (the module doc).

    A person is a torso, then limbs. The torso: the candidate (or none) of each torso joint near
    an anchor candidate, every two present ones at a plausible distance (the tree's limbs and
    TORSO_SPANS: all six distances, so two people's shoulders and hips do not make one torso).
    The limbs: each subtree hanging from a torso joint (arms, legs, head) by exact max-sum over the
    tree from that joint's candidate, or from the torso's centre, further by the torso's size,
    when that joint is missing: a missing joint never unties the rest."""

    def __init__(self, candidates: list[JointCandidates], skeleton: Skeleton, config: BottomUpConfig):
        self.candidates, self.skeleton, self.config = candidates, skeleton, config
        self.ranges = limb_length_ranges(skeleton, config)
        self.typical = self.ranges.mean(1)
        self.torso = [skeleton.index(name) for name in TORSO_JOINTS if name in skeleton.joint_names]
        if len(self.torso) < 2:
            raise HarvestError(f"skeleton {skeleton.name}: needs at least two of the torso joints {TORSO_JOINTS} "
                               "to find people by")
        self.torso_ranges = _torso_ranges(skeleton, self.ranges, self.torso)
        parents = skeleton.parents
        self.children = [[c for c in range(skeleton.num_joints) if parents[c] == j] for j in range(skeleton.num_joints)]
        _, _, longest = tree_distances(skeleton, self.ranges)
        self.reach = longest + config.limb_tolerance  # (J, J)
        self.torso_size = float(np.nanmax(np.where(np.isfinite(self.torso_ranges[..., 1]), self.torso_ranges[..., 1],
                                                   np.nan)))
        self.available = [np.ones(len(c.points), bool) for c in candidates]
        self.worth = [c.support for c in candidates]  # what a candidate adds to a person's score

    def follow(self, previous: np.ndarray) -> None:
        """Make candidates near one previous person's joints (J, 3) worth more (`continuity`):
        people move little between frames. `unfollow` returns to the support alone."""
        self.worth = [c.support + self.continuity(joint, previous) for joint, c in enumerate(self.candidates)]

    def continuity(self, joint: int, previous: np.ndarray | None) -> np.ndarray:
        """(M_j,) what each candidate of `joint` gains from lying where a previous person's joint
        (J, 3) was: up to `continuity_bonus`, a Gaussian of `continuity_sigma` in the distance."""
        points = self.candidates[joint].points
        if previous is None or not len(points):
            return np.zeros(len(points))
        distance = np.linalg.norm(points - previous[joint], axis=-1)
        near = np.exp(-0.5 * (distance / self.config.continuity_sigma) ** 2)
        return self.config.continuity_bonus * np.nan_to_num(near, nan=0.0)

    def unfollow(self) -> None:
        """Candidates worth their support alone again."""
        self.worth = [c.support for c in self.candidates]

    def _options(self, joint: int, centre: np.ndarray, reach: float) -> np.ndarray:
        """The available candidates of `joint` within `reach` of `centre`, by index."""
        points = self.candidates[joint].points
        if not len(points):
            return np.zeros(0, np.int64)
        return np.flatnonzero(self.available[joint] & (np.linalg.norm(points - centre, axis=-1) <= reach))

    def torso_of(self, anchor_joint: int, anchor: int) -> tuple[np.ndarray, float]:
        """(T,) the best torso through candidate `anchor` of torso joint `anchor_joint` (-1: none) and its score."""
        point = self.candidates[anchor_joint].points[anchor]
        a = self.torso.index(anchor_joint)
        states = []
        for t, joint in enumerate(self.torso):
            if t == a:
                states.append(np.array([anchor]))
            else:
                states.append(np.concatenate([[-1], self._options(joint, point, self.torso_ranges[a, t, 1]
                                                                  + self.config.limb_tolerance)]))
        combos = np.stack(np.meshgrid(*states, indexing="ij"), -1).reshape(-1, len(self.torso))  # (K, T)
        present = combos >= 0
        points = np.stack([np.where(present[:, t, None], self.candidates[j].points[np.maximum(combos[:, t], 0)]
                                    if len(self.candidates[j].points) else np.nan, np.nan)
                           for t, j in enumerate(self.torso)], axis=1)  # (K, T, 3)
        score = np.stack([np.where(present[:, t], self.worth[j][np.maximum(combos[:, t], 0)]
                                   if len(self.candidates[j].points) else 0.0, 0.0)
                          for t, j in enumerate(self.torso)], axis=1).sum(1)
        for t in range(len(self.torso)):
            for u in range(t + 1, len(self.torso)):
                low, high = self.torso_ranges[t, u]
                if not np.isfinite(high):
                    continue
                length = np.linalg.norm(points[:, t] - points[:, u], axis=-1)
                value = _limb_value(length, low, high, (low + high) / 2, self.config)
                score = score + np.where(present[:, t] & present[:, u], value, 0.0)
        # A torso is nearly a rectangle: its sides alike and its diagonals alike. One of two people's
        # shoulders swapped for the other's keeps every distance plausible, but not these.
        names = [self.skeleton.joint_names[j] for j in self.torso]
        for (a, b), (c, d) in ((("left_shoulder", "left_hip"), ("right_shoulder", "right_hip")),
                               (("left_shoulder", "right_hip"), ("right_shoulder", "left_hip"))):
            if all(n in names for n in (a, b, c, d)):
                ia, ib, ic, id_ = (names.index(n) for n in (a, b, c, d))
                first = np.linalg.norm(points[:, ia] - points[:, ib], axis=-1)
                second = np.linalg.norm(points[:, ic] - points[:, id_], axis=-1)
                both = present[:, [ia, ib, ic, id_]].all(1)
                score = score - np.where(both, self.config.limb_cost * (first - second) ** 2, 0.0)
        best = int(np.argmax(score))
        return combos[best], float(score[best])

    def _subtree(self, joint: int, options: dict[int, np.ndarray]) -> tuple[np.ndarray, dict]:
        """best (S_j + 1,) score of joint's subtree (below it, not counting itself) per state of
        joint (0: none, 1 + k: options[joint][k]) and the children's argmax per state."""
        total = np.zeros(len(options[joint]) + 1)
        choice = {}
        points = self.candidates[joint].points[options[joint]]
        for child in self.children[joint]:
            below, child_choice = self._subtree(child, options)
            child_value = np.concatenate([[0.0], self.worth[child][options[child]]]) + below
            pair = np.zeros((len(total), len(child_value)))
            length = np.linalg.norm(points[:, None] - self.candidates[child].points[options[child]][None], axis=-1)
            pair[1:, 1:] = _limb_value(length, *self.ranges[child], self.typical[child], self.config)
            value = pair + child_value[None]
            choice[child] = (value.argmax(1), child_choice)
            total = total + value.max(1)
        return total, choice

    @staticmethod
    def _backtrack(joint: int, state: int, choice: dict, options: dict[int, np.ndarray], chosen: np.ndarray) -> None:
        for child, (argmax, child_choice) in choice.items():
            child_state = int(argmax[state])
            chosen[child] = options[child][child_state - 1] if child_state > 0 else -1
            Assembler._backtrack(child, child_state, child_choice, options, chosen)

    def person(self, anchor_joint: int, anchor: int) -> tuple[np.ndarray, float]:
        """(J,) the best person through the anchor candidate (-1: none) and its score."""
        torso, score = self.torso_of(anchor_joint, anchor)
        chosen = np.full(self.skeleton.num_joints, -1, np.int64)
        torso_points = []
        for t, joint in enumerate(self.torso):
            chosen[joint] = torso[t]
            if torso[t] >= 0:
                torso_points.append(self.candidates[joint].points[torso[t]])
        centre = np.mean(torso_points, axis=0)
        for t, top in enumerate(self.torso):
            hanging = [c for c in self.children[top] if c not in self.torso]
            if not hanging:
                continue
            origin = self.candidates[top].points[torso[t]] if torso[t] >= 0 else centre
            slack = 0.0 if torso[t] >= 0 else self.torso_size
            options = {}
            stack = list(hanging)
            while stack:
                joint = stack.pop()
                options[joint] = self._options(joint, origin, self.reach[top, joint] + slack)
                stack.extend(self.children[joint])
            for child in hanging:
                below, child_choice = self._subtree(child, options)
                child_value = np.concatenate([[0.0], self.worth[child][options[child]]]) + below
                length = np.linalg.norm(self.candidates[child].points[options[child]] - origin, axis=-1)
                low, high = self.ranges[child]
                pair = np.concatenate([[0.0], _limb_value(length, 0.0 if slack else low, high + slack,
                                                          self.typical[child] if not slack else length.mean()
                                                          if len(length) else 0.0, self.config)])
                value = pair + child_value
                state = int(np.argmax(value))
                score += float(value[state])
                chosen[child] = options[child][state - 1] if state > 0 else -1
                self._backtrack(child, state, child_choice, options, chosen)
        return chosen, score

    def take(self, chosen: np.ndarray) -> None:
        """A person's peaks are nobody else's: every candidate sharing one of them goes."""
        for joint in np.flatnonzero(chosen >= 0):
            joint_candidates = self.candidates[joint]
            taken = joint_candidates.cells[:, chosen[joint]]
            shares = ((joint_candidates.cells == taken[:, None]) & (taken[:, None] >= 0)).any(0)
            self.available[joint] &= ~shares

    def _best_person(self, anchors: list[tuple[int, int]]) -> np.ndarray | None:
        """The best person through any of the (torso joint, candidate) anchors with at least
        `min_joints` joints, or None."""
        best_score, best_chosen = -np.inf, None
        for joint, k in anchors:
            chosen, score = self.person(joint, k)
            if score > best_score and (chosen >= 0).sum() >= self.config.min_joints:
                best_score, best_chosen = score, chosen
        return best_chosen

    def people(self, previous: np.ndarray | None = None) -> list[np.ndarray]:
        """Per person (J,) its candidate of each joint (-1: none). The previous frame's people
        (K, J, 3), when given, come first, each the best person through a torso candidate near its
        own torso, its candidates near its previous joints worth more (`follow`). Then, strongest
        first, the best person through any torso candidate left is taken, and the rest propose
        again, until the best has fewer than `min_joints` joints (a crossing of rays, not a body) or
        there are `max_people`."""
        people: list[np.ndarray] = []
        followed: list[np.ndarray | None] = []
        for pose in (previous if previous is not None else []):
            if len(people) == self.config.max_people:
                break
            anchors = [(joint, int(k)) for joint in self.torso if np.isfinite(pose[joint]).all()
                       for k in np.flatnonzero(self.available[joint])
                       if np.linalg.norm(self.candidates[joint].points[k] - pose[joint]) <= self.config.body_width / 2]
            self.follow(pose)
            chosen = self._best_person(anchors)
            self.unfollow()
            if chosen is not None:
                people.append(chosen)
                followed.append(pose)
                self.take(chosen)
        while len(people) < self.config.max_people:
            chosen = self._best_person([(joint, int(k)) for joint in self.torso
                                        for k in np.flatnonzero(self.available[joint])])
            if chosen is None:
                break
            people.append(chosen)
            followed.append(None)
            self.take(chosen)
        return self.share_limbs(people, followed)

    def share_limbs(self, people: list[np.ndarray], followed: list[np.ndarray | None]) -> list[np.ndarray]:
        """The limbs given again to the people found, all at once: joint type by joint type from
        the torso outwards, an optimal assignment of its candidates to the people whose parent joint
        is known, each pair worth the candidate's support, its limb's term and its `continuity` with
        the previous pose the person followed (`followed`, None for a new one). A person taken early
        (the best-supported one) has no first claim on a neighbour's better-seen elbow."""
        if len(people) < 2:
            return people
        chosen = np.stack(people)  # (P, J)
        order = list(self.torso)
        for joint in order:
            order.extend(c for c in self.children[joint] if c not in order)
        used = {joint: np.zeros((self.candidates[joint].cells.shape[0], 0), np.int64) for joint in order}
        for joint in order:
            if joint in self.torso:
                continue
            parent = self.skeleton.parents[joint]
            candidates = self.candidates[joint]
            known = np.flatnonzero(chosen[:, parent] >= 0)
            if not len(known) or not len(candidates.points):
                continue
            origin = self.candidates[parent].points[chosen[known, parent]]  # (K, 3)
            length = np.linalg.norm(origin[:, None] - candidates.points[None], axis=-1)  # (K, M)
            gain = np.stack([self.continuity(joint, followed[person]) for person in known])  # (K, M)
            value = candidates.support[None] + gain + _limb_value(length, *self.ranges[joint], self.typical[joint],
                                                                  self.config)
            # Candidates other people's other joints do not hold; a person may also have none (0).
            worth = np.where(np.isfinite(value), value, -1e6)
            rows, columns = linear_sum_assignment(-np.concatenate([worth, np.zeros((len(known), len(known)))], axis=1))
            chosen[known, joint] = -1
            taken = np.zeros(candidates.cells.shape, bool)
            for row, column in zip(rows, columns):
                if column < len(candidates.points) and worth[row, column] > 0:
                    cells = candidates.cells[:, column]
                    if ((cells[:, None] == candidates.cells) & taken & (cells[:, None] >= 0)).any():
                        continue  # a peak one person already holds
                    chosen[known[row], joint] = column
                    taken[:, column] = True
        return list(chosen)


def _tree_order(skeleton: Skeleton) -> list[int]:
    """Joint indices breadth first from the root: the torso, then outwards."""
    order = [skeleton.index(skeleton.root)]
    for joint in order:
        order.extend(child for child, parent in enumerate(skeleton.parents) if parent == joint)
    return order


def _assignment_cost(distance: np.ndarray, known: np.ndarray, hops: np.ndarray, longest: np.ndarray) -> np.ndarray:
    """(K, M) cost of giving each person each candidate of one joint: first the limbs from the
    candidate's joint to the person's nearest known joint in the tree (a nearer relative says more),
    then the mean over the person's known joints, weighted by 1 / limbs, of the distance in units of
    the longest plausible one (the nearest body wins, its own relatives counting most).

    distance (K, M, J) candidate to each person's joints, known (K, J), hops (J,) and longest (J,) from
    the candidate's joint to each joint (`tree_distances`, widened by the tolerance).
    """
    nearest = np.where(known, hops, len(hops)).min(-1)  # (K,)
    weight = np.where(known, 1.0 / np.maximum(hops, 1), 0.0)[:, None]  # (K, 1, J)
    ratio = np.where(weight > 0, distance / longest, 0.0)
    return nearest[:, None] + (weight * ratio).sum(-1) / weight.sum(-1)


def tree_assembly(candidates: list[JointCandidates], skeleton: Skeleton, config: BottomUpConfig) -> list[np.ndarray]:
    """The people among the 3D joint candidates by the skeleton tree from its root (the default
    `assembly = "tree"`): each joint type in turn, from the root outwards, is given to the people
    so far by an optimal assignment (`_assignment_cost`), gated by the limb ranges (a limb within
    its range, any two joints within the summed longest limbs between them); a candidate nobody
    can take starts a person, so one missing root joint does not lose a person.

    -> per person (J,) its candidate of each joint (-1 where none), in the order they were started:
    people with at least `config.min_joints` joints only, at most `config.max_people` (the most joints).
    """
    points = [c.points for c in candidates]
    hops, shortest, longest = tree_distances(skeleton, limb_length_ranges(skeleton, config))
    num_joints = skeleton.num_joints
    assigned = np.zeros((0, num_joints), dtype=np.int64)
    positions = np.zeros((0, num_joints, 3))
    for joint in _tree_order(skeleton):
        candidates = np.asarray(points[joint], dtype=np.float64).reshape(-1, 3)
        taken = np.zeros(len(candidates), dtype=bool)
        if len(assigned) and len(candidates):
            known = assigned >= 0  # (K, J)
            distance = np.linalg.norm(positions[:, None] - candidates[None, :, None], axis=-1)  # (K, M, J)
            low, high = shortest[joint] - config.limb_tolerance, longest[joint] + config.limb_tolerance
            plausible = ((distance >= low) & (distance <= high)) | ~known[:, None]
            feasible = plausible.all(-1)
            cost = _assignment_cost(distance, known, hops[joint], high)
            # Infeasible pairs cost more than any whole feasible assignment: as many joints as can be placed are.
            rows, cols = linear_sum_assignment(np.where(feasible, cost, (num_joints + 2.0) * cost.size))
            accepted = feasible[rows, cols]
            assigned[rows[accepted], joint] = cols[accepted]
            positions[rows[accepted], joint] = candidates[cols[accepted]]
            taken[cols[accepted]] = True
        new = np.flatnonzero(~taken)
        started = np.full((len(new), num_joints), -1, dtype=np.int64)
        started[:, joint] = new
        placed = np.full((len(new), num_joints, 3), np.nan)
        placed[:, joint] = candidates[new]
        assigned, positions = np.concatenate([assigned, started]), np.concatenate([positions, placed])
    counts = (assigned >= 0).sum(-1)
    kept = np.flatnonzero(counts >= config.min_joints)
    return list(assigned[np.sort(kept[np.argsort(-counts[kept], kind="stable")[:config.max_people]])])
