"""Summary figures of one harvesting round, read from the store. Pure: numpy and zarr only.

A round holds one or several people (`read_finished_persons`): each person's figures cover the
frames the person is present in, and the round's figures pool every person's present frames.
Every figure is a plain float (NaN where it cannot be computed, e.g. a joint never harvested);
lengths and MPJPE are in world units (metres for Pose2Sim and Qualisys calibrations), reprojection
errors in image pixels.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from storage_schemas.errors import HarvestError
from harvest_tasks.products.rounds import RoundData, as_persons
from harvest_tasks.store.lineage import StoredLineage

# An identity present in fewer frames is a short track (a fragment or a ghost, as bench shelf counts
# them: tracks of 10 frames or more).
SHORT_TRACK_FRAMES = 10


def load_groundtruth_persons(path: str | os.PathLike, joint_names: Iterable[str]) -> np.ndarray:
    """(F, T, J, 3) ground truth of T people from a groundtruth.npz (joints3d (F, J, 3) of one
    person or (F, T, J, 3) of several, NaN where absent; joint_names), mapped onto `joint_names` by
    name; NaN for joints the file lacks."""
    joint_names = list(joint_names)
    with np.load(Path(path)) as data:
        joints3d = np.asarray(data["joints3d"], dtype=np.float64)
        names = [str(n) for n in data["joint_names"]] if "joint_names" in data else joint_names
    if joints3d.ndim == 3:
        joints3d = joints3d[:, None]
    if joints3d.ndim != 4 or joints3d.shape[-1] != 3:
        raise HarvestError(f"{path}: joints3d has shape {joints3d.shape}, expected (frames, [people,] joints, 3)")
    out = np.full((*joints3d.shape[:2], len(joint_names), 3), np.nan)
    for j, name in enumerate(joint_names):
        if name in names:
            out[:, :, j] = joints3d[:, :, names.index(name)]
    return out


def load_groundtruth(path: str | os.PathLike, joint_names: Iterable[str]) -> np.ndarray:
    """(F, J, 3) ground truth of one person from a groundtruth.npz (see load_groundtruth_persons)."""
    people = load_groundtruth_persons(path, joint_names)
    if people.shape[1] != 1:
        raise HarvestError(f"{path}: ground truth of {people.shape[1]} people where one was expected")
    return people[:, 0]


def align_groundtruth(groundtruth: np.ndarray, frame_start: int, num_frames: int) -> np.ndarray:
    """The round's frames of a session's ground truth (recorded frames, or already the round's)."""
    if len(groundtruth) >= frame_start + num_frames:
        return groundtruth[frame_start:frame_start + num_frames]
    if len(groundtruth) == num_frames:
        return groundtruth
    raise HarvestError(f"ground truth has {len(groundtruth)} frames, the round covers frames "
                     f"{frame_start}..{frame_start + num_frames}")


def match_groundtruth(persons: Sequence[RoundData], groundtruth: np.ndarray) -> list[np.ndarray | None]:
    """Each person's (F, J, 3) ground truth from the round-aligned (F, T, J, 3) truths of T people:
    the assignment of least total mean joint distance (over the frames and joints both have), as
    the persons' ids need not be the ground truth's order; None for a person left without one."""
    from scipy.optimize import linear_sum_assignment

    costs = np.empty((len(persons), groundtruth.shape[1]))
    counts = np.empty(costs.shape, dtype=np.int64)
    for p, person in enumerate(persons):
        distances = np.linalg.norm(person.mean[:, None] - groundtruth, axis=-1)  # (F, T, J)
        finite = np.isfinite(distances)
        counts[p] = finite.sum(axis=(0, 2))
        costs[p] = np.where(finite, distances, 0.0).sum(axis=(0, 2)) / np.maximum(counts[p], 1)
    # A pair that never overlaps is only matched when nothing better is left.
    costs = np.where(counts > 0, costs, np.finfo(np.float64).max / (costs.size + 1))
    matched: list[np.ndarray | None] = [None] * len(persons)
    for p, t in zip(*linear_sum_assignment(costs)):
        matched[p] = groundtruth[:, t]
    return matched


def person_truths(persons: Sequence[RoundData],
                  groundtruth: np.ndarray | Sequence[np.ndarray | None] | str | os.PathLike | None) -> list[np.ndarray | None]:
    """Each person's round-aligned (F, J, 3) ground truth (None: none). groundtruth: a groundtruth.npz
    path, (F, J, 3) of one person or (F, T, J, 3) of several (matched with match_groundtruth;
    session frames or the round's), or already one array or None per person."""
    first = persons[0]
    if groundtruth is None:
        return [None] * len(persons)
    if isinstance(groundtruth, (str, os.PathLike)):
        groundtruth = load_groundtruth_persons(groundtruth, first.joint_names)
    if not isinstance(groundtruth, np.ndarray):
        truths = list(groundtruth)
        if len(truths) != len(persons):
            raise ValueError(f"{len(truths)} ground truths for {len(persons)} persons")
        return [None if t is None else align_groundtruth(np.asarray(t, dtype=np.float64), first.frame_start,
                                                         first.num_frames) for t in truths]
    people = np.asarray(groundtruth, dtype=np.float64)
    people = people[:, None] if people.ndim == 3 else people
    return match_groundtruth(persons, align_groundtruth(people, first.frame_start, first.num_frames))


class JointFigures(BaseModel):
    joint: str
    selected_fraction: float
    reprojection_px: float  # median over frames and views
    log_det_cov: float  # mean over frames
    mpjpe_all: float | None = None
    mpjpe_selected: float | None = None


class PersonFigures(BaseModel):
    """One person's figures, over the frames the person is present in."""

    person_id: int
    first_frame: int  # session frames; -1 for a person never present
    last_frame: int
    frames_present: int
    selected_fraction: float
    reprojection_px: float  # median over frames, views and joints
    reprojection_px_selected: float
    log_det_cov: float  # mean over frames and joints
    limb_lengths: dict[str, float]  # "parent-child" -> world units
    limb_stability_pct: dict[str, float]  # std / median of the per-frame limb length, %
    limb_stability_pct_median: float
    empty_frames: int = 0  # present frames without any pose
    mpjpe_all: float | None = None
    mpjpe_selected: float | None = None
    joints: list[JointFigures]


class IdentityHealth(BaseModel):
    """How well the identities hold together, without ground truth: from the presence and the
    lineage the persons stage kept (store/lineage.py)."""

    tracks: int  # identities
    short_tracks: int  # identities present in fewer than SHORT_TRACK_FRAMES frames
    gaps: int  # runs of absent frames between an identity's first and last frame, over every identity
    links: int | None = None  # links made between tracklets (None: a round without a lineage)
    bridged_gaps: int | None = None  # of those, links across missed frames
    doubles_merged: int | None = None
    speed_vetoes: int | None = None


def identity_health(present: np.ndarray, lineage: StoredLineage | None = None) -> IdentityHealth:
    """The identity health of a round's presence (F, P) bool and its lineage (None: none kept)."""
    present = np.asarray(present, bool)
    frames = present.sum(axis=0)
    gaps = 0
    for column in present.T:
        seen = np.flatnonzero(column)
        if seen.size:
            span = column[seen[0]:seen[-1] + 1]
            gaps += int(np.sum(span[1:] & ~span[:-1]))  # each return after an absence ends one gap
    health = IdentityHealth(tracks=present.shape[1], short_tracks=int(np.sum(frames < SHORT_TRACK_FRAMES)), gaps=gaps)
    if lineage is None:
        return health
    return health.model_copy(update={
        "links": len(lineage.links), "bridged_gaps": sum(link.gap > 1 for link in lineage.links),
        "doubles_merged": lineage.doubles_merged, "speed_vetoes": lineage.speed_vetoes})


class RoundFigures(BaseModel):
    session_id: str
    round_index: int
    frame_start: int
    num_frames: int
    num_cameras: int
    num_joints: int
    selected_fraction: float
    reprojection_px: float  # median over frames, views and joints
    reprojection_px_selected: float  # the same over selected joints only
    reprojection_px_per_camera: dict[str, float]
    # Per limb the median over persons of each person's figure (the person's own with one person).
    limb_lengths: dict[str, float]  # "parent-child" -> world units
    limb_stability_pct: dict[str, float]  # std / median of the per-frame limb length, %
    limb_stability_pct_median: float  # over every person's limbs
    # Frames and joints of present persons: with several people, person-frames.
    empty_frames: int = 0  # frames without any pose (nobody in view, or no pose fits the limb lengths)
    empty_joints: int = 0  # joints without a pose (no view has evidence), those of empty frames included
    stage_seconds: dict[str, float] = {}
    total_seconds: float | None = None
    # The stage keys of the round shown: a run that finds the same keys needs no new report.
    stage_keys: dict[str, str] = {}
    mpjpe_all: float | None = None
    mpjpe_selected: float | None = None
    joints: list[JointFigures]  # every present person's frames pooled per joint
    persons: list[PersonFigures] = []  # in the order of the round's persons table
    identity: IdentityHealth | None = None  # several people, or identities with a lineage


def _median(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else float("nan")


def _mean(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(np.mean(values)) if values.size else float("nan")


def reprojection_errors(data: RoundData, rig, min_score: float = 0.0) -> np.ndarray:
    """(C, F, J) pixel distance between each harvested mean projected into a view and that view's
    heatmap peak; NaN where the mean or peak is missing, the point is behind the camera, or the
    peak's score is below `min_score`."""
    if data.peaks is None:
        return np.full((len(data.camera_names), data.num_frames, data.num_joints), np.nan)
    means = np.where(np.isfinite(data.mean), data.mean, 0.0)
    pixels, depth = rig.project_with_depth(means)  # (C, F, J, 2), (C, F, J)
    peaks = np.moveaxis(data.peaks, 1, 0)  # (C, F, J, 3)
    error = np.linalg.norm(pixels - peaks[..., :2], axis=-1)
    bad = (~np.isfinite(data.mean).all(-1))[None] | (depth <= 0) | (peaks[..., 2] < min_score)
    return np.where(bad, np.nan, error)


def limb_length_series(data: RoundData) -> dict[str, np.ndarray]:
    """Per limb "parent-child": (F,) |mean_child - mean_parent|."""
    names = data.joint_names
    return {f"{names[p]}-{names[c]}": np.linalg.norm(data.mean[:, c] - data.mean[:, p], axis=-1) for p, c in data.edges}


@dataclass(frozen=True)
class _Evidence:
    """Per-frame figures of the frames a person is present in (N of them; several people's are
    concatenated along frames)."""

    errors: np.ndarray  # (C, N, J) reprojection px
    selected: np.ndarray  # (N, J) bool
    log_det: np.ndarray  # (N, J)
    empty: np.ndarray  # (N, J) bool: no pose
    errors_3d: np.ndarray | None  # (N, J) distance to the ground truth; None without one

    @classmethod
    def of(cls, data: RoundData, rig, truth: np.ndarray | None, min_score: float) -> "_Evidence":
        present = data.present
        errors_3d = None if truth is None else np.linalg.norm(data.mean - truth, axis=-1)[present]
        return cls(errors=reprojection_errors(data, rig, min_score)[:, present], selected=data.selected[present],
                   log_det=data.log_det_cov()[present], empty=~np.isfinite(data.mean[present]).all(axis=-1),
                   errors_3d=errors_3d)

    @classmethod
    def pooled(cls, items: Sequence["_Evidence"]) -> "_Evidence":
        errors_3d = None
        if any(e.errors_3d is not None for e in items):  # NaN for persons without a ground truth
            errors_3d = np.concatenate([np.full(e.selected.shape, np.nan) if e.errors_3d is None else e.errors_3d
                                        for e in items])
        return cls(errors=np.concatenate([e.errors for e in items], axis=1),
                   selected=np.concatenate([e.selected for e in items]),
                   log_det=np.concatenate([e.log_det for e in items]),
                   empty=np.concatenate([e.empty for e in items]), errors_3d=errors_3d)

    @property
    def selected_fraction(self) -> float:
        return float(self.selected.mean()) if self.selected.size else float("nan")

    def mpjpe(self, selected_only: bool) -> float | None:
        if self.errors_3d is None:
            return None
        return _mean(self.errors_3d[self.selected] if selected_only else self.errors_3d)

    def joints(self, names: Sequence[str]) -> list[JointFigures]:
        return [JointFigures(
            joint=name,
            selected_fraction=float(self.selected[:, j].mean()) if len(self.selected) else float("nan"),
            reprojection_px=_median(self.errors[:, :, j]),
            log_det_cov=_mean(self.log_det[:, j]),
            mpjpe_all=None if self.errors_3d is None else _mean(self.errors_3d[:, j]),
            mpjpe_selected=None if self.errors_3d is None else _mean(self.errors_3d[self.selected[:, j], j]),
        ) for j, name in enumerate(names)]


def _limb_figures(data: RoundData) -> tuple[dict[str, float], dict[str, float]]:
    """A person's limb lengths (the stored ones, else the median over frames) and their stability."""
    lengths, stability = {}, {}
    for (p, c), (limb, series) in zip(data.edges, limb_length_series(data).items()):
        stored = data.limb_lengths[c] if data.limb_lengths is not None else np.nan
        median = _median(series)
        lengths[limb] = float(stored) if np.isfinite(stored) else median
        finite = series[np.isfinite(series)]
        stability[limb] = float(100 * np.std(finite) / median) if finite.size > 1 and median > 0 else float("nan")
    return lengths, stability


def _presence(data: RoundData) -> tuple[int, int, int]:
    """Session frames (first, last, count) the person is present in; (-1, -1, 0) for never."""
    frames = np.flatnonzero(data.present)
    if not frames.size:
        return -1, -1, 0
    return data.frame_start + int(frames[0]), data.frame_start + int(frames[-1]), int(frames.size)


def _stage_seconds(stage_results: Iterable[Any] | Mapping[str, float] | None) -> dict[str, float]:
    seconds: dict[str, float] = {}
    if stage_results is None:
        return seconds
    if isinstance(stage_results, Mapping):
        items = list(stage_results.items())
    else:
        items = [(r["stage"], r["seconds"]) if isinstance(r, Mapping) else (r.stage, r.seconds) for r in stage_results]
    for stage, value in items:
        seconds[str(stage)] = seconds.get(str(stage), 0.0) + float(value)
    return seconds


def round_figures(
    data: RoundData | Sequence[RoundData],
    rig,
    groundtruth: np.ndarray | Sequence[np.ndarray | None] | str | os.PathLike | None = None,
    stage_results: Iterable[Any] | Mapping[str, float] | None = None,
    min_score: float = 0.0,
    lineage: StoredLineage | None = None,
) -> RoundFigures:
    """Summary figures of a round: of its one person (a RoundData) or of every person
    (read_finished_persons), each in `persons`, pooled in the round's figures.

    rig: the session's CameraGroup (for reprojection). groundtruth: see person_truths (one person's
    (F, J, 3), several people's (F, T, J, 3), a groundtruth.npz path, or one array or None per
    person). stage_results: StageResults (anything with .stage and .seconds) or {stage: seconds}.
    lineage: how the identities were made (round_lineage), for the identity health.
    """
    persons = as_persons(data)
    first = persons[0]
    names, cameras = first.joint_names, first.camera_names
    evidence = [_Evidence.of(person, rig, truth, min_score)
                for person, truth in zip(persons, person_truths(persons, groundtruth))]
    limbs = [_limb_figures(person) for person in persons]
    person_figures = []
    for person, items, (lengths, stability) in zip(persons, evidence, limbs):
        first_frame, last_frame, frames_present = _presence(person)
        person_figures.append(PersonFigures(
            person_id=person.person_id, first_frame=first_frame, last_frame=last_frame,
            frames_present=frames_present,
            selected_fraction=items.selected_fraction,
            reprojection_px=_median(items.errors),
            reprojection_px_selected=_median(items.errors[:, items.selected]),
            log_det_cov=_mean(items.log_det),
            limb_lengths=lengths, limb_stability_pct=stability,
            limb_stability_pct_median=_median(np.array(list(stability.values()))),
            empty_frames=int(items.empty.all(axis=1).sum()) if items.empty.size else 0,
            mpjpe_all=items.mpjpe(False), mpjpe_selected=items.mpjpe(True),
            joints=items.joints(names),
        ))
    pooled = _Evidence.pooled(evidence)
    limb_names = list(limbs[0][0])
    seconds = _stage_seconds(stage_results)
    records = first.group.attrs.get("stages", {}) if first.group is not None else {}
    return RoundFigures(
        session_id=first.session_id,
        round_index=first.round_index,
        frame_start=first.frame_start,
        num_frames=first.num_frames,
        num_cameras=len(cameras),
        num_joints=len(names),
        selected_fraction=pooled.selected_fraction,
        reprojection_px=_median(pooled.errors),
        reprojection_px_selected=_median(pooled.errors[:, pooled.selected]),
        reprojection_px_per_camera={cam: _median(pooled.errors[c]) for c, cam in enumerate(cameras)},
        limb_lengths={limb: _median(np.array([lengths[limb] for lengths, _ in limbs])) for limb in limb_names},
        limb_stability_pct={limb: _median(np.array([stability[limb] for _, stability in limbs])) for limb in limb_names},
        limb_stability_pct_median=_median(np.array([v for _, stability in limbs for v in stability.values()])),
        empty_frames=int(pooled.empty.all(axis=1).sum()) if pooled.empty.size else 0,
        empty_joints=int(pooled.empty.sum()),
        stage_seconds=seconds,
        total_seconds=float(sum(seconds.values())) if seconds else None,
        stage_keys={stage: str(record["key"]) for stage, record in records.items() if "key" in record},
        mpjpe_all=pooled.mpjpe(False),
        mpjpe_selected=pooled.mpjpe(True),
        joints=pooled.joints(names),
        persons=person_figures,
        identity=identity_health(np.stack([p.present for p in persons], axis=1), lineage)
        if len(persons) > 1 or lineage is not None else None,
    )
