"""Stage `persons`: the people of the round and their identities over time.

Each view's 2D people (`keypoints2d`: from keypoint JSON, from the crops of a video, or grouped
from bottom-up heatmaps) are associated across views frame by frame and tracked
(harvest_tasks/multiperson); session.toml's `persons = N` keeps the N longest tracks. A session
with `persons = 1`, or a heatmaps.zarr of person crops, follows one subject: one person, present
in every frame. Writes the `persons` table, each person's presence, its member 2D person per view
and its triangulated joints, then creates the person stages' arrays, whose person axis is known
from here on.
"""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.multiperson.association import Person3D, associate_frame
from harvest_tasks.multiperson.tracking import Tracks, keep_longest, track_people
from harvest_tasks.session.loading import SessionError
from harvest_tasks.stages.context import PERSON_STAGES, HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array


def persons_stage(ctx: HarvestContext) -> StageResult:
    """Find the round's people (one for a session of one subject) and store the persons table."""
    started = time.perf_counter()
    key, pending = ctx.begin("persons", 1)
    if pending:
        found = _every_person(ctx) if ctx.session.multi_person else _one_subject(ctx)
        outputs = ctx.outputs("persons", replace=True, persons=len(found["persons"]))
        for name, values in found.items():
            outputs[name][:] = values
        mark_done(ctx.round, "persons", 1, 0)
        ctx.create_outputs(PERSON_STAGES[1:])
        ctx.progress("persons", 1, 1)
    table = read_array(ctx.round["persons"])
    return ctx.result("persons", key, 1, int(bool(pending)), started, persons=float(len(table)),
                      mean_frames_present=float(table[:, 3].mean()))


def _one_subject(ctx: HarvestContext) -> dict[str, np.ndarray]:
    frames, cameras, joints = ctx.plan.num_frames, len(ctx.session.camera_names), ctx.session.skeleton.num_joints
    return {"persons": np.array([[0, ctx.plan.start, ctx.plan.stop - 1, frames]]),
            "present": np.ones((frames, 1), bool),
            "members": np.zeros((frames, 1, cameras), np.int16),
            "person_joints": np.full((frames, 1, joints, 3), np.nan, np.float32),
            "person_views": np.zeros((frames, 1, joints), np.int8)}


def _every_person(ctx: HarvestContext) -> dict[str, np.ndarray]:
    cfg = ctx.config.persons
    keypoints2d = read_array(ctx.round["keypoints2d"])  # (F, C, K, J, 3)
    found = []
    for f in range(ctx.plan.num_frames):
        found.append(associate_stored_frame(ctx, keypoints2d[f]))
        if f % 25 == 24 or f == ctx.plan.num_frames - 1:
            ctx.progress("persons (association)", f + 1, ctx.plan.num_frames)
    num_joints = keypoints2d.shape[3]
    tracks = track_people([np.stack([p.joints for p in people]) if people else np.zeros((0, num_joints, 3))
                           for people in found], cfg.tracking)
    if ctx.session.manifest.persons is not None:
        tracks = keep_longest(tracks, ctx.session.manifest.persons)
    if not tracks.persons:
        raise SessionError(f"session {ctx.session.session_id}: no person found in any frame of its "
                           f"{ctx.session.evidence} (two views must agree on one: check the calibration's units"
                           + (" and the keypoint layout)" if ctx.session.evidence == "keypoints" else ")"))
    return _person_arrays(found, tracks, keypoints2d.shape[1], num_joints, ctx.plan.start)


def associate_stored_frame(ctx: HarvestContext, views: np.ndarray) -> list[Person3D]:
    """The 3D people of one frame's stored 2D people `views` (C, K, J, 3) (`keypoints2d`: a view's
    people come first along K, then rows all NaN)."""
    people2d = [view[:int((~np.isnan(view).all(axis=(-1, -2))).sum())].astype(np.float64) for view in views]
    return associate_frame(people2d, ctx.session.rig, ctx.session.skeleton.edge_indices,
                           ctx.config.persons.association)


def _person_arrays(found: list, tracks: Tracks, num_cameras: int, num_joints: int,
                   first_frame: int) -> dict[str, np.ndarray]:
    """The persons stage's arrays from each frame's 3D people (`associate_frame`) and their tracks."""
    column = {person.id: index for index, person in enumerate(tracks.persons)}
    frames, people = len(found), len(column)
    present = np.zeros((frames, people), bool)
    members = np.full((frames, people, num_cameras), -1, np.int16)
    joints = np.full((frames, people, num_joints, 3), np.nan, np.float32)
    views = np.zeros((frames, people, num_joints), np.int8)
    for f, (frame_people, ids) in enumerate(zip(found, tracks.ids)):
        for person, person_id in zip(frame_people, ids):
            if person_id not in column:
                continue
            p = column[person_id]
            present[f, p] = True
            joints[f, p], views[f, p] = person.joints, person.view_counts
            for view, index in person.members.items():
                members[f, p, view] = index
    table = np.array([[t.id, first_frame + t.first, first_frame + t.last, t.frames] for t in tracks.persons])
    return {"persons": table, "present": present, "members": members, "person_joints": joints,
            "person_views": views}
