"""Dataset exports of a finished round. Every export refuses an unfinished round with one line
before writing anything, and writes its file or folder beside the target, then renames it in.

    npz            export_npz(round_group, joint_names, out)          means, covariances, selection
    coco           export_coco(store_uri, session, out_dir)            one COCO-keypoints JSON per camera, every person
    trc            export_trc_persons(store_uri, session_id, out, fps=...)   OpenSim / Pose2Sim markers, Y up,
                                                                       a file per person (export_trc: one subject)
    training-set   export_training_set(store_uri, session, out)        crops + heatmap targets (zarr)
    bvh            export_bvh_persons(store_uri, session_id, out_dir, fps=...)   animation skeleton and joint
                                                                       rotations, a file per person

The layouts are in docs/formats.md, Exports.

`export_round(fmt, store_uri, session_or_id, out, round_index)` dispatches by name (the CLI's
`harvest export --format`).
"""

from __future__ import annotations

import os
from pathlib import Path

from harvest_tasks.products.exports._common import ExportError
from harvest_tasks.products.exports.bvh import export_bvh_persons
from harvest_tasks.products.exports.coco import coco_dataset, export_coco
from harvest_tasks.products.exports.npz import export_npz
from harvest_tasks.products.exports.training_set import export_training_set, open_training_set
from harvest_tasks.products.exports.trc import export_trc, export_trc_persons, read_trc, trc_to_world, world_to_trc

__all__ = [
    "EXPORT_FORMATS", "ExportError", "coco_dataset", "export_bvh_persons", "export_coco", "export_npz", "export_round",
    "export_training_set", "export_trc", "export_trc_persons", "open_training_set", "read_trc", "trc_to_world",
    "world_to_trc",
]

EXPORT_FORMATS = ("npz", "coco", "trc", "training-set", "bvh")


def export_round(fmt: str, store_uri: str | os.PathLike, session, out: str | os.PathLike, round_index: int = 0,
                 **options) -> Path | list[Path]:
    """Export a finished round as `fmt`. `session`: a loaded Session (needed by coco and
    training-set, for the rig and the videos) or a session id (npz, trc with fps=...). Returns the
    path written (the folder for coco), or for trc of several people and for bvh the list of their files."""
    from harvest_tasks.session.loading import Session
    from harvest_tasks.store.layout import open_session
    from harvest_tasks.products.rounds import finished_round_group

    session_id = session.session_id if isinstance(session, Session) else str(session)
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; choose from {', '.join(EXPORT_FORMATS)}")
    if fmt == "npz":
        group = finished_round_group(str(store_uri), session_id, round_index)
        joint_names = list(open_session(str(store_uri), session_id, mode="r").attrs["joint_names"])
        return export_npz(group, joint_names, out)
    if fmt == "trc":
        paths = export_trc_persons(store_uri, session_id, out, round_index,
                                   session=session if isinstance(session, Session) else None, **options)
        return paths[0] if len(paths) == 1 else paths
    if fmt == "bvh":
        return export_bvh_persons(store_uri, session_id, out, round_index,
                                  session=session if isinstance(session, Session) else None, **options)
    if not isinstance(session, Session):
        raise ExportError(f"{fmt} export needs the session directory (its calibration{' and videos' if fmt == 'training-set' else ''}), "
                          f"not just the session id {session_id!r}")
    if fmt == "coco":
        export_coco(store_uri, session, out, round_index, **options)
        return Path(str(out))
    return export_training_set(store_uri, session, out, round_index, **options)
