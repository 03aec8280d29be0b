"""The arrays of a round in the store: their shapes, dtypes and fill values (docs/formats.md, Store
layout). The first stage's arrays depend on the kind of evidence and are its adapter's to give
(harvest_tasks/evidence); the person stages' arrays, given here, have a person axis (axis 1) whose
length is known once the `persons` stage has found the people."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# The columns of the round's `persons` table: the person's id and its first and last session frame
# and the number of frames it is present in.
PERSON_COLUMNS = ("id", "first_frame", "last_frame", "frames_present")
# The stages whose arrays have a person axis.
PERSON_STAGES = ("persons", "cubes", "limbs", "ps", "selection")


@dataclass(frozen=True)
class ArraySpec:
    """One output array of a stage, chunked along frames (axis 0) by the round's chunk plan
    unless `chunk_length` is given."""

    shape: tuple[int, ...]
    dtype: Any
    fill_value: Any = 0
    chunk_length: int | None = None


def person_stage_arrays(stage: str, frames: int, people: int, cameras: int, joints: int,
                        window: int) -> dict[str, ArraySpec]:
    """The arrays person stage `stage` writes, by name: `frames` store frames, `people` people,
    `cameras` views, `joints` skeleton joints, PS marginal windows of `window` cells a side."""
    return {
        "persons": {"persons": ArraySpec((people, len(PERSON_COLUMNS)), np.int64, -1, chunk_length=people),
                    "present": ArraySpec((frames, people), bool),
                    "members": ArraySpec((frames, people, cameras), np.int16, -1),
                    "person_joints": ArraySpec((frames, people, joints, 3), np.float32, np.nan),
                    "person_views": ArraySpec((frames, people, joints), np.int8)},
        "cubes": {"peaks": ArraySpec((frames, people, cameras, joints, 3), np.float32, np.nan),
                  "triangulated": ArraySpec((frames, people, joints, 3), np.float32, np.nan),
                  "triangulated_inliers": ArraySpec((frames, people, joints), np.int8),
                  "cubes": ArraySpec((frames, people, 4), np.float64, np.nan)},
        "limbs": {"limb_lengths": ArraySpec((people, joints), np.float64, np.nan, chunk_length=people)},
        "ps": {"marginals": ArraySpec((frames, people, joints, window, window, window), np.float16),
               "marginal_origin": ArraySpec((frames, people, joints, 3), np.int16),
               "marginal_mass": ArraySpec((frames, people, joints), np.float32),
               "mean": ArraySpec((frames, people, joints, 3), np.float32, np.nan),
               "cov": ArraySpec((frames, people, joints, 3, 3), np.float32, np.nan)},
        "selection": {"selected": ArraySpec((frames, people, joints), bool),
                      "selection_weight": ArraySpec((frames, people, joints), np.float32)},
    }[stage]
