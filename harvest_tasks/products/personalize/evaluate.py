"""Held-out evaluation of a harvested round without ground truth (the rounds are compared on frames
never used for fine-tuning).

* Leave-one-camera-out (LOCO) 2D error: for each frame and camera c, harvest the frame (unaries +
  exact PS, the round's cube and limb lengths) from the other cameras only, project that pose into
  c and measure the distance to c's own heatmap peaks, in image pixels. The held-out view is
  judged against a 3D pose it did not vote for.
* Reprojection error: the round's harvested pose (all cameras) projected into every view against
  that view's heatmap peaks, in image pixels, over all joints and over the selected ones.
* Camera agreement: for each pair of cameras, the joint triangulated (DLT) from the two views'
  heatmap peaks alone, projected back into both; the mean distance to the two peaks, in image
  pixels. It reads the 2D model and the calibration only, not the round's PS: zero when the two
  peaks are the images of one 3D point.
* Limb-length stability: per limb, the standard deviation of its length in the round's poses over
  the frames, in percent of its median length.

LOCO and reprojection measure agreement with the round's own harvest, so they favour arms that
train on more joints whatever those joints' accuracy. `reference_figures` measures against
something the round did not produce: a reference harvest of the same recording from more cameras
(the cameras a `cameras` list in session.toml left out), in 3D, and in the left-out cameras'
images, which the round neither fine-tuned on nor harvested from.
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import combinations

import numpy as np
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.products.evaluation import no_groundtruth
from harvest_tasks.products.report.figures import limb_length_series
from harvest_tasks.products.rounds import RoundData, read_finished_persons
from harvest_tasks.session.loading import Session
from harvest_tasks.store.reads import read_array
from storage_schemas.configs import PipelineConfig

__all__ = ["loco_errors", "reprojection_errors", "camera_agreement_errors", "limb_stability_pct", "heldout_figures",
           "target_agreement", "round_crop_heatmaps", "reference_joint_errors", "unseen_camera_errors",
           "reference_figures"]


def _stats(errors: np.ndarray, prefix: str) -> dict[str, float]:
    """Median, mean, 90th percentile and the share within 10 / 20 px of finite errors."""
    e = np.asarray(errors, np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {f"{prefix}_count": 0}
    return {f"{prefix}_median_px": round(float(np.median(e)), 3), f"{prefix}_mean_px": round(float(e.mean()), 3),
            f"{prefix}_p90_px": round(float(np.percentile(e, 90)), 3),
            f"{prefix}_within_10px": round(float((e <= 10).mean()), 4),
            f"{prefix}_within_20px": round(float((e <= 20).mean()), 4), f"{prefix}_count": int(len(e))}


def reprojection_errors(session: Session, data: RoundData, frames: np.ndarray) -> np.ndarray:
    """(F, C, J) pixel distance between one person's pose projected into each view and its own
    peaks there, on store-local `frames`; NaN where the person or its pose is missing."""
    frames = np.asarray(frames)
    mean, peaks = data.mean[frames], np.asarray(data.peaks[frames], np.float64)
    projected = np.moveaxis(session.rig.project(np.nan_to_num(mean)), 0, 1)  # (F, C, J, 2)
    error = np.linalg.norm(projected - peaks[..., :2], axis=-1)
    return np.where(np.isfinite(mean).all(-1)[:, None], error, np.nan)


def loco_errors(session: Session, data: RoundData, frames: np.ndarray, config: PipelineConfig,
                progress: Callable[[str, int, int], None] | None = None,
                device: torch.device | str | None = None) -> np.ndarray:
    """(F, C, J) one person's leave-one-camera-out 2D error in image pixels (module doc), one
    camera at a time through harvest_tasks.products.evaluation's LOCO, its views read once."""
    if len(session.camera_names) < 3:
        raise HarvestError(f"leave-one-camera-out needs at least 3 cameras, session {session.session_id} has "
                         f"{len(session.camera_names)}")
    device = torch.device(device) if device is not None else None
    views = no_groundtruth.loco_views(data, frames, config)
    per_camera = []
    for camera in session.camera_names:
        report = (lambda d, t, camera=camera: progress(f"leave-one-camera-out ({camera})", d, t)) if progress else None
        per_camera.append(no_groundtruth.loco_errors(data, session.rig, camera, frames, config, device=device,
                                                     progress=report, views=views))
    return np.stack(per_camera, axis=1)


