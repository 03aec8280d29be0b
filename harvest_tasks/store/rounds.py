"""The one reader of a round: one person's small arrays (means, covariances, selection, peaks,
ROIs, limb lengths) read once into a RoundData, with a handle on the group for per-frame heatmaps,
every person's (read_finished_persons), and the check that a round has finished before anything
is exported or reported from it."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from harvest_tasks.selection.rules import covariance_uncertainty
from harvest_tasks.store.layout import StoreError, check_readable, done_flags, open_session, read_array, round_group
from storage_schemas.skeleton import Skeleton

# The round's big arrays, a heatmap or a marginal window per joint and frame: too big to decode
# whole before every export.
PER_PIXEL_ARRAYS = ("heatmaps", "crop_heatmaps", "marginals")
# det(cov) is clamped here before the log: a marginal on one voxel has a zero determinant.
LOG_DET_FLOOR = 1e-30


@dataclass
class RoundData:
    """One person's small arrays of a round (read once; the store's person axis taken out) and a
    handle on the group for per-frame heatmaps."""

    session_id: str
    round_index: int
    frame_start: int
    joint_names: list[str]
    camera_names: list[str]
    skeleton: Skeleton
    mean: np.ndarray  # (F, J, 3) float64
    cov: np.ndarray  # (F, J, 3, 3) float64
    selected: np.ndarray  # (F, J) bool
    peaks: np.ndarray | None  # (F, C, J, 3): x, y image px, score
    rois: np.ndarray | None  # (F, C, 2, 3) image -> heatmap affine
    limb_lengths: np.ndarray | None  # (J,) limb from each joint's parent
    present: np.ndarray  # (F,) bool: the frames the person is in
    group: zarr.Group | None = None
    person_index: int = 0  # along the store's person axis
    person_id: int = 0  # the track's id (the persons table)

    @property
    def num_frames(self) -> int:
        return int(self.mean.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.mean.shape[1])

    @property
    def edges(self) -> list[tuple[int, int]]:
        """(parent, child) joint indices of the skeleton tree."""
        return [(int(p), int(c)) for p, c in self.skeleton.edge_indices]

    def log_det_cov(self) -> np.ndarray:
        """(F, J) log det(cov), det clamped at LOG_DET_FLOOR; NaN where the covariance is missing."""
        valid = np.isfinite(self.cov).all(axis=(-1, -2))
        det = covariance_uncertainty(np.where(valid[..., None, None], self.cov, np.eye(3)))
        return np.where(valid, np.log(np.maximum(det, LOG_DET_FLOOR)), np.nan)

    def heatmaps(self, frame: int) -> np.ndarray | None:
        """(C, J, H, W) float32 heatmaps of the person in store frame `frame` (`person_heatmaps`),
        or None if the round has none."""
        if self.group is None:
            return None
        return person_heatmaps(self.group, frame, self.person_index)

    @classmethod
    def from_group(cls, group: zarr.Group, session_attrs: Mapping[str, Any] | None = None,
                   person: int = 0, decoded: dict[str, np.ndarray] | None = None) -> "RoundData":
        """Person `person` (an index along the person axis) of a round group; the session
        attributes (joints, cameras, skeleton) are read from the parent group unless given.
        `decoded`: the group's arrays already read, by name, filled as they are read (so the
        people of one round share one read of each array)."""
        decoded = {} if decoded is None else decoded
        if session_attrs is None:
            parent = group.path.rsplit("/", 1)[0] if "/" in group.path else ""
            session_attrs = dict(zarr.open_group(store=group.store, path=parent, mode="r").attrs)
        missing = [name for name in ("mean", "cov", "selected") if name not in group]
        if missing:
            raise StoreError(f"round {group.path} has no {', '.join(missing)}: run the ps and selection stages first")

        def read(name: str, dtype=None, person_axis: bool = True) -> np.ndarray | None:
            if name not in group:
                return None
            if name not in decoded:
                decoded[name] = read_array(group[name])
            values = np.asarray(decoded[name], dtype=dtype)
            # each person's own copy: the arrays are shared between the people of the round
            return np.array(values[:, person]) if person_axis else np.array(values)

        table = read("persons", person_axis=False)
        limb_lengths = read("limb_lengths", np.float64, person_axis=False)
        mean = read("mean", np.float64)
        present = read("present", bool)

        name = group.path.rsplit("/", 1)[-1]
        return cls(
            session_id=str(session_attrs.get("session_id", "")),
            round_index=int(name.split("-")[-1]) if name.startswith("round-") else 0,
            frame_start=int(group.attrs.get("frame_start", 0)),
            joint_names=list(session_attrs["joint_names"]),
            camera_names=list(session_attrs["camera_names"]),
            skeleton=Skeleton.model_validate(session_attrs["skeleton"]),
            mean=mean,
            cov=read("cov", np.float64),
            selected=read("selected", bool),
            peaks=read("peaks", np.float64),
            rois=person_rois(group, person),
            limb_lengths=None if limb_lengths is None else limb_lengths[person],
            group=group,
            person_index=person,
            person_id=int(table[person, 0]) if table is not None else person,
            # a round without a persons stage (written by hand) is one subject in every frame
            present=np.ones(len(mean), bool) if present is None else present,
        )

    @staticmethod
    def num_persons(group: zarr.Group) -> int:
        """People along the person axis of a round group."""
        return int(group["mean"].shape[1])


def as_persons(data: RoundData | Sequence[RoundData]) -> list[RoundData]:
    """The people of a round: one RoundData, or every person's (read_finished_persons)."""
    persons = [data] if isinstance(data, RoundData) else list(data)
    if not persons:
        raise ValueError("a round without any person")
    return persons


