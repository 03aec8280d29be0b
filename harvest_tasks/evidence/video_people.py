"""Evidence `video-people`: a video of several people. Each view's 2D people are the previous
frame's people projected from 3D, and the detector's where those crops cannot serve, one crop
each, with the 2D model's heatmaps, ROI and peaks of every crop (heatmaps/people.py). A person's
views are the heatmaps of its own crop in each view it is in."""

from __future__ import annotations

import numpy as np

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.evidence.heatmap_checks import check_heatmap_values
from harvest_tasks.evidence.heatmap_sources import model_joints, pending_video_frames, record_model
from harvest_tasks.evidence.people import PeopleCrops, associate_stored_frame, keypoints2d_array
from harvest_tasks.store.schema import ArraySpec

# Frames (session frame indices divisible by this) on which the detector runs on every view: each
# person's crop is taken from its box there, not projected from the previous frame.
DETECT_EVERY = 25
# Seconds of video between the frames (session frame indices divisible by that many frames) whose
# images are searched tile by tile for people too small for the detector whole (heatmaps/people.py,
# tile_detections): people who came in since are found there. Once a second rather than every
# DETECT_EVERY frames: on the 60 fps balancing trial that is 2 searches instead of 4, 2-3 s of its
# run, with the same store. Sessions without a frame rate search every DETECT_EVERY frames.
SEARCH_EVERY_S = 1.0


def search_every(fps: float | None) -> int:
    """Frames from one tile search to the next."""
    return DETECT_EVERY if fps is None else max(1, round(SEARCH_EVERY_S * fps))


class VideoPeople(PeopleCrops):
    kind = "video-people"
    evidence_names = ("keypoints2d", "crop_heatmaps", "crop_rois")

    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        session = ctx.session
        frames, cameras, most = ctx.plan.num_frames, len(session.camera_names), session.max_view_people
        return {**keypoints2d_array(ctx),
                "crop_heatmaps": ArraySpec((frames, cameras, most, session.skeleton.num_joints, *ctx.heatmap_size()),
                                           np.float16),
                "crop_rois": ArraySpec((frames, cameras, most, 2, 3), np.float64, np.nan)}

    def evidence_digest(self, ctx: RoundContext) -> str:
        # Which frames re-detect and search decides which 2D people a frame stores.
        return f"{ctx.heatmap_model.weights_sha256}|detect {DETECT_EVERY}|search {SEARCH_EVERY_S} s"

    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        from harvest_tasks.heatmaps.people import frame_people, views_to_detect
        from harvest_tasks.heatmaps.shared_models import load_detector
        from harvest_tasks.store.done import done_flags, mark_done
        from harvest_tasks.store.reads import read_array

        session, model = ctx.session, ctx.heatmap_model
        record_model(ctx, model)
        joints = model_joints(session, model)
        names = list(session.skeleton.joint_names)
        up_joints = tuple([names.index(j) for j in pair if j in names]
                          for pair in (("left_hip", "right_hip"), ("left_shoulder", "right_shoulder")))
        detector = load_detector(str(model.device))
        outputs = ctx.outputs("evidence")
        keypoints2d, crop_heatmaps, crop_rois = outputs["keypoints2d"], outputs["crop_heatmaps"], outputs["crop_rois"]
        most = session.max_view_people
        floor = ctx.config.heatmaps.noise_floor
        done = done_flags(ctx.round, "evidence", ctx.plan.num_chunks)
        every = search_every(session.manifest.fps)
        with pending_video_frames(ctx, todo, depth=2) as (sources, prefetch):
            sizes = [source.size for source in sources]
            for n, chunk in enumerate(todo):
                local, frames = ctx.plan.chunk(chunk), ctx.plan.session_frames(chunk)
                block = np.full((len(frames), *keypoints2d.shape[1:]), np.nan, np.float32)
                block_heatmaps = np.zeros((len(frames), *crop_heatmaps.shape[1:]), np.float16)
                block_rois = np.full((len(frames), *crop_rois.shape[1:]), np.nan)
                # The previous frame's people guide this one's crops; a chunk after a done one starts
                # from its stored last frame, so a resumed run crops as an uninterrupted one.
                expected = seen = None
                if chunk > 0 and done[chunk - 1]:
                    expected, seen = expected_people(ctx, read_array(keypoints2d, local.start - 1))
                for i, frame in enumerate(frames):
                    images = prefetch.get(frame)
                    search = frame % every == 0
                    redetect = expected is None or frame % DETECT_EVERY == 0
                    detect = None if redetect else views_to_detect(expected, seen, sizes)
                    # The decoder waits while the networks run: on 2 cores a thread beside torch's
                    # pool stalls it (heatmaps/inference.py).
                    with prefetch.paused():
                        found = frame_people(images, detector, model, joints, most, expected=expected,
                                             up_joints=up_joints, search=search, detect=detect)
                    for view, (people, maps, rois) in enumerate(zip(found.points, found.heatmaps, found.rois)):
                        check_heatmap_values(maps[None], frame, [session.camera_names[view]] * len(maps),
                                             session.skeleton.joint_names)
                        block[i, view, :len(people)] = people
                        block_heatmaps[i, view, :len(people)] = np.where(maps < floor, 0, maps)
                        block_rois[i, view, :len(people)] = rois
                    expected, seen = expected_people(ctx, block[i])
                    ctx.progress(f"people frames {frames.start}-{frames.stop - 1}", i + 1, len(frames))
                crop_heatmaps[local], crop_rois[local], keypoints2d[local] = block_heatmaps, block_rois, block
                mark_done(ctx.round, "evidence", ctx.plan.num_chunks, chunk)
                done[chunk] = True
                ctx.progress("evidence", n + 1, len(todo))


def expected_people(ctx: RoundContext, views: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The 3D people of one frame's stored 2D people (C, K, J, 3): per view, their projections into
    it (P, J, 2) and whether each had one of its 2D people (P,) bool."""
    found = associate_stored_frame(ctx, views)
    if not found:
        return [np.zeros((0, views.shape[2], 2)) for _ in views], [np.zeros(0, bool) for _ in views]
    joints3d = np.stack([person.joints for person in found])  # (P, J, 3)
    pixels, depth = ctx.session.rig.project_with_depth(np.nan_to_num(joints3d))
    visible = (depth > 0) & np.isfinite(joints3d).all(-1)[None]
    seen = np.array([[view in person.members for person in found] for view in range(len(views))], bool)
    return list(np.where(visible[..., None], pixels, np.nan)), list(seen)


EVIDENCE = VideoPeople()
