"""Checks of a round without ground truth.

* Leave-one-camera-out (LOCO): for each camera h, each person of the round is harvested again
  from the other cameras only (fusion and exact PS via `harvest_tasks.ps.frame.harvest_frame` on
  the person's own views, as its PS saw them, its stored cube and limb lengths), the new means are projected into h and
  compared with h's own heatmap peaks (the store's `peaks`). The median pixel distance says how
  well the other views predict a view they never saw: an error that a view's own evidence cannot
  hide. The cube and the limb lengths were estimated with every camera, so they are not held out.
  Needs at least 3 cameras (2 left to fuse).
* Reprojection error and limb-length stability of the round itself: harvest_tasks.products.report.figures
  (`round_figures`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from pydantic import BaseModel

from harvest_tasks.device import default_device
from storage_schemas.errors import HarvestError
from harvest_tasks.evidence.person_frames import solve_person_frame
from harvest_tasks.solve_pool import workers_for, shared_map
from harvest_tasks.products.report.figures import RoundData, RoundFigures, round_figures
from harvest_tasks.products.rounds import as_persons
from harvest_tasks.store.reads import read_array
from storage_schemas.configs import PipelineConfig

DEFAULT_MAX_FRAMES = 64


def _float(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None


def _median(values: np.ndarray) -> float | None:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


class CameraLoco(BaseModel):
    camera: str
    median_px: float | None  # held-out camera: median over frames and joints of |projection - own peak|
    median_px_selected: float | None  # the same over the round's selected joints
    count: int  # (frame, joint) pairs compared
    in_sample_px: float | None  # the same camera's error for the full-rig harvest (it saw this view)


class LocoResult(BaseModel):
    cameras: list[CameraLoco]
    median_px: float | None  # pooled over every held-out camera
    median_px_selected: float | None
    frames: list[int]  # store frames evaluated (of the first person; each person's are its own present ones)
    min_score: float
    persons: dict[str, float | None] = {}  # track id -> the median over its held-out cameras


@dataclass
class LocoViews:
    """One person's own views on the rows of a frame list it is present in with a cube."""

    rows: np.ndarray  # (N,) indices into the frame list
    heatmaps: np.ndarray  # (N, C, J, H, W) float32
    rois: np.ndarray  # (N, C, 2, 3)
    cubes: np.ndarray  # (N, 4)


def sample_frames(num_frames: int, max_frames: int | None) -> np.ndarray:
    """Evenly spaced store frames, at most `max_frames` (all when None)."""
    if max_frames is None or num_frames <= max_frames:
        return np.arange(num_frames)
    return np.unique(np.linspace(0, num_frames - 1, max_frames).round().astype(int))


def loco_views(data: RoundData, frames: Sequence[int], config: PipelineConfig = PipelineConfig()) -> LocoViews:
    """The person's own views (its round's adapter's, as its PS saw them) and cubes on the frames
    of `frames` it is present in with a cube, read once for every held-out camera."""
    if data.group is None or "cubes" not in data.group or data.limb_lengths is None:
        raise HarvestError(f"round {data.round_index} of {data.session_id} has no cubes or limb lengths")
    frames = np.asarray(frames, dtype=int)
    cubes = np.asarray(read_array(data.group["cubes"], frames))[:, data.person_index]
    rows = np.flatnonzero(data.present[frames] & np.isfinite(cubes).all(-1))
    if not len(rows):
        return LocoViews(rows, np.zeros((0,)), np.zeros((0,)), cubes[rows])
    heatmaps, rois = data.views(frames[rows], config.persons)
    return LocoViews(rows, heatmaps, rois, cubes[rows])


def loco_means(data: RoundData, rig, held_out: str, frames: Sequence[int], config: PipelineConfig = PipelineConfig(),
               device: torch.device | None = None, progress: Callable[[int, int], None] | None = None,
               views: LocoViews | None = None) -> np.ndarray:
    """(len(frames), J, 3) means harvested from every camera but `held_out` (NaN in a frame the
    person is absent from); `views`: loco_views of `frames`, read here when None."""
    views = loco_views(data, frames, config) if views is None else views
    device = default_device(device)
    others = [c for c in data.camera_names if c != held_out]
    index = [data.camera_names.index(c) for c in others]
    # As the ps stage solves them: in this thread and the task's worker processes.
    workers = workers_for(device)
    solve = partial(solve_person_frame, rig=rig.subset(others), parents=data.skeleton.parents, fusion=config.fusion,
                    ps=config.ps, device=str(device))
    # Without the temporal prior: its predictions are triangulated from every view, the held-out
    # one too, which would leak that view's evidence into the harvest it is checked against.
    items = [(views.heatmaps[n][index], views.rois[n][index], views.cubes[n], data.limb_lengths, None)
             for n in range(len(views.rows))]
    out = np.full((len(frames), data.num_joints, 3), np.nan)
    for done, (n, result) in enumerate(shared_map(solve, items, workers)):
        out[views.rows[n]] = result.mean
        if progress is not None:
            progress(done + 1, len(views.rows))
    return out


