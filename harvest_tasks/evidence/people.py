"""What the kinds of evidence of several people share: each view's 2D people (`keypoints2d`) are
associated across views frame by frame (harvest_tasks/multiperson) and given identities over the
whole session (harvest_tasks/identity); session.toml's `persons = N` is the capacity of that
linking. Each person's cube is centred on its triangulated joints, its limb lengths are medians
over its frames of the limbs the association triangulated."""

from __future__ import annotations

import hashlib
import threading
import weakref
from collections import OrderedDict

import numpy as np
import zarr

from harvest_tasks.evidence.base import Evidence, RoundContext
from harvest_tasks.session.loading import SessionError
from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE, lineage_attribute
from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig


def keypoints2d_array(ctx: RoundContext) -> dict[str, ArraySpec]:
    """`keypoints2d` (F, C, K, J, 3): each view's 2D people (x, y image px, score), NaN past its people."""
    session = ctx.session
    return {"keypoints2d": ArraySpec((ctx.plan.num_frames, len(session.camera_names), session.max_view_people,
                                      session.skeleton.num_joints, 3), np.float32, np.nan)}


# Frames associated in this process, by their inputs: the video evidence associates every frame
# it stores (its people guide the next frame's crops) and the persons stage then associates the
# same stored frames again, in the same process (1.5-2 s of the balancing trial's run).
_ASSOCIATED: OrderedDict[bytes, list] = OrderedDict()
_ASSOCIATED_FRAMES = 4096
_ASSOCIATED_LOCK = threading.Lock()
_RIG_KEYS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _rig_key(rig) -> bytes:
    """The content of a camera rig, once per rig object."""
    key = _RIG_KEYS.get(rig)
    if key is None:
        key = _RIG_KEYS[rig] = hashlib.sha256(rig.to_spec().model_dump_json().encode()).digest()
    return key


def associate_stored_frame(ctx: RoundContext, views: np.ndarray) -> list:
    """The 3D people (association.Person3D) of one frame's stored 2D people `views` (C, K, J, 3)
    (`keypoints2d`: a view's people come first along K, then rows all NaN). The same inputs (the
    frame's values, rig, skeleton and association config) are associated once per process; the
    people returned then are shared, their arrays read-only."""
    from harvest_tasks.multiperson.association import associate_frame

    views = np.array(views, dtype=np.float64, order="C")  # what is associated, whatever the stored dtype
    views[np.isnan(views)] = np.nan  # one NaN bit pattern: the store's fill and numpy's own differ
    config = ctx.config.persons.association
    edges = ctx.session.skeleton.edge_indices
    key = hashlib.blake2b(b"".join([_rig_key(ctx.session.rig), config.digest().encode(), repr(edges).encode(),
                                    repr(views.shape).encode(), views.tobytes()])).digest()
    with _ASSOCIATED_LOCK:
        if key in _ASSOCIATED:
            _ASSOCIATED.move_to_end(key)
            return _ASSOCIATED[key]
    people2d = [view[:int((~np.isnan(view).all(axis=(-1, -2))).sum())] for view in views]
    found = associate_frame(people2d, ctx.session.rig, edges, config)
    for person in found:
        person.joints.flags.writeable = False
        person.view_counts.flags.writeable = False
    with _ASSOCIATED_LOCK:
        _ASSOCIATED[key] = found
        while len(_ASSOCIATED) > _ASSOCIATED_FRAMES:
            _ASSOCIATED.popitem(last=False)
    return found


def other_people(people2d: np.ndarray, members: np.ndarray) -> np.ndarray:
    """(C, K, J, 3) a frame's stored 2D people `people2d` (keypoints2d) without one person's own,
    members (C,) (its row per view, -1: none): those rows NaN."""
    others = np.array(people2d, dtype=np.float64)
    views = np.flatnonzero(members >= 0)
    others[views, members[views]] = np.nan
    return others


