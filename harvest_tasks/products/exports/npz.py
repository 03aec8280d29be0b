"""Dataset export of a finished round. Files are written to a temporary name and renamed, so an
interrupted export never leaves a half-written file under the requested name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from harvest_tasks.store.atomic import atomic_file


def export_npz(round_group: zarr.Group, joint_names: list[str], out: str | Path) -> Path:
    """npz with joints3d (F, P, J, 3) float32, NaN where a person is absent, cov (F, P, J, 3, 3),
    selected (F, P, J) bool (the paper's cut), selection_weight (F, P, J) float32 in [0, 1] (the
    annotation weight: a joint is an annotation where it is > 0), person_ids (P,), joint_names (J,),
    frames (F,); one subject is P = 1."""
    out = Path(out)
    start, stop = round_group.attrs["frame_start"], round_group.attrs["frame_stop"]
    with atomic_file(out) as temporary, open(temporary, "wb") as f:
        np.savez(
            f,
            joints3d=np.asarray(round_group["mean"][:], dtype=np.float32),
            cov=np.asarray(round_group["cov"][:], dtype=np.float32),
            selected=np.asarray(round_group["selected"][:], dtype=bool),
            selection_weight=np.asarray(round_group["selection_weight"][:], dtype=np.float32),
            person_ids=np.asarray(round_group["persons"][:, 0], dtype=np.int64),
            joint_names=np.array(joint_names),
            frames=np.arange(start, stop),
        )
    return out
