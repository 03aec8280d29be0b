"""A training-set store of a finished round, for fine-tuning the 2D model on its own harvest
(docs/method.md, Personalisation): the model's input crop of every person in every frame and view,
the person's harvested joints projected into its heatmap, a mask of the joints to train on and
each one's weight.

    export_training_set(store_uri, session, "walk-train.zarr")
    ts = open_training_set("walk-train.zarr"); ts["crops"][f, c, p]  # (S, S, 3) uint8 RGB

Layout (zarr v3 group, local folder; written beside its target and swapped in whole, and an
existing target only replaced when it is empty or a training set holding nothing but its own
arrays)::

    crops        (frame, camera, person, S, S, 3)  uint8    RGB model input crop (S = input_size, 256)
    targets      (frame, camera, person, joint, 2) float32  u, v heatmap pixels (H = heatmap_size, 64)
                                                            of the person's harvested mean projected
                                                            into its crop's heatmap
    mask         (frame, camera, person, joint)    bool     train on this joint: selection weight > 0, in
                                                            front of the camera, inside the heatmap
    weight       (frame, camera, person, joint)    float32  the joint's selection weight in (0, 1] where
                                                            mask, 0 elsewhere: its loss term's factor
    rois         (frame, camera, person, 2, 3)     float64  image pixel -> heatmap pixel affine of the
                                                            person's crop (the store's)
    crop_affine  (frame, camera, person, 2, 3)     float64  image pixel -> crop pixel affine
    frames       (frame,)                          int64    session frame indices
    person_ids   (person,)                         int64    the round's track ids (its persons table)
    attrs: harvest_training_set (format version), session_id, round, source_store, joint_names,
           camera_names, skeleton, input_size, heatmap_size, heatmap_offset, heatmap_model

Each person's crop is its own (`person_rois`: a one-subject round's tracked crop, a multi-person
video round's crop of the person's 2D detection); a one-subject round has one person. Where a
person is absent or not in a view, its rois, crop_affine and targets there are NaN, its mask False
its weight 0 and its crop 0 (never read). Crop and heatmap: heatmap cell u covers normalised crop coordinate
(u + offset) / H (harvest_tasks.heatmaps.registry), so crop pixel p = (S / H) (u + offset) - 0.5
(pixel centres at integers in both) and `crop_affine` = (S / H) * rois with that shift.
`heatmap_offset` is the round's model's (BlazePose 0, cell centres 0.5), 0.5 when the round's
heatmaps were brought by the user. Targets are also NaN where the mean is missing or behind the
camera. Needs a session recorded as videos or image folders: a keypoint session (no video, no
crops) is refused.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import zarr

from harvest_tasks.geometry.crops import crop_affine
from harvest_tasks.heatmaps.models.blazepose import BLAZEPOSE_VARIANTS
from harvest_tasks.products.exports._common import (
    ExportError,
    atomic_dir,
    check_replaceable,
    check_session,
    has_video,
    local_target,
    plain_dir,
    plain_file,
)
from harvest_tasks.products.personalize.crops import read_context_crops
from harvest_tasks.products.personalize.targets import every_person_rois, person_rows, project_to_heatmaps
from harvest_tasks.session.loading import Session
from harvest_tasks.store.reads import read_array
from harvest_tasks.products.rounds import read_finished_round

FORMAT_VERSION = 3
# format 1: all but person_ids and weight; format 2: all but weight
ARRAYS = ("crops", "targets", "mask", "weight", "rois", "crop_affine", "frames", "person_ids")
DEFAULT_OFFSET = 0.5


def model_heatmap_offset(model_id: str | None) -> float:
    """The heatmap_offset of a model spec without loading its weights (DEFAULT_OFFSET when the
    round's heatmaps came from the user's heatmaps.zarr)."""
    if not model_id:
        return DEFAULT_OFFSET
    head = model_id.strip().partition("@")[0]
    if head in BLAZEPOSE_VARIANTS:  # lite, full, heavy: offset 0, as the registry loads them
        return 0.0
    if head == "hourglass":
        return 0.5
    if head.startswith("torch:"):
        import importlib

        module_name, _, class_name = head[len("torch:"):].partition(":")
        cls = getattr(importlib.import_module(module_name), class_name)
        return float(getattr(cls, "heatmap_offset", 0.5))
    raise ExportError(f"heatmap model {model_id!r}: unknown heatmap offset, pass heatmap_offset explicitly")


def _chunk_keys_only(path: Path) -> bool:
    """Whether `path` is a zarr v3 chunk key (`c/0/1/...`) or a tree of them: digit names only."""
    if plain_file(path):
        return True
    return plain_dir(path) and all(entry.name.isdigit() and _chunk_keys_only(entry) for entry in path.iterdir())


def _previous_export(out: Path) -> bool:
    """Whether `out` is a training set (its attribute) holding nothing but its own group: its
    zarr.json and the arrays this export writes, each its zarr.json and its chunks."""
    try:
        attrs = zarr.open_group(str(out), mode="r").attrs
    except Exception:  # noqa: BLE001 - anything else is not ours to replace
        return False
    if "harvest_training_set" not in attrs:
        return False
    for entry in out.iterdir():
        if entry.name == "zarr.json" and plain_file(entry):
            continue
        if not (entry.name in ARRAYS and plain_dir(entry)):
            return False
        for part in entry.iterdir():
            if not ((part.name == "zarr.json" and plain_file(part)) or (part.name == "c" and _chunk_keys_only(part))):
                return False
    return True


def _check_target(out: Path) -> None:
    check_replaceable(out, "training set", _previous_export)


def person_targets(session: Session, group, rois: np.ndarray,
                   heatmap_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every person's mean projected into its crops' heatmaps, rois (F, P, C, 2, 3) -> targets
    (F, P, C, J, 2) heatmap pixels, NaN where not seen, mask (F, P, C, J) (selection weight > 0,
    seen, inside the heatmap) and weight (F, P, C, J), the selection weight where mask, else 0."""
    mean = np.asarray(read_array(group["mean"]), np.float64)  # (F, P, J, 3)
    rows = mean.shape[:2]
    targets, valid = project_to_heatmaps(session.rig, mean.reshape(-1, *mean.shape[2:]),
                                         rois.reshape(-1, *rois.shape[2:]))  # one row per (frame, person)
    targets, valid = targets.reshape(*rows, *targets.shape[1:]), valid.reshape(*rows, *valid.shape[1:])
    inside = valid & (targets >= -0.5).all(-1) & (targets <= heatmap_size - 0.5).all(-1)
    weight = np.where(inside, np.asarray(read_array(group["selection_weight"]), np.float32)[:, :, None], 0.0)
    return targets, weight > 0, weight.astype(np.float32)