def camera_agreement_errors(rig: CameraGroup, peaks: np.ndarray) -> np.ndarray:
    """(F, C(C-1)/2, J) two-view disagreement in image pixels (module doc) of one person's heatmap
    peaks (F, C, J, 3) (x, y image px, score), camera pairs in `itertools.combinations` order; NaN
    where either view has no peak."""
    pixels = np.moveaxis(np.asarray(peaks, np.float64)[..., :2], 1, 0)  # (C, F, J, 2)
    per_pair = []
    for a, b in combinations(range(len(rig)), 2):
        pair = rig.subset([rig.names[a], rig.names[b]])
        seen = pixels[[a, b]]
        point = pair.triangulate(seen)  # (F, J, 3), NaN where a view has no peak
        reprojected = pair.project(np.nan_to_num(point))  # (2, F, J, 2)
        error = np.linalg.norm(reprojected - seen, axis=-1).mean(axis=0)
        per_pair.append(np.where(np.isfinite(point).all(-1), error, np.nan))
    return np.stack(per_pair, axis=1)


def limb_stability_pct(data: RoundData, frames: np.ndarray) -> dict[str, float | None]:
    """Per limb "parent-child" of one person: 100 * std / median of its length over store-local
    `frames` (None with fewer than two finite lengths)."""
    frames = np.asarray(frames, np.int64)
    stability = {}
    for limb, series in limb_length_series(data).items():
        lengths = series[frames]
        lengths = lengths[np.isfinite(lengths)]
        median = float(np.median(lengths)) if lengths.size else 0.0
        stability[limb] = round(float(100 * lengths.std() / median), 3) if lengths.size > 1 and median > 0 else None
    return stability


def _per_joint_medians(errors: np.ndarray, joint_names: list[str]) -> dict[str, float | None]:
    """(..., J) errors -> {joint: median of its finite errors}."""
    flat = np.asarray(errors, np.float64).reshape(-1, len(joint_names))
    return {name: _median_or_none(flat[:, j]) for j, name in enumerate(joint_names)}


def _error_figures(cameras: list[str], joints: list[str], reprojection: np.ndarray, selected: np.ndarray,
                   agreement: np.ndarray, loco: np.ndarray | None) -> dict:
    """The figures of reprojection errors (F, C, J), selection (F, J), camera agreement
    (F, pairs, J) and LOCO errors (F, C, J)."""
    figures = {**_stats(reprojection, "reprojection"),
               **_stats(np.where(selected[:, None], reprojection, np.nan), "reprojection_selected"),
               "selected_fraction": round(float(selected.mean()), 4) if selected.size else 0.0,
               **_stats(agreement, "camera_agreement"),
               "camera_agreement_median_px_per_joint": _per_joint_medians(agreement, joints)}
    if loco is not None:
        figures.update(_stats(loco, "loco"))
        figures["loco_median_px_per_camera"] = {name: _median_or_none(loco[:, c]) for c, name in enumerate(cameras)}
        figures["loco_median_px_per_joint"] = _per_joint_medians(loco, joints)
    return figures


def _limb_figures(stability: dict[str, float | None]) -> dict:
    """Per-limb stability and its median over the limbs."""
    values = np.array([v for v in stability.values() if v is not None], np.float64)
    return {"limb_stability_pct": stability, "limb_stability_pct_median": _median_or_none(values)}


def _median_or_none(errors: np.ndarray) -> float | None:
    finite = errors[np.isfinite(errors)]
    return round(float(np.median(finite)), 3) if finite.size else None


