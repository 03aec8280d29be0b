"""Which chunks of a stage are finished in a round: one done marker per chunk (`done/<stage>`,
each in its own zarr chunk, written after the chunk's outputs), and the stage record (config
digest, code version, input hash) the markers hold for: a stage whose record changed starts
afresh (`reset_stage`)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import zarr

from harvest_tasks.store.reads import DECODE_ERRORS, unreadable_blocks

__all__ = ["done_markers", "done_flags", "pending_chunks", "mark_done", "stage_record", "reset_stage",
           "finished_chunks_exist"]


def done_markers(group: zarr.Group, stage: str, num_chunks: int) -> zarr.Array:
    """One bool per chunk, each in its own zarr chunk, so concurrent writers never share one."""
    name = f"done/{stage}"
    if name in group:
        return group[name]
    return group.create_array(name, shape=(num_chunks,), chunks=(1,), dtype=bool, fill_value=False)


def done_flags(group: zarr.Group, stage: str, num_chunks: int | None = None) -> np.ndarray:
    """(num_chunks,) bool: which chunks of `stage` are done. A marker that cannot be read back
    counts as not done, so its chunk is computed again. All False when the stage has no markers
    (`num_chunks` of them; 0 when not given)."""
    name = f"done/{stage}"
    if name not in group:
        return np.zeros(num_chunks or 0, dtype=bool)
    markers = group[name]
    try:
        return np.asarray(markers[:], dtype=bool)
    except DECODE_ERRORS:
        bad = set(unreadable_blocks(markers, range(markers.shape[0])))
        return np.array([i not in bad and bool(markers[i]) for i in range(markers.shape[0])], dtype=bool)


def pending_chunks(group: zarr.Group, stage: str, num_chunks: int, among: Iterable[int] | None = None) -> list[int]:
    """The chunks of `stage` not done, in order: of all its chunks, or of those of `among` only.
    A task of a few chunks reads its own markers: one that read every marker of the stage made a
    stage of a task per chunk read chunks times chunks markers."""
    markers = done_markers(group, stage, num_chunks)
    if among is None:
        return [int(i) for i in np.flatnonzero(~done_flags(group, stage))]
    wanted = sorted({int(c) for c in among if 0 <= int(c) < markers.shape[0]})
    if not wanted:
        return []
    try:
        flags = np.asarray(markers.get_coordinate_selection(np.array(wanted)), dtype=bool)
    except DECODE_ERRORS:  # as done_flags: a marker that cannot be read back is not done
        bad = set(unreadable_blocks(markers, wanted))
        flags = np.array([c not in bad and bool(markers[c]) for c in wanted], dtype=bool)
    return [c for c, done in zip(wanted, flags) if not done]


def mark_done(group: zarr.Group, stage: str, num_chunks: int, chunk: int, done: bool = True) -> None:
    done_markers(group, stage, num_chunks)[chunk] = done


def stage_record(group: zarr.Group, stage: str) -> dict[str, Any] | None:
    return group.attrs.get("stages", {}).get(stage)


def reset_stage(group: zarr.Group, stage: str, record: dict[str, Any], num_chunks: int) -> bool:
    """Start `stage` afresh if its record (config digest, code version, input hash) changed.

    Returns True when finished chunks had to be dropped. The done markers are cleared before the
    new record is written, so a crash in between leaves a stage that redoes its chunks, never one
    that trusts outputs of the old config.
    """
    stages = dict(group.attrs.get("stages", {}))
    if stages.get(stage) == record:
        done_markers(group, stage, num_chunks)
        return False
    name = f"done/{stage}"
    changed = name in group
    if changed and group[name].shape == (num_chunks,):
        group[name][:] = False
    elif changed:
        del group[name]  # another chunk plan (chunk_frames, frames): its markers mean nothing now
    done_markers(group, stage, num_chunks)
    stages[stage] = record
    group.attrs["stages"] = stages
    return changed


def finished_chunks_exist(session: zarr.Group) -> bool:
    """Whether any stage of any round of a session group has a chunk marked done."""
    for name, member in session.groups():
        if not name.startswith("round-") or "done" not in member:
            continue
        for stage, _ in member["done"].arrays():
            if done_flags(member, stage).any():
                return True
    return False