def person_rois(group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
    """(F, C, 2, 3) image -> heatmap affines of person `person`'s crop in each view, store-local
    `frames`: a multi-person video round's `crop_rois` of the person's member crop (`members`), NaN
    in a view the person is not in; a one-subject round's `rois` (also a bottom-up heatmap round's
    full-frame ones); None for a round without crops (keypoint sessions)."""
    if "crop_rois" in group:
        crops = np.asarray(read_array(group["crop_rois"], frames), np.float64)  # (F, C, K, 2, 3)
        members = read_array(group["members"], frames)[:, person]  # (F, C)
        picked = np.take_along_axis(crops, np.maximum(members, 0)[:, :, None, None, None].astype(np.int64), axis=2)
        return np.where((members >= 0)[:, :, None, None], picked[:, :, 0], np.nan)
    if "rois" in group:
        return np.asarray(read_array(group["rois"], frames), np.float64)
    return None


def member_crops(crop_heatmaps: np.ndarray, crop_rois: np.ndarray,
                 members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One person's own crops of one frame of a multi-person video round: crop_heatmaps
    (C, K, J, H, W), crop_rois (C, K, 2, 3), members (C,) the person's crop per view (-1: not in
    it) -> heatmaps (C, J, H, W) float32, zero in a view the person is not in, and rois (C, 2, 3),
    the identity there (the heatmaps are blank: no say)."""
    views = np.arange(len(members))
    inside = members >= 0
    picked = np.maximum(members, 0)
    heatmaps = np.where(inside[:, None, None, None], crop_heatmaps[views, picked].astype(np.float32), np.float32(0))
    rois = np.where(inside[:, None, None], crop_rois[views, picked], np.eye(2, 3))
    return heatmaps, rois


def person_heatmaps(group: zarr.Group, frame: int, person: int) -> np.ndarray | None:
    """(C, J, H, W) float32 heatmaps of person `person` in store frame `frame`: a multi-person video
    round's heatmaps of its own crop per view (`member_crops`); a one-subject round's `heatmaps`;
    None for a round without heatmaps."""
    if "crop_heatmaps" in group:
        return member_crops(read_array(group["crop_heatmaps"], frame), read_array(group["crop_rois"], frame),
                            read_array(group["members"], frame)[person])[0]
    if "heatmaps" in group:
        return read_array(group["heatmaps"], frame).astype(np.float32)
    return None


def read_subject(group: zarr.Group, name: str, frames=slice(None)) -> np.ndarray:
    """Person 0's values of per-person array `name` (frames on axis 0, people on axis 1) for
    store-local `frames`: the one subject of a heatmap or video session."""
    return read_array(group[name], frames)[:, 0]


def finished_round_group(store_uri: str | os.PathLike, session_id: str, round_index: int = 0) -> zarr.Group:
    """A finished round's group, read-only; refuses (one-line StoreError) a round whose PS or
    selection has not finished, or whose per-joint arrays have a chunk that cannot be read back
    (ChunkError, naming it: the next `harvest run` recomputes it), so nothing is written for it.
    The per-pixel arrays (PER_PIXEL_ARRAYS) are read, and checked, frame by frame by their readers."""
    group = round_group(open_session(store_uri, session_id, mode="r"), round_index, create=False)
    for stage in ("ps", "selection"):
        done = done_flags(group, stage)
        if not done.size or not done.all():
            raise StoreError(f"session {session_id} round {round_index}: stage {stage} has not finished; "
                             "run `harvest run` first")
    for name, array in group.arrays():
        if name not in PER_PIXEL_ARRAYS:
            check_readable(array)
    return group


def read_finished_round(store_uri: str | os.PathLike, session_id: str, round_index: int = 0,
                        person: int = 0) -> RoundData:
    """One person's small arrays of a finished round (see finished_round_group): the first, or
    the only one of a single-subject session. A chunk that cannot be read back is a one-line
    ChunkError naming it: the next `harvest run` recomputes it."""
    # from_group reads the session's attributes from the group's parent: no second open.
    return RoundData.from_group(finished_round_group(store_uri, session_id, round_index), person=person)


def read_finished_persons(store_uri: str | os.PathLike, session_id: str, round_index: int = 0) -> list[RoundData]:
    """Every person's RoundData of a finished round, in the order of its persons table."""
    group = finished_round_group(store_uri, session_id, round_index)
    parent = group.path.rsplit("/", 1)[0] if "/" in group.path else ""
    attrs = dict(zarr.open_group(store=group.store, path=parent, mode="r").attrs)
    decoded: dict[str, np.ndarray] = {}
    return [RoundData.from_group(group, attrs, person, decoded) for person in range(RoundData.num_persons(group))]
