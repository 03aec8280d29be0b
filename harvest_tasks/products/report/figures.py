"""Summary figures of one harvesting round, read from the store. Pure: numpy and zarr only.

Every figure is a plain float (NaN where it cannot be computed, e.g. a joint never harvested);
lengths and MPJPE are in world units (metres for Pose2Sim and Qualisys calibrations), reprojection
errors in image pixels.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from harvest_tasks.errors import HarvestError
from harvest_tasks.store.rounds import RoundData


def load_groundtruth(path: str | os.PathLike, joint_names: Iterable[str]) -> np.ndarray:
    """(F, J, 3) ground truth from a groundtruth.npz (joints3d, joint_names), mapped onto
    `joint_names` by name; NaN for joints the file lacks."""
    joint_names = list(joint_names)
    with np.load(Path(path)) as data:
        joints3d = np.asarray(data["joints3d"], dtype=np.float64)
        names = [str(n) for n in data["joint_names"]] if "joint_names" in data else joint_names
    out = np.full((joints3d.shape[0], len(joint_names), 3), np.nan)
    for j, name in enumerate(joint_names):
        if name in names:
            out[:, j] = joints3d[:, names.index(name)]
    return out


def align_groundtruth(groundtruth: np.ndarray, frame_start: int, num_frames: int) -> np.ndarray:
    """The round's frames of a session's ground truth (recorded frames, or already the round's)."""
    if len(groundtruth) >= frame_start + num_frames:
        return groundtruth[frame_start:frame_start + num_frames]
    if len(groundtruth) == num_frames:
        return groundtruth
    raise HarvestError(f"ground truth has {len(groundtruth)} frames, the round covers frames "
                     f"{frame_start}..{frame_start + num_frames}")


class JointFigures(BaseModel):
    joint: str
    selected_fraction: float
    reprojection_px: float  # median over frames and views
    log_det_cov: float  # mean over frames
    mpjpe_all: float | None = None
    mpjpe_selected: float | None = None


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
    limb_lengths: dict[str, float]  # "parent-child" -> world units
    limb_stability_pct: dict[str, float]  # std / median of the per-frame limb length, %
    limb_stability_pct_median: float
    empty_frames: int = 0  # frames without any pose (nobody in view, or no pose fits the limb lengths)
    empty_joints: int = 0  # joints without a pose (no view has evidence), those of empty frames included
    stage_seconds: dict[str, float] = {}
    total_seconds: float | None = None
    # The stage keys of the round shown: a run that finds the same keys needs no new report.
    stage_keys: dict[str, str] = {}
    mpjpe_all: float | None = None
    mpjpe_selected: float | None = None
    joints: list[JointFigures]

    def joint_rows(self) -> list[dict[str, Any]]:
        """One dict per joint (NaN as None), e.g. for a table."""
        rows = []
        for j in self.joints:
            row = j.model_dump()
            rows.append({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in row.items()})
        return rows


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


def round_figures(
    data: RoundData,
    rig,
    groundtruth: np.ndarray | str | os.PathLike | None = None,
    stage_results: Iterable[Any] | Mapping[str, float] | None = None,
    min_score: float = 0.0,
) -> RoundFigures:
    """Summary figures of a round.

    rig: the session's CameraGroup (for reprojection). groundtruth: (F, J, 3) aligned with
    data.joint_names (session frames or the round's), or a groundtruth.npz path. stage_results:
    StageResults (anything with .stage and .seconds) or {stage: seconds}.
    """
    names, cameras = data.joint_names, data.camera_names
    selected = data.selected
    errors = reprojection_errors(data, rig, min_score)
    log_det = data.log_det_cov()
    empty = ~np.isfinite(data.mean).all(axis=-1)  # (F, J): the PS stage stores NaN for them

    lengths = {}
    stability = {}
    for (p, c), (limb, series) in zip(data.edges, limb_length_series(data).items()):
        stored = data.limb_lengths[c] if data.limb_lengths is not None else np.nan
        median = _median(series)
        lengths[limb] = float(stored) if np.isfinite(stored) else median
        finite = series[np.isfinite(series)]
        stability[limb] = float(100 * np.std(finite) / median) if finite.size > 1 and median > 0 else float("nan")

    errors_3d = None
    if groundtruth is not None:
        if not isinstance(groundtruth, np.ndarray):
            groundtruth = load_groundtruth(groundtruth, names)
        gt = align_groundtruth(np.asarray(groundtruth, dtype=np.float64), data.frame_start, data.num_frames)
        errors_3d = np.linalg.norm(data.mean - gt, axis=-1)  # (F, J), NaN where either is missing

    seconds: dict[str, float] = {}
    if stage_results is not None:
        if isinstance(stage_results, Mapping):
            items = list(stage_results.items())
        else:
            items = [(r["stage"], r["seconds"]) if isinstance(r, Mapping) else (r.stage, r.seconds) for r in stage_results]
        for stage, value in items:
            seconds[str(stage)] = seconds.get(str(stage), 0.0) + float(value)

    records = data.group.attrs.get("stages", {}) if data.group is not None else {}
    joints = []
    for j, name in enumerate(names):
        joints.append(JointFigures(
            joint=name,
            selected_fraction=float(selected[:, j].mean()) if data.num_frames else float("nan"),
            reprojection_px=_median(errors[:, :, j]),
            log_det_cov=_mean(log_det[:, j]),
            mpjpe_all=None if errors_3d is None else _mean(errors_3d[:, j]),
            mpjpe_selected=None if errors_3d is None else _mean(errors_3d[selected[:, j], j]),
        ))
    return RoundFigures(
        session_id=data.session_id,
        round_index=data.round_index,
        frame_start=data.frame_start,
        num_frames=data.num_frames,
        num_cameras=len(cameras),
        num_joints=len(names),
        selected_fraction=float(selected.mean()) if selected.size else float("nan"),
        reprojection_px=_median(errors),
        reprojection_px_selected=_median(errors[:, selected]),
        reprojection_px_per_camera={cam: _median(errors[c]) for c, cam in enumerate(cameras)},
        limb_lengths=lengths,
        limb_stability_pct=stability,
        limb_stability_pct_median=_median(np.array(list(stability.values()))),
        empty_frames=int(empty.all(axis=1).sum()) if empty.size else 0,
        empty_joints=int(empty.sum()),
        stage_seconds=seconds,
        total_seconds=float(sum(seconds.values())) if seconds else None,
        stage_keys={stage: str(record["key"]) for stage, record in records.items() if "key" in record},
        mpjpe_all=None if errors_3d is None else _mean(errors_3d),
        mpjpe_selected=None if errors_3d is None else _mean(errors_3d[selected]),
        joints=joints,
    )
