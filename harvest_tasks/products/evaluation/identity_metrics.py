"""Identity figures against ground truth with person ids, from motmetrics (the CLEAR MOT and ID
measures as the MOT benchmarks compute them): IDF1, ID switches, fragmentations, MOTA; and, per
true person, how many of our identities it was given.

A true person and one of ours are matched in a frame where their mean joint distance (over the
joints both know) is under `max_distance`; motmetrics then keeps a match from frame to frame
while it stays under it, as the benchmarks do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import motmetrics
import numpy as np

from harvest_tasks.identity.poses import pose_distances

MAX_DISTANCE = 0.5  # metres: beyond this mean joint distance a prediction is not that person at all


@dataclass(frozen=True)
class IdentityScore:
    idf1: float
    id_switches: int
    fragmentations: int
    mota: float
    identities_per_person: dict[int, int]  # true person -> how many of our identities it was matched to
    unmatched_identities: tuple[int, ...]  # ours matched to no true person in any frame

    def as_dict(self) -> dict:
        return {"idf1": round(self.idf1, 4), "id_switches": self.id_switches,
                "fragmentations": self.fragmentations, "mota": round(self.mota, 4),
                "identities_per_person": {str(k): v for k, v in sorted(self.identities_per_person.items())},
                "unmatched_identities": list(self.unmatched_identities)}


def identity_score(truth_ids: Sequence[np.ndarray], truth_poses: Sequence[np.ndarray], ids: Sequence[np.ndarray],
                   poses: Sequence[np.ndarray], max_distance: float = MAX_DISTANCE) -> IdentityScore:
    """Per frame: the true people's ids (T_f,) and poses (T_f, J, 3), ours (P_f,) and (P_f, J, 3)
    (id -1: none, left out), NaN where a joint is unknown; the joints of ours and the truth's in
    the same order."""
    if not len(truth_ids) == len(truth_poses) == len(ids) == len(poses):
        raise ValueError("truth_ids, truth_poses, ids and poses must have one entry per frame")
    accumulator = motmetrics.MOTAccumulator(auto_id=True)
    ours_seen: set[int] = set()
    for truth_frame, truth_joints, frame_ids, frame_poses in zip(truth_ids, truth_poses, ids, poses):
        truth_frame = np.asarray(truth_frame, dtype=np.int64)
        frame_ids = np.asarray(frame_ids, dtype=np.int64)
        kept = frame_ids >= 0
        ours = np.asarray(frame_poses, dtype=np.float64)[kept] if kept.any() else np.zeros((0, 1, 3))
        truth_joints = np.asarray(truth_joints, dtype=np.float64) if len(truth_frame) else np.zeros((0, 1, 3))
        distance = pose_distances(truth_joints, ours) if len(truth_frame) and len(ours) else \
            np.zeros((len(truth_frame), len(ours)))
        distance = np.where(distance < max_distance, distance, np.nan)
        accumulator.update(truth_frame.tolist(), frame_ids[kept].tolist(), distance)
        ours_seen.update(frame_ids[kept].tolist())
    summary = motmetrics.metrics.create().compute(
        accumulator, metrics=["idf1", "num_switches", "num_fragmentations", "mota"], name="all")
    events = accumulator.mot_events
    matched = events[events["Type"].isin(["MATCH", "SWITCH"])]
    per_person = {int(o): int(matched[matched["OId"] == o]["HId"].nunique()) for o in matched["OId"].unique()}
    for truth_frame in truth_ids:
        for person in np.asarray(truth_frame, dtype=np.int64).tolist():
            per_person.setdefault(person, 0)
    matched_ours = {int(h) for h in matched["HId"].unique()}
    row = summary.loc["all"]
    return IdentityScore(idf1=float(row["idf1"]), id_switches=int(row["num_switches"]),
                         fragmentations=int(row["num_fragmentations"]), mota=float(row["mota"]),
                         identities_per_person=per_person,
                         unmatched_identities=tuple(sorted(ours_seen - matched_ours)))