def loco_errors(data: RoundData, rig, held_out: str, frames: Sequence[int], config: PipelineConfig = PipelineConfig(),
                min_score: float = 0.0, device: torch.device | None = None, progress=None,
                views: LocoViews | None = None) -> np.ndarray:
    """(len(frames), J) pixel distance in `held_out` between the other cameras' harvest projected
    into it and its own heatmap peaks; NaN where a mean is missing or behind the camera, or the
    peak's score is below `min_score`."""
    if data.peaks is None:
        raise HarvestError(f"round {data.round_index} of {data.session_id} has no heatmap peaks (run the cubes stage)")
    means = loco_means(data, rig, held_out, frames, config, device, progress, views)
    finite = np.isfinite(means).all(-1)
    pixels, depth = rig[held_out].project_with_depth(np.where(finite[..., None], means, 0.0))
    peaks = data.peaks[np.asarray(frames, dtype=int), data.camera_names.index(held_out)]  # (F', J, 3)
    error = np.linalg.norm(pixels - peaks[..., :2], axis=-1)
    bad = ~finite | (depth <= 0) | ~(peaks[..., 2] >= min_score)
    return np.where(bad, np.nan, error)


def leave_one_camera_out(data: RoundData | Sequence[RoundData], rig, config: PipelineConfig | None = None,
                         max_frames: int | None = DEFAULT_MAX_FRAMES, min_score: float = 0.0,
                         device: torch.device | None = None, figures: RoundFigures | None = None,
                         progress: Callable[[str, int, int], None] | None = None) -> LocoResult:
    """LOCO for every camera (see the module doc) of one person, or of every person pooled, over
    at most `max_frames` evenly spaced frames of each person's own. `figures` (the round's own
    figures) give each camera's in-sample error; computed when None. progress(stage, done, total)."""
    persons = as_persons(data)
    first = persons[0]
    if len(first.camera_names) < 3:
        raise HarvestError(f"leave-one-camera-out needs at least 3 cameras, session {first.session_id} has "
                         f"{len(first.camera_names)}")
    config = config or PipelineConfig()
    figures = figures or round_figures(persons, rig, min_score=min_score)
    errors: dict[str, list[np.ndarray]] = {camera: [] for camera in first.camera_names}
    selected: list[np.ndarray] = []
    per_person: dict[str, float | None] = {}
    evaluated_frames = None
    for person in persons:
        present = np.flatnonzero(person.present)
        frames = present[sample_frames(len(present), max_frames)]
        evaluated_frames = frames if evaluated_frames is None else evaluated_frames
        views = loco_views(person, frames, config)
        own = []
        for camera in first.camera_names:
            label = f"loco without {camera}" + (f", person {person.person_id}" if len(persons) > 1 else "")
            report = (lambda d, t, label=label: progress(label, d, t)) if progress else None
            camera_errors = loco_errors(person, rig, camera, frames, config, min_score, device, report, views)
            errors[camera].append(camera_errors)
            own.append(camera_errors.ravel())
        selected.append(person.selected[frames])
        per_person[str(person.person_id)] = _median(np.concatenate(own))
    selected_all = np.concatenate(selected)
    results, pooled, pooled_selected = [], [], []
    for camera in first.camera_names:
        camera_errors = np.concatenate(errors[camera])
        pooled.append(camera_errors.ravel())
        pooled_selected.append(camera_errors[selected_all])
        results.append(CameraLoco(
            camera=camera, median_px=_median(camera_errors), median_px_selected=_median(camera_errors[selected_all]),
            count=int(np.isfinite(camera_errors).sum()),
            in_sample_px=_float(figures.reprojection_px_per_camera.get(camera, float("nan"))),
        ))
    return LocoResult(cameras=results, median_px=_median(np.concatenate(pooled)),
                      median_px_selected=_median(np.concatenate(pooled_selected)),
                      frames=[int(f) for f in evaluated_frames], min_score=float(min_score), persons=per_person)
