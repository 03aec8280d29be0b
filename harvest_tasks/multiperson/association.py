"""Cross-view association: the 2D people of every view (grouped per view, not across views) become
3D people, one frame at a time, from the calibrated geometry alone (no learned network, no number
of people given).

Each view's 2D people are first undistorted once per frame (`observations.py`).

1. Proposals: every pair of 2D people seen by two different views is triangulated joint by joint,
   and kept where it fits both its own 2D people (step 2's distance under `support_distance`);
   a least-squares screen of all the pairs at once spares the DLT of the pairs that cannot fit
   (`pair_proposals.py`).
2. Support: each proposal is projected into every view; a 2D person supports it when the median
   distance over their common joints is under `support_distance`. Distances are measured in world
   units at the joint's depth, so one threshold fits near and far people and any image size
   (`reprojection_fit.py`).
3. Greedy selection: the proposal supported by the most views (then with the smallest error) becomes
   a person, with its own pair and the best supporter of each other view (at most one 2D person per
   view); those 2D people leave every other proposal; repeat while a proposal fits its own pair
   (`greedy_selection.py`).
4. Each person is triangulated again from all its views by RANSAC, joint by joint (all the people
   at once), and grows by the supporters its better 3D skeleton finds; a joint no two views agree
   on is completed from its most confident view at the depth of a neighbour; joints that make a
   limb longer than a body's are dropped (`person_skeletons.py`), and a person with too few
   joints, larger than a body, or the double of a person already found is dropped (here, in
   `associate_frame`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.identity.poses import pose_distances
from harvest_tasks.multiperson.greedy_selection import greedy_clusters
from harvest_tasks.multiperson.observations import view_observations
from harvest_tasks.multiperson.pair_proposals import own_fits, pair_proposals, screened_pairs
from harvest_tasks.multiperson.person_skeletons import complete_from_one_view, plausible_joints, triangulate_members
from harvest_tasks.multiperson.reprojection_fit import fit_errors
from storage_schemas.configs import AssociationConfig


@dataclass(frozen=True)
class Person3D:
    """One person found in one frame."""

    joints: np.ndarray  # (J, 3) world coordinates, NaN where unknown
    view_counts: np.ndarray  # (J,) int: the views whose 2D joint the 3D joint was triangulated from
    members: dict[int, int]  # view index -> index of that view's 2D person


def _is_body(joints: np.ndarray, config: AssociationConfig) -> bool:
    """Enough joints (J, 3) known, and no two further apart than a body is large."""
    known = joints[np.isfinite(joints).all(-1)]
    if len(known) < config.min_joints:
        return False
    extent = np.linalg.norm(known[:, None] - known[None], axis=-1).max()
    return bool(extent <= config.max_extent)


def associate_frame(people2d: Sequence[np.ndarray], rig: CameraGroup, edges: Sequence[tuple[int, int]],
                    config: AssociationConfig = AssociationConfig()) -> list[Person3D]:
    """The 3D people of one frame.

    people2d: per camera of `rig` (in its order), the view's 2D people as a (P_v, J, 3) array (or a
    list of (J, 3) arrays) of pixel x, y and confidence, NaN or a low confidence where a joint is
    missing; edges: the skeleton's (parent, child) limbs as index pairs. -> the people found, most
    supported first.
    """
    observations = view_observations(people2d, rig, config.min_confidence)
    # Only the pairs that fit their own two views can become people: screened in bulk, then
    # triangulated by DLT and kept where they do; their support is then measured in every view.
    pairs = screened_pairs(observations, config.support_distance, config.min_common_joints)
    pairs, proposals = pair_proposals(observations, pairs)
    alive = own_fits(pairs, proposals, observations, config.min_common_joints) < config.support_distance
    pairs, proposals = pairs[alive], proposals[alive]
    errors = fit_errors(proposals, observations, config.min_common_joints)
    clusters = greedy_clusters(pairs, errors, config.support_distance)
    # A person grows only by 2D people no cluster took, so growing never steals a later cluster's view.
    used = np.zeros_like(observations.present)
    for members in clusters:
        for view, person in members.items():
            used[view, person] = True
    people: list[Person3D] = []
    every_joints, every_view_counts = triangulate_members(observations, clusters, config.inlier_distance)
    every_support = fit_errors(every_joints, observations, config.min_common_joints)  # (M, C, K)
    for members, joints, view_counts, support in zip(clusters, every_joints, every_view_counts, every_support):
        grown = _grow(support, members, used, config.support_distance)
        if grown != members:
            members = grown
            for view, person in members.items():
                used[view, person] = True
            (joints,), (view_counts,) = triangulate_members(observations, [members], config.inlier_distance)
        if config.complete_from_one_view:
            joints, view_counts = complete_from_one_view(observations, members, joints, view_counts, edges)
        joints = plausible_joints(joints, view_counts, edges, config.max_limb_length)
        view_counts = np.where(np.isfinite(joints).all(-1), view_counts, 0)
        if not _is_body(joints, config):
            continue
        found = np.stack([p.joints for p in people]) if people else np.empty((0,) + joints.shape)
        if (pose_distances(joints[None], found) < config.duplicate_distance).any():
            continue
        people.append(Person3D(joints, view_counts, members))
    return people


def _grow(errors: np.ndarray, members: dict[int, int], used: np.ndarray, support_distance: float) -> dict[int, int]:
    """members plus, in each view without one, the best-fitting 2D person not taken by another person
    that fits its triangulated skeleton: errors (C, K) its `fit_errors`, used (C, K) the taken."""
    errors = np.where(used, np.inf, errors)
    grown = dict(members)
    for view in range(len(errors)):
        if view not in grown and errors[view].size and errors[view].min() < support_distance:
            grown[view] = int(errors[view].argmin())
    return dict(sorted(grown.items()))
