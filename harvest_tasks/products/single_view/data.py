"""Training samples for the single-view 3D ConvNet from harvested rounds: each view of each present
person in each frame is a crop (the 2D model's crop of that person, rebuilt from its stored ROI)
with targets x, y = the person's harvested 3D joints projected into the crop, z = their
camera-frame depth minus the root's (mid-hip); each joint counts with its selection weight (the
soft cut around the selected fraction, docs/method.md, Selection; weight 0: not a target)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.crops import crop_affine
from harvest_tasks.products.personalize.crops import read_context_crops
from harvest_tasks.products.personalize.targets import every_person_rois, person_rows
from harvest_tasks.session.loading import Session, SessionError
from harvest_tasks.products.rounds import finished_round_group
from harvest_tasks.selection.rules import CUT_WEIGHT
from harvest_tasks.store.reads import read_array

__all__ = ["SingleViewSet", "root_indices", "camera_targets", "single_view_samples", "latest_round"]


@dataclass
class SingleViewSet:
    """contexts (N, Sc, Sc, 3) uint8 RGB centred on each crop; xyz (N, J, 3): x, y crop pixel
    indices, z relative depth in world units; weight (N, J) float32 in [0, 1], each joint's factor
    in the loss (a bool mask is taken as weights 0 and 1); frames (N,), cameras (N,), sessions (N,)
    and persons (N,) (the person's track id in its round; 0 when not given) where from."""

    contexts: np.ndarray
    xyz: np.ndarray
    weight: np.ndarray
    frames: np.ndarray
    cameras: np.ndarray
    sessions: np.ndarray
    input_size: int
    joint_names: tuple[str, ...]
    persons: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.weight = np.asarray(self.weight, np.float32)
        if self.persons is None:
            self.persons = np.zeros(len(self.contexts), np.int64)

    @property
    def mask(self) -> np.ndarray:
        """(N, J) bool: the joints that are targets at all (weight > 0)."""
        return self.weight > 0

    @property
    def scored(self) -> np.ndarray:
        """(N, J) bool: the joints the figures are measured on, the selection's own cut (weight >=
        CUT_WEIGHT, `selected`): the same joints whatever `selection.soft_band`, so that figures of
        two bands compare the training and not the joints counted."""
        return self.weight >= CUT_WEIGHT

    def __len__(self) -> int:
        return len(self.contexts)

    def subset(self, index: np.ndarray) -> "SingleViewSet":
        return SingleViewSet(self.contexts[index], self.xyz[index], self.weight[index], self.frames[index],
                             self.cameras[index], self.sessions[index], self.input_size, self.joint_names,
                             self.persons[index])

    @staticmethod
    def concatenate(parts: Sequence["SingleViewSet"]) -> "SingleViewSet":
        first = parts[0]
        if any(p.joint_names != first.joint_names or p.contexts.shape[1:] != first.contexts.shape[1:] for p in parts):
            raise HarvestError("sessions with different skeletons or crop sizes cannot be trained together")
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return SingleViewSet(cat("contexts"), cat("xyz"), cat("weight"), cat("frames"), cat("cameras"), cat("sessions"),
                             first.input_size, first.joint_names, cat("persons"))


def root_indices(joint_names: Sequence[str], root_joints: Sequence[str] = ("left_hip", "right_hip")) -> list[int]:
    missing = [j for j in root_joints if j not in joint_names]
    if missing:
        raise HarvestError(f"the skeleton has no root joints {missing} (the root is the mean of {list(root_joints)})")
    return [list(joint_names).index(j) for j in root_joints]


def camera_targets(session: Session, mean: np.ndarray, rois: np.ndarray, input_size: int, heatmap_size: int,
                   heatmap_offset: float, root: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """World joints (F, J, 3) -> per view (F, C, J, 3): crop pixel x, y and depth relative to the root
    in that camera's frame; finite (F, C, J): in front of the camera, inside the crop, root known."""
    num_frames, num_joints = mean.shape[:2]
    out = np.full((num_frames, len(session.camera_names), num_joints, 3), np.nan)
    finite = np.isfinite(mean).all(-1)
    safe = np.nan_to_num(mean)
    affines = crop_affine(rois, input_size, heatmap_size, heatmap_offset)
    for c, name in enumerate(session.camera_names):
        camera = session.rig[name]
        in_camera = camera.to_camera(safe)  # (F, J, 3)
        pixels = camera.project(safe)
        xy = apply_affine(affines[:, c, None], pixels)
        z = in_camera[..., 2] - in_camera[:, root, 2].mean(-1, keepdims=True)
        out[:, c, :, :2], out[:, c, :, 2] = xy, z
        ok = finite & finite[:, root].all(-1, keepdims=True) & (in_camera[..., 2] > 0)
        ok &= (xy >= -0.5).all(-1) & (xy <= input_size - 0.5).all(-1)
        out[:, c][~ok] = np.nan
    return out, np.isfinite(out).all(-1)


def latest_round(store_uri: str, session_id: str) -> int:
    """The highest round of a session whose PS and selection have finished."""
    from harvest_tasks.store.layout import open_session

    group = open_session(store_uri, session_id, mode="r")
    rounds = sorted((int(name.split("-", 1)[1]) for name in group.group_keys() if name.startswith("round-")), reverse=True)
    for k in rounds:
        try:
            finished_round_group(store_uri, session_id, k)
            return k
        except ValueError:
            continue
    raise SessionError(f"session {session_id} has no finished round in {store_uri}; run `harvest run` first")


def single_view_samples(session: Session, store_uri: str, round_index: int | None = None,
                        frames: np.ndarray | None = None, input_size: int = 256, context: float = 1.5,
                        session_index: int = 0, progress: Callable[[int, int], None] | None = None) -> SingleViewSet:
    """Samples of a session's harvested round (default: the latest finished) on store-local `frames`
    (default all), every present person's views in its own crops (one row per frame and person,
    `person_rows`), each joint weighed by its stored selection weight; views without any joint of
    weight > 0 are left out."""
    if session.inputs != "video":
        raise SessionError(f"session {session.session_id} has {session.inputs} but no videos: the single-view network "
                           "trains on the video frames, so it needs videos/<camera>.mp4")
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video.opening import open_frames

    k = latest_round(store_uri, session.session_id) if round_index is None else round_index
    group = finished_round_group(store_uri, session.session_id, k)
    num_frames = group["mean"].shape[0]
    frames = np.arange(num_frames) if frames is None else np.asarray(frames, np.int64)
    spec = group.attrs.get("heatmap_model", "blazepose-full")
    geometry = load_heatmap_model(spec, "cpu")  # the crop geometry the round's ROIs were made with
    rows, persons = person_rows(group, frames)
    track_ids = np.asarray(read_array(group["persons"])[:, 0], np.int64) if "persons" in group \
        else np.arange(group["mean"].shape[1])
    mean = np.asarray(read_array(group["mean"], frames), np.float64)[rows, persons]
    selection_weight = np.asarray(read_array(group["selection_weight"], frames), np.float32)[rows, persons]
    rois = every_person_rois(group, frames)[rows, persons]
    names = session.skeleton.joint_names
    xyz, ok = camera_targets(session, mean, rois, geometry.input_size, geometry.heatmap_size,
                             geometry.heatmap_offset, root_indices(names))
    weight = np.where(ok, selection_weight[:, None], 0.0).astype(np.float32)
    affines = crop_affine(rois, input_size, geometry.heatmap_size, geometry.heatmap_offset) \
        if input_size == geometry.input_size else None
    if affines is None:
        raise HarvestError(f"input_size {input_size} differs from the round's crops ({geometry.input_size})")
    row_frames = int(group.attrs.get("frame_start", session.frames.start)) + frames[rows]  # session frames
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    try:
        contexts = read_context_crops(sources, row_frames, affines, input_size, context, progress=progress)
    finally:
        for s in sources:
            s.close()
    num_cameras = len(session.camera_names)
    keep = (weight > 0).reshape(-1, len(names)).any(-1)
    flat = lambda a: a.reshape(-1, *a.shape[2:])[keep]  # noqa: E731
    return SingleViewSet(
        contexts=flat(contexts), xyz=flat(np.nan_to_num(xyz)), weight=flat(weight),
        frames=np.repeat(row_frames, num_cameras)[keep], cameras=np.tile(np.arange(num_cameras), len(rows))[keep],
        sessions=np.full(int(keep.sum()), session_index), input_size=input_size, joint_names=tuple(names),
        persons=np.repeat(track_ids[persons], num_cameras)[keep])