def export_training_set(store_uri: str | os.PathLike, session: Session, out: str | os.PathLike,
                        round_index: int = 0, input_size: int | None = None, heatmap_offset: float | None = None,
                        block_frames: int = 16, progress=None) -> Path:
    """Write the training-set store (see the module doc). Refuses an unfinished round and a
    heatmap-only or keypoint session before anything is written. progress(done_frames, total_frames)."""
    out = local_target(out, "training-set")
    data = read_finished_round(str(store_uri), session.session_id, round_index)
    check_session(session, data)
    if not has_video(session):
        raise ExportError(f"session {session.session_id} has no video: a training set needs images")
    if data.rois is None:
        raise ExportError(f"the training set needs image crops; session {session.session_id} round {round_index} "
                          f"has {data.evidence.kind} evidence without any")
    group = data.group
    _check_target(out)
    heatmap_size = int(data.heatmaps(0).shape[-1])
    size = int(input_size or 4 * heatmap_size)
    model_id = group.attrs.get("heatmap_model")
    offset = float(model_heatmap_offset(model_id) if heatmap_offset is None else heatmap_offset)
    num_frames = data.num_frames
    rois = every_person_rois(group, np.arange(num_frames))  # (F, P, C, 2, 3)
    present = np.zeros(rois.shape[:2], bool)
    rows, persons = person_rows(group, np.arange(num_frames))
    present[rows, persons] = True
    rois[~present] = np.nan
    targets, mask, weight = person_targets(session, group, rois, heatmap_size)
    # frame, camera, person: a frame's views are read once for all its people
    rois, targets, mask, weight = (np.swapaxes(a, 1, 2) for a in (rois, targets, mask, weight))
    targets = targets.astype(np.float32)
    affines = crop_affine(rois, size, heatmap_size, offset)
    num_cameras, num_persons = rois.shape[1:3]
    frames = np.arange(data.frame_start, data.frame_start + num_frames, dtype=np.int64)
    table = read_array(group["persons"]) if "persons" in group else None
    person_ids = np.arange(num_persons, dtype=np.int64) if table is None else np.asarray(table[:, 0], np.int64)

    from harvest_tasks.heatmaps.video.opening import open_frames

    with atomic_dir(out, _check_target) as root:
        written = zarr.open_group(str(root), mode="w")
        written.attrs.update({
            "harvest_training_set": FORMAT_VERSION, "session_id": session.session_id, "round": round_index,
            "source_store": str(store_uri), "joint_names": list(data.joint_names),
            "camera_names": list(data.camera_names), "skeleton": data.skeleton.model_dump(mode="json"),
            "input_size": size, "heatmap_size": heatmap_size, "heatmap_offset": offset,
            "heatmap_model": model_id,
        })
        crops = written.create_array("crops", shape=(num_frames, num_cameras, num_persons, size, size, 3),
                                     dtype=np.uint8, chunks=(1, 1, 1, size, size, 3))
        for name, values in (("targets", targets), ("mask", mask), ("weight", weight), ("rois", rois),
                             ("crop_affine", affines)):
            written.create_array(name, data=values, chunks=(block_frames, *values.shape[1:]))
        written.create_array("frames", data=frames)
        written.create_array("person_ids", data=person_ids)
        sources = [open_frames(session.root / session.manifest.videos[c]) for c in data.camera_names]
        try:
            for start in range(0, num_frames, block_frames):
                stop = min(start + block_frames, num_frames)
                crops[start:stop] = read_context_crops(sources, frames[start:stop], affines[start:stop], size, 1.0,
                                                       batch_frames=block_frames)
                if progress is not None:
                    progress(stop, num_frames)
        finally:
            for source in sources:
                source.close()
    return out


def open_training_set(path: str | os.PathLike) -> zarr.Group:
    """A training-set store, read-only; refuses anything else, and another format, with a one-line error."""
    try:
        group = zarr.open_group(str(path), mode="r")
    except FileNotFoundError:
        raise ExportError(f"no training set at {path}") from None
    version = group.attrs.get("harvest_training_set")
    if version is None:
        raise ExportError(f"{path} is not a Harvest training set (format {FORMAT_VERSION})")
    if version != FORMAT_VERSION:
        raise ExportError(f"{path} is a training set of format {version}, this Harvest reads format {FORMAT_VERSION} "
                          "(selection weights): export it again")
    return group
