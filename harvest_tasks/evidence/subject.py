"""Evidence `subject`: one subject's crops. Joint heatmaps and ROIs of the one person a session
follows, from its own crop heatmaps or the 2D model on its videos (the tracker follows the subject
in 3D); one person, present in every frame. Cubes from robust triangulation of the heatmap peaks,
limb lengths refined on the PS means of its most confident joints."""

from __future__ import annotations

import numpy as np
import zarr

from harvest_tasks.evidence.base import Evidence, RoundContext
from harvest_tasks.evidence.heatmap_sources import write_heatmap_chunks
from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig


def heatmap_arrays(ctx: RoundContext) -> dict[str, ArraySpec]:
    """`heatmaps` (F, C, J, H, W) and `rois` (F, C, 2, 3): each view's heatmaps and their affines."""
    frames, cameras, joints = ctx.plan.num_frames, len(ctx.session.camera_names), ctx.session.skeleton.num_joints
    return {"heatmaps": ArraySpec((frames, cameras, joints, *ctx.heatmap_size()), np.float16),
            "rois": ArraySpec((frames, cameras, 2, 3), np.float64)}


def model_or_file_digest(ctx: RoundContext) -> str:
    """The 2D model's weights where it runs on the videos, else what the session brings."""
    return ctx.heatmap_model.weights_sha256 if ctx.session.inputs == "video" else ctx.session.inputs


class OneSubject(Evidence):
    kind = "subject"
    evidence_names = ("heatmaps", "rois")
    view_inputs = ("heatmaps", "rois")
    several_people = False

    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        return heatmap_arrays(ctx)

    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        write_heatmap_chunks(ctx, todo)

    def evidence_digest(self, ctx: RoundContext) -> str:
        return model_or_file_digest(ctx)

    def find_people(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        frames, cameras, joints = ctx.plan.num_frames, len(ctx.session.camera_names), ctx.session.skeleton.num_joints
        return {"persons": np.array([[0, ctx.plan.start, ctx.plan.stop - 1, frames]]),
                "present": np.ones((frames, 1), bool),
                "members": np.zeros((frames, 1, cameras), np.int16),
                "person_joints": np.full((frames, 1, joints, 3), np.nan, np.float32),
                "person_views": np.zeros((frames, 1, joints), np.int8)}

    def place_cubes(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        from harvest_tasks.fusion.cube import place_cubes, triangulate_peaks
        from harvest_tasks.fusion.peaks import heatmap_peaks
        from harvest_tasks.store.reads import read_array

        cfg = ctx.config.cube
        heatmaps, rois = ctx.round["heatmaps"], ctx.round["rois"]
        num_frames, num_cameras, num_joints = heatmaps.shape[:3]
        pixels = np.empty((num_frames, num_cameras, num_joints, 2))
        scores = np.empty((num_frames, num_cameras, num_joints))
        all_rois = read_array(rois)
        for chunk in range(ctx.plan.num_chunks):
            local = ctx.plan.chunk(chunk)
            pixels[local], scores[local] = heatmap_peaks(read_array(heatmaps, local), all_rois[local])
        roi_scale = np.sqrt(np.abs(np.linalg.det(all_rois[..., :2])))  # heatmap px per image px
        threshold_px = cfg.ransac_threshold_px / np.median(roi_scale, axis=1)
        points, inlier_count = triangulate_peaks(ctx.session.rig, pixels, scores, cfg.peak_threshold, threshold_px)
        return {"peaks": np.concatenate([pixels, scores[..., None]], axis=-1)[:, None],
                "triangulated": points[:, None], "triangulated_inliers": inlier_count[:, None],
                "cubes": place_cubes(points, inlier_count, cfg)[:, None]}

    def limb_lengths(self, ctx: RoundContext) -> tuple[np.ndarray, float]:
        """Medians over confidently triangulated frames, then refined on the means of the most
        confident PS joints of a sample of frames."""
        from harvest_tasks.device import default_device
        from harvest_tasks.evidence.person_frames import harvest_person_frames
        from harvest_tasks.solve_pool import workers_for
        from harvest_tasks.ps.limbs import estimate_limb_lengths
        from harvest_tasks.selection.rules import covariance_uncertainty, select_most_confident
        from harvest_tasks.store.reads import read_array

        skeleton = ctx.session.skeleton
        points = read_array(ctx.round["triangulated"]).astype(np.float64)[:, 0]
        inliers = read_array(ctx.round["triangulated_inliers"])[:, 0]
        min_views = min(3, len(ctx.session.camera_names))
        lengths, counts = estimate_limb_lengths(points, inliers >= min_views, skeleton.parents, skeleton.joint_names,
                                                ctx.config.limbs.min_confident_frames)
        sample = np.unique(np.linspace(0, ctx.plan.num_frames - 1, min(ctx.config.limbs.refine_frames,
                                                                        ctx.plan.num_frames)).round().astype(int))
        device = default_device()
        workers = workers_for(device)
        row = {int(frame): i for i, frame in enumerate(sample)}
        for refine in range(ctx.config.limbs.refine_passes):
            means = np.empty((len(sample), skeleton.num_joints, 3))
            uncertainty = np.empty((len(sample), skeleton.num_joints))
            solved = harvest_person_frames(ctx, sample, lengths[None], device, workers)
            for n, (frame_index, _, frame) in enumerate(solved):
                i = row[frame_index]
                with np.errstate(invalid="ignore"):  # an empty joint's NaN covariance: NaN, never confident
                    means[i], uncertainty[i] = frame.mean, covariance_uncertainty(frame.covariance)
                ctx.progress(f"limbs (refine {refine + 1})", n + 1, len(sample))
            confident = select_most_confident(uncertainty, ctx.config.selection.fraction)
            lengths, counts = estimate_limb_lengths(means, confident, skeleton.parents, skeleton.joint_names,
                                                    min(ctx.config.limbs.min_confident_frames, len(sample)))
        return lengths[None], float(counts[counts > 0].min())

    def own_views(self, arrays: dict[str, np.ndarray], i: int, person: int,
                  config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(arrays["heatmaps"][i], np.float32), arrays["rois"][i]

    def person_rois(self, group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
        from harvest_tasks.store.reads import read_array

        return np.asarray(read_array(group["rois"], frames), np.float64)


EVIDENCE = OneSubject()
