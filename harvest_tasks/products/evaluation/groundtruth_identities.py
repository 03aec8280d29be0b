"""Who is who against a ground truth with person ids: the ids a groundtruth.npz gives its people
(`groundtruth_person_ids`) and the identity figures of tracks (`tracks_identity_score`) or of a
round's people (`round_identity_score`) against them, motmetrics' through
identity_metrics.identity_score: IDF1, ID switches, fragmentations, MOTA and identities per true
person.

A true person is there in a frame where any of its joints is known; one of ours where its
`present` says so, posed by its PS means.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from harvest_tasks.products.evaluation.identity_metrics import MAX_DISTANCE, IdentityScore, identity_score
from harvest_tasks.products.rounds import RoundData
from storage_schemas.errors import HarvestError


def checked_person_ids(ids: np.ndarray, num_people: int, source: str) -> np.ndarray:
    """(T,) int64 `ids` when they are one distinct integer per person of the ground truth's
    `num_people`; else a one-line HarvestError naming `source`."""
    ids = np.asarray(ids)
    if ids.ndim != 1 or len(ids) != num_people:
        raise HarvestError(f"{source}: person_ids has shape {ids.shape}, expected ({num_people},): one id per person of joints3d")
    if not np.issubdtype(ids.dtype, np.integer):  # bools and floats are not ids
        raise HarvestError(f"{source}: person_ids are {ids.dtype}, expected integers")
    if len(np.unique(ids)) != len(ids):
        raise HarvestError(f"{source}: person_ids {ids.tolist()} repeat an id; each person needs its own")
    return ids.astype(np.int64)


def groundtruth_person_ids(path: str | os.PathLike) -> np.ndarray | None:
    """(T,) int64 the ids of a groundtruth.npz's people: its `person_ids` (one per person of
    joints3d (F, T, J, 3), or (1,) for the one-subject joints3d (F, J, 3)), else 0..T-1 along the
    person axis of (F, T, J, 3); None for the one-subject form without person_ids (no ids to
    score). Ids that are not one distinct integer per person are a one-line HarvestError."""
    with np.load(path) as data:
        shape = data["joints3d"].shape
        ids = np.asarray(data["person_ids"]) if "person_ids" in data else None
    several = len(shape) == 4
    if ids is None:
        return np.arange(shape[1], dtype=np.int64) if several else None
    return checked_person_ids(ids, shape[1] if several else 1, str(path))


def track_frames(poses: np.ndarray, present: np.ndarray, ids: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per frame, the ids (P_f,) and poses (P_f, J, 3) of the tracks present in it: poses
    (F, P, J, 3), present (F, P) bool, ids (P,) each track's id."""
    ids = np.asarray(ids, dtype=np.int64)
    return [ids[here] for here in present], [frame[here] for frame, here in zip(poses, present)]


def tracks_identity_score(truth: np.ndarray, truth_ids: np.ndarray, poses: np.ndarray, present: np.ndarray,
                          ids: np.ndarray | None = None, max_distance: float = MAX_DISTANCE) -> IdentityScore:
    """Our tracks against the true people: truth (F, T, J, 3) NaN where unknown (a person with no
    joint known is absent), truth_ids (T,); poses (F, P, J, 3), present (F, P) bool, ids (P,)
    (default 0..P-1), the joints in the truth's order."""
    truth = np.asarray(truth, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    ids = np.arange(poses.shape[1]) if ids is None else np.asarray(ids)
    truth_there = np.isfinite(truth).all(-1).any(-1)  # (F, T)
    true_ids, true_poses = track_frames(truth, truth_there, np.asarray(truth_ids))
    our_ids, our_poses = track_frames(poses, present, ids)
    return identity_score(true_ids, true_poses, our_ids, our_poses, max_distance)


def round_identity_score(persons: Sequence[RoundData], truth: np.ndarray, truth_ids: np.ndarray) -> IdentityScore:
    """A round's identities (each person's track id, its PS means where present) against the
    round-aligned truth (F, T, J, 3) of the people `truth_ids` (T,), in the round's joint order."""
    poses = np.stack([person.mean for person in persons], axis=1)  # (F, P, J, 3)
    present = np.stack([person.present for person in persons], axis=1)  # (F, P)
    return tracks_identity_score(truth, truth_ids, poses, present, [person.person_id for person in persons])