def heldout_figures(session: Session, store_uri: str, round_index: int, frames: np.ndarray,
                    config: PipelineConfig | None = None, loco: bool = True,
                    progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Figures of a finished round on store-local `frames` (module doc), over every person and, in
    `persons`, per person (its track id, the frames it is present in): LOCO 2D error (all joints,
    per camera and per joint; skipped, saying why, with fewer than 3 cameras), reprojection error
    (all joints and selected ones), camera agreement (all joints and per joint) and limb-length
    stability (per limb; pooled: each limb's median over the persons)."""
    config = config or PipelineConfig()
    persons = read_finished_persons(store_uri, session.session_id, round_index)  # opened and checked once
    frames = np.asarray(frames, dtype=np.int64)
    cameras, joints = list(session.camera_names), list(persons[0].joint_names)
    figures: dict = {"round": round_index, "frames": int(len(frames)),
                     "model": persons[0].group.attrs.get("heatmap_model")}
    with_loco = loco and len(cameras) >= 3
    if loco and not with_loco:
        figures["loco_skipped"] = f"{len(cameras)} cameras; leave-one-camera-out needs at least 3"
    every: dict[str, list[np.ndarray]] = {"reprojection": [], "selected": [], "agreement": [], "loco": []}
    limbs, per_person = [], []
    for data in persons:
        present = frames[data.present[frames]]
        report = (lambda s, d, t, who=data.person_id: progress(f"person {who}: {s}", d, t)) if progress else None
        errors = {"reprojection": reprojection_errors(session, data, present), "selected": data.selected[present],
                  "agreement": camera_agreement_errors(session.rig, data.peaks[present]),
                  "loco": loco_errors(session, data, present, config, report) if with_loco else None}
        limbs.append(limb_stability_pct(data, present))
        per_person.append({"person": data.person_id, "frames": int(len(present)),
                           **_error_figures(cameras, joints, **errors), **_limb_figures(limbs[-1])})
        for name, values in errors.items():
            if values is not None:
                every[name].append(values)
    joined = {name: np.concatenate(values) if values else None for name, values in every.items()}
    pooled_limbs = {limb: _median_or_none(np.array([np.nan if s[limb] is None else s[limb] for s in limbs]))
                    for limb in limbs[0]}
    figures.update(_error_figures(cameras, joints, **joined))
    figures.update(_limb_figures(pooled_limbs))
    figures["persons"] = per_person
    return figures


def round_crop_heatmaps(model, session: Session, group, frames: np.ndarray, cameras: list[str] | None = None,
                        batch_size: int = 16, rois: np.ndarray | None = None) -> np.ndarray:
    """(F, C, J, H, W) heatmap scores of `model` on the crops of a round's stored ROIs (store-local
    `frames`; `cameras` of the session that harvested the round, all by default), joints in the
    session skeleton's order; or on the crops of `rois` (F, C, 2, 3) (a person's, NaN: a zero crop)."""
    from harvest_tasks.geometry.crops import crop_affine
    from harvest_tasks.heatmaps.video.opening import open_frames
    from harvest_tasks.products.personalize.crops import read_context_crops

    frames = np.asarray(frames, np.int64)
    cameras = list(session.camera_names if cameras is None else cameras)
    columns = [session.camera_names.index(c) for c in cameras]
    if rois is None:
        rois = np.asarray(group["rois"].get_orthogonal_selection((frames, columns)), np.float64)
    affines = crop_affine(rois, model.input_size, model.heatmap_size, model.heatmap_offset)
    start = int(group.attrs.get("frame_start", session.frames.start))
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in cameras]
    try:
        crops = read_context_crops(sources, start + frames, affines, model.input_size, 1.0)
    finally:
        for s in sources:
            s.close()
    joints = [list(model.joint_names).index(j) for j in session.skeleton.joint_names]
    flat = crops.reshape(-1, *crops.shape[2:])
    out = []
    for i in range(0, len(flat), batch_size):
        x = torch.from_numpy(flat[i:i + batch_size]).permute(0, 3, 1, 2).float().div_(255.0)
        out.append(model.heatmaps(x).float().cpu().numpy()[:, joints])
    heatmaps = np.concatenate(out) if out else np.zeros((0, len(joints), model.heatmap_size, model.heatmap_size), np.float32)
    return heatmaps.reshape(len(frames), len(cameras), *heatmaps.shape[1:])


def target_agreement(model, session: Session, group, frames: np.ndarray, arm: str = "ps-sel", sigma: float = 1.0,
                     batch_size: int = 16) -> dict:
    """How well a heatmap model reproduces a round's targets on its crops: masked heatmap MSE and the
    distance (heatmap pixels) from each masked joint's heatmap peak to its target. Every model is
    run on the same crops (every person's, the round's ROIs) against the same targets, so two models
    compare directly."""
    from harvest_tasks.fusion.peaks import heatmap_peaks
    from harvest_tasks.products.personalize.finetune import masked_heatmap_loss
    from harvest_tasks.products.personalize.targets import gaussian_heatmaps, view_annotations

    frames = np.asarray(frames, np.int64)
    ann = view_annotations(group, session.rig, frames, arm, model.heatmap_size)
    scores = round_crop_heatmaps(model, session, group, ann.frames, batch_size=batch_size, rois=ann.rois)
    scores = scores.reshape(-1, *scores.shape[2:])
    uv = ann.uv.reshape(-1, *ann.uv.shape[2:])
    mask = ann.mask.reshape(-1, ann.mask.shape[-1])
    loss = masked_heatmap_loss(torch.from_numpy(scores), torch.from_numpy(gaussian_heatmaps(uv, model.heatmap_size, sigma)),
                               torch.from_numpy(mask), logits=False)
    identity = np.broadcast_to(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (len(scores), 2, 3))
    peaks, _ = heatmap_peaks(scores, identity)
    d = np.linalg.norm(peaks - uv, axis=-1)[mask]
    return {"target_mse": round(float(loss), 7), "peak_to_target_median_hm_px": round(float(np.median(d)), 3),
            "peak_to_target_mean_hm_px": round(float(d.mean()), 3), "joints": int(len(d))}


def first_person(group, name: str, frames: np.ndarray) -> np.ndarray:
    """The first person's values of per-person array `name` on store-local `frames`: the reference
    comparisons are of one subject's harvests."""
    return read_array(group[name], frames)[:, 0]


def reference_joint_errors(group, reference_group, frames: np.ndarray) -> np.ndarray:
    """(F, J) distance (world units) between a round's PS means and a reference round's, on
    store-local `frames` of both (the two stores must cover the same frame range)."""
    from harvest_tasks.products.evaluation.metrics import joint_errors

    for attr in ("frame_start", "frame_stop"):
        if group.attrs.get(attr) != reference_group.attrs.get(attr):
            raise HarvestError(f"the reference round covers frames {reference_group.attrs.get('frame_start')}:"
                             f"{reference_group.attrs.get('frame_stop')}, the round {group.attrs.get('frame_start')}:"
                             f"{group.attrs.get('frame_stop')}: harvest both over the same frames")
    frames = np.asarray(frames, np.int64)
    return joint_errors(first_person(group, "mean", frames), first_person(reference_group, "mean", frames))


def unseen_camera_errors(model, reference_session: Session, reference_group, cameras: list[str],
                         frames: np.ndarray) -> np.ndarray:
    """(F, C, J) image-pixel distance, in each of `cameras`, between `model`'s heatmap peaks on the
    reference round's crops and the reference pose projected into that camera."""
    from harvest_tasks.fusion.peaks import heatmap_peaks

    frames = np.asarray(frames, np.int64)
    columns = [reference_session.camera_names.index(c) for c in cameras]
    scores = round_crop_heatmaps(model, reference_session, reference_group, frames, cameras)
    rois = np.asarray(reference_group["rois"].get_orthogonal_selection((frames, columns)), np.float64)
    peaks, _ = heatmap_peaks(scores, rois)
    mean = np.asarray(first_person(reference_group, "mean", frames), np.float64)
    projected = np.moveaxis(reference_session.rig.subset(cameras).project(np.nan_to_num(mean)), 0, 1)
    error = np.linalg.norm(peaks - projected, axis=-1)
    return np.where(np.isfinite(mean).all(-1)[:, None], error, np.nan)


def reference_figures(session: Session, group, reference_session: Session, reference_group, frames: np.ndarray,
                      model=None) -> dict:
    """A round against a reference harvest on store-local `frames` (module doc): 3D joint error
    (world units) over all joints and over the joints the reference selected, with its share under
    0.05 and 0.1 world units (5 and 10 cm on metric rigs); and, given the round's `model`, the 2D
    error in the reference's cameras that the round's session left out (image px)."""
    errors = reference_joint_errors(group, reference_group, frames)
    selected = np.asarray(first_person(reference_group, "selected", np.asarray(frames, np.int64)), bool)
    figures: dict = {}
    for name, e in (("reference_3d", errors), ("reference_3d_selected", np.where(selected, errors, np.nan))):
        e = e[np.isfinite(e)]
        figures.update({f"{name}_mean": round(float(e.mean()), 5), f"{name}_median": round(float(np.median(e)), 5),
                        f"{name}_within_0.05": round(float((e <= 0.05).mean()), 4),
                        f"{name}_within_0.1": round(float((e <= 0.1).mean()), 4), f"{name}_count": int(len(e))})
    unseen = [c for c in reference_session.camera_names if c not in session.camera_names]
    if model is not None and unseen:
        figures.update(_stats(unseen_camera_errors(model, reference_session, reference_group, unseen, frames), "unseen_camera"))
        figures["unseen_cameras"] = unseen
    return figures