class SeveralPeople(Evidence):
    """The people, cubes and limbs of a round of several people, whatever gave its 2D people."""

    several_people = True

    def find_people(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        from harvest_tasks.identity import identify_people
        from harvest_tasks.store.reads import read_array

        cfg = ctx.config.persons
        keypoints2d = read_array(ctx.round["keypoints2d"])  # (F, C, K, J, 3)
        found = []
        for f in range(ctx.plan.num_frames):
            found.append(associate_stored_frame(ctx, keypoints2d[f]))
            if f % 25 == 24 or f == ctx.plan.num_frames - 1:
                ctx.progress("persons (association)", f + 1, ctx.plan.num_frames)
        num_joints = keypoints2d.shape[3]
        manifest = ctx.session.manifest
        identities = identify_people(
            [np.stack([p.joints for p in people]) if people else np.zeros((0, num_joints, 3)) for people in found],
            ctx.session.skeleton.edge_indices, manifest.fps, manifest.persons,
            [np.array([p.view_counts.sum() for p in people]) for people in found], cfg.tracking)
        if not identities.persons:
            raise SessionError(f"session {ctx.session.session_id}: no person found in any frame of its "
                               f"{self.kind} evidence (two views must agree on one, in at least "
                               f"{cfg.tracking.confirm_frames} frames: {self.no_person_hint})")
        return _person_arrays(found, identities, keypoints2d.shape[1], num_joints, ctx.plan.start)

    def place_cubes(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        from harvest_tasks.fusion.cube import steady_centres
        from harvest_tasks.multiperson.person_ps import person_cube
        from harvest_tasks.store.reads import read_array

        keypoints2d = read_array(ctx.round["keypoints2d"])  # (F, C, K, J, 3)
        members = read_array(ctx.round["members"]).astype(np.int64)  # (F, P, C)
        joints = read_array(ctx.round["person_joints"]).astype(np.float64)
        present = read_array(ctx.round["present"])
        frames, cameras = np.meshgrid(np.arange(members.shape[0]), np.arange(members.shape[2]), indexing="ij")
        peaks = keypoints2d[frames[:, None], cameras[:, None], np.maximum(members, 0)]  # (F, P, C, J, 3)
        peaks[members < 0] = np.nan
        cube = ctx.config.cube
        cubes = np.full(present.shape + (4,), np.nan)
        for f, p in zip(*np.nonzero(present)):
            cubes[f, p] = person_cube(joints[f, p], cube.person_side)
        # Each identity's centres in the order of its frames: a double's stray joints or a bad
        # triangulation that throws one frame's cube off is pulled back to its path, across the
        # frames it is unseen in as between any two.
        for p in range(present.shape[1]):
            frames = np.flatnonzero(present[:, p])
            if len(frames):
                cubes[frames, p, :3] = steady_centres(cubes[frames, p, :3], cube.smoothing_frames, cube.max_jump)
        return {"peaks": peaks, "triangulated": joints, "triangulated_inliers": read_array(ctx.round["person_views"]),
                "cubes": cubes}

    def limb_lengths(self, ctx: RoundContext) -> tuple[np.ndarray, float]:
        from harvest_tasks.multiperson.person_ps import person_limb_lengths
        from harvest_tasks.store.reads import read_array

        points = read_array(ctx.round["triangulated"]).astype(np.float64)  # (F, P, J, 3)
        lengths = person_limb_lengths(points, ctx.session.skeleton.parents)
        return lengths, float(read_array(ctx.round["present"]).sum(axis=0).min())


class PeopleCrops(SeveralPeople):
    """Several people whose evidence is one crop of heatmaps per 2D person and view (`crop_heatmaps`
    (F, C, K, J, H, W) and `crop_rois` (F, C, K, 2, 3), NaN past a view's people): a person's views
    are the crops of its own 2D person in each view it is in."""

    view_inputs = ("crop_heatmaps", "crop_rois", "members")

    def own_views(self, arrays: dict[str, np.ndarray], i: int, person: int,
                  config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        return member_crops(arrays["crop_heatmaps"][i], arrays["crop_rois"][i], arrays["members"][i, person])

    def person_rois(self, group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
        from harvest_tasks.store.reads import read_array

        crops = np.asarray(read_array(group["crop_rois"], frames), np.float64)  # (F, C, K, 2, 3)
        members = read_array(group["members"], frames)[:, person]  # (F, C)
        picked = np.take_along_axis(crops, np.maximum(members, 0)[:, :, None, None, None].astype(np.int64), axis=2)
        return np.where((members >= 0)[:, :, None, None], picked[:, :, 0], np.nan)


def member_crops(crop_heatmaps: np.ndarray, crop_rois: np.ndarray,
                 members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One person's own crops of one frame: crop_heatmaps (C, K, J, H, W), crop_rois (C, K, 2, 3),
    members (C,) the person's crop per view (-1: not in it) -> heatmaps (C, J, H, W) float32, zero
    in a view the person is not in, and rois (C, 2, 3), the identity there (the heatmaps are blank:
    no say)."""
    views = np.arange(len(members))
    inside = members >= 0
    picked = np.maximum(members, 0)
    heatmaps = np.where(inside[:, None, None, None], crop_heatmaps[views, picked].astype(np.float32), np.float32(0))
    rois = np.where(inside[:, None, None], crop_rois[views, picked], np.eye(2, 3))
    return heatmaps, rois


def _person_arrays(found: list, identities, num_cameras: int, num_joints: int,
                   first_frame: int) -> dict[str, np.ndarray]:
    """The persons stage's arrays from each frame's 3D people (`associate_frame`) and their
    identities (`identify_people`, whose ids are the person axis), with the identities' lineage
    (the persons table's attribute, store/lineage.py). A double merged into a person
    lends it its 2D people in the views it lacks, and the joints it lacks: the same body, seen by
    views the association gave to another 3D person."""
    frames, people = len(found), len(identities.persons)
    present = np.zeros((frames, people), bool)
    members = np.full((frames, people, num_cameras), -1, np.int16)
    joints = np.full((frames, people, num_joints, 3), np.nan, np.float32)
    views = np.zeros((frames, people, num_joints), np.int8)
    for f, (frame_people, ids, merged_into) in enumerate(zip(found, identities.ids, identities.merged_into)):
        for person, p in zip(frame_people, ids):
            if p < 0:
                continue
            present[f, p] = True
            joints[f, p], views[f, p] = person.joints, person.view_counts
            for view, index in person.members.items():
                members[f, p, view] = index
        for double, kept in enumerate(merged_into):
            p = ids[kept] if kept >= 0 else -1
            if p < 0:
                continue
            lacking = ~np.isfinite(joints[f, p]).all(-1)
            joints[f, p][lacking] = frame_people[double].joints[lacking]
            views[f, p][lacking] = frame_people[double].view_counts[lacking]
            for view, index in frame_people[double].members.items():
                if members[f, p, view] < 0:
                    members[f, p, view] = index
    table = np.array([[t.id, first_frame + t.first, first_frame + t.last, t.frames] for t in identities.persons])
    return {"persons": table, "present": present, "members": members, "person_joints": joints,
            "person_views": views, LINEAGE_ATTRIBUTE: lineage_attribute(identities.lineage, first_frame)}
