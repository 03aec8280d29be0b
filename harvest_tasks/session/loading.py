"""A recorded session on disk: its manifest (session.toml or inferred), rig, frames and inputs.

Everything a run needs is checked here, before any output is written, so bad input fails with one
line naming the problem and leaves the store untouched.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import zarr
from pydantic import ValidationError

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import CameraGroup
from storage_schemas.file_names import check_name
from harvest_tasks.session.calibration import CalibrationError, find_calibration, load_calibration
from storage_schemas.manifest import FrameRange, SessionManifest
from storage_schemas.skeleton import Skeleton, load_skeleton

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
# Detections kept per view of a multi-person video beyond `persons`: bystanders and false detections
# must not crowd out the people to find (the association drops what no other view confirms).
VIDEO_EXTRA_DETECTIONS = 2
# People looked for per view of a video or bottom-up heatmaps session that leaves `persons` unset
# (everyone found): with VIDEO_EXTRA_DETECTIONS, the 2D people kept per view.
DEFAULT_PERSONS = 4


class SessionError(HarvestError):
    """A session that cannot be processed as it is; the message names the file and the problem."""


def _find_videos(root: Path) -> dict[str, str]:
    videos: dict[str, str] = {}
    if (root / "videos").is_dir():
        for p in sorted((root / "videos").iterdir()):
            if p.suffix.lower() in VIDEO_SUFFIXES:
                videos[p.stem] = str(p.relative_to(root))
    if (root / "images").is_dir():
        for p in sorted((root / "images").iterdir()):
            if p.is_dir():
                videos.setdefault(p.name, str(p.relative_to(root)))
    return videos


def infer_manifest(root: Path) -> SessionManifest:
    """session.toml where present (missing fields inferred), else everything from the directory."""
    data: dict = {}
    if (root / "session.toml").exists():
        try:
            with open(root / "session.toml", "rb") as f:
                data = tomllib.load(f)
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:  # text that is not UTF-8 is not TOML either
            raise SessionError(f"{root / 'session.toml'} is not valid TOML: {err}") from None
    data.setdefault("session_id", root.resolve().name)  # resolved: `harvest run .` is named after the folder
    if "calibration" not in data:
        try:
            data["calibration"] = str(find_calibration(root).relative_to(root))
        except CalibrationError as err:
            raise SessionError(str(err)) from None
    if not data.get("videos"):
        data["videos"] = _find_videos(root)
    if "heatmaps" not in data and (root / "heatmaps.zarr").exists():
        data["heatmaps"] = "heatmaps.zarr"
    if "keypoints" not in data and "heatmaps" not in data and not data["videos"] and (root / "pose").is_dir():
        data["keypoints"] = "pose"  # a Pose2Sim project without videos: its 2D keypoints
    if "groundtruth" not in data and (root / "groundtruth.npz").exists():
        data["groundtruth"] = "groundtruth.npz"
    try:
        return SessionManifest.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        message = first["msg"].removeprefix("Value error, ")
        raise SessionError(f"{root / 'session.toml'}: field {'.'.join(map(str, first['loc']))}: {message}") from None


def file_digest(path: Path, digest: "hashlib._Hash | None" = None) -> "hashlib._Hash":
    """sha256 over a file, or over every file under a directory in sorted order (names included)."""
    digest = digest or hashlib.sha256()
    paths = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in paths:
        digest.update(str(p.relative_to(path.parent)).encode())
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest


@dataclass
class Session:
    root: Path
    manifest: SessionManifest
    rig: CameraGroup
    skeleton: Skeleton

    @property
    def session_id(self) -> str:
        return self.manifest.session_id

    @property
    def camera_names(self) -> list[str]:
        return self.rig.names

    @cached_property
    def external_heatmaps(self) -> zarr.Group | None:
        if self.manifest.heatmaps is None:
            return None
        return zarr.open_group(str(self.root / self.manifest.heatmaps), mode="r")

    @property
    def inputs(self) -> str:
        """What the session brings: "heatmaps" (its own heatmaps.zarr), "keypoints" (2D keypoint
        JSON, several people per view) or "video" (the 2D model runs on the videos)."""
        if self.manifest.heatmaps is not None:
            return "heatmaps"
        return "keypoints" if self.manifest.keypoints is not None else "video"

    @cached_property
    def evidence(self) -> str:
        """The kind of 2D evidence the session's rounds hold, decided here once (harvest_tasks/evidence,
        one adapter per kind; docs/architecture.md, Evidence): "keypoints" (every view's 2D people);
        "full-frame" (its own full-frame heatmaps, every person's peaks in one map, as bottom-up models
        give them); "video-people" (a video of several people: one crop per 2D person); "subject"
        (one subject's crops: its own crop heatmaps, or the 2D model on a video with `persons = 1`,
        or full-frame heatmaps with `persons = 1`, whose single peaks follow one subject)."""
        if self.inputs == "keypoints":
            return "keypoints"
        if self.manifest.persons == 1:
            return "subject"
        if self.inputs == "video":
            return "video-people"
        return "full-frame" if self.full_frame_heatmaps else "subject"

    @cached_property
    def full_frame_heatmaps(self) -> bool:
        """Whether the session's own heatmaps are full-frame, as bottom-up models give them (one map
        holds every person's peaks): the first frame's ROI of every camera maps its whole image into
        the heatmap (letterboxed). Crop heatmaps map a part of the image only."""
        if self.inputs != "heatmaps":
            return False
        source = self.external_heatmaps
        rois = np.asarray(source["rois"][0], np.float64)[self.external_camera_map]  # (C, 2, 3)
        height, width = source["heatmaps"].shape[-2:]
        for camera, roi in zip(self.rig, rois):
            x, y = camera.size
            corners = roi @ np.array([[-0.5, -0.5, 1], [x - 0.5, -0.5, 1], [-0.5, y - 0.5, 1], [x - 0.5, y - 0.5, 1]]).T
            if not (np.isfinite(corners).all() and (corners[0] >= -1).all() and (corners[0] <= width).all()
                    and (corners[1] >= -1).all() and (corners[1] <= height).all()):
                return False
        return True

    @property
    def max_view_people(self) -> int:
        """The most 2D people one view of one frame can hold in the store (keypoints2d's K)."""
        if self.inputs == "keypoints":
            return int(self.keypoints.shape[2])
        return int(self.manifest.persons or DEFAULT_PERSONS) + VIDEO_EXTRA_DETECTIONS

    @cached_property
    def keypoints(self) -> np.ndarray:
        """(F, C, K, J, 3) float32: every recorded frame's 2D people per camera (K the most people in
        one view), x, y image px and confidence of the skeleton's joints, NaN past a view's people."""
        from harvest_tasks.session.keypoints import layout_index, read_pose_folders

        folder = self.root / self.manifest.keypoints
        try:
            tracks = read_pose_folders(folder, self.camera_names, self.manifest.keypoint_layout)
            index = layout_index(next(iter(tracks.values())).layout, self.skeleton.joint_names)
        except HarvestError as err:
            raise SessionError(str(err)) from None
        most = max(track.keypoints.shape[1] for track in tracks.values())
        frames = len(next(iter(tracks.values())).frame_numbers)
        keypoints = np.full((frames, len(tracks), most, len(index), 3), np.nan, np.float32)
        for c, track in enumerate(tracks.values()):
            keypoints[:, c, : track.keypoints.shape[1]] = track.keypoints[:, :, index]
        return keypoints

    @cached_property
    def external_joint_map(self) -> list[int]:
        """For each skeleton joint, its channel in the external heatmaps (matched by name)."""
        names = list(self.external_heatmaps.attrs["joint_names"])
        missing = [j for j in self.skeleton.joint_names if j not in names]
        if missing:
            raise SessionError(f"{self.manifest.heatmaps}: no heatmaps for skeleton joints {missing}")
        return [names.index(j) for j in self.skeleton.joint_names]

    @cached_property
    def external_camera_map(self) -> list[int]:
        names = list(self.external_heatmaps.attrs["camera_names"])
        return [names.index(c) for c in self.camera_names]

    @cached_property
    def recorded_frames(self) -> int:
        """Frames available in the inputs (the shortest camera decides)."""
        if self.external_heatmaps is not None:
            return int(self.external_heatmaps["heatmaps"].shape[0])
        if self.inputs == "keypoints":
            return int(self.keypoints.shape[0])
        from harvest_tasks.heatmaps.video.frame_source import VideoError
        from harvest_tasks.heatmaps.video.opening import common_frame_count

        try:
            return common_frame_count({c: self.root / self.manifest.videos[c] for c in self.camera_names})
        except VideoError as err:
            raise SessionError(str(err)) from None

    @cached_property
    def frames(self) -> FrameRange:
        stop = self.manifest.frames.stop or self.recorded_frames
        if stop > self.recorded_frames:
            raise SessionError(f"session {self.session_id}: frame range ends at {stop}, the recordings have {self.recorded_frames}")
        return FrameRange(start=self.manifest.frames.start, stop=stop)

    def input_digest(self) -> str:
        """Content hash of everything the harvest reads: calibration, heatmaps or videos, manifest."""
        # an unset `cameras` stays out, so stores harvested before the field existed keep their keys
        optional = ("cameras", "keypoints", "keypoint_layout", "persons")
        exclude = {name for name in optional if getattr(self.manifest, name) is None}
        digest = hashlib.sha256(self.manifest.model_dump_json(exclude=exclude).encode())
        file_digest(self.root / self.manifest.calibration, digest)
        if self.manifest.heatmaps is not None:
            file_digest(self.root / self.manifest.heatmaps, digest)
        elif self.manifest.keypoints is not None:
            file_digest(self.root / self.manifest.keypoints, digest)
        else:
            for camera in self.camera_names:
                file_digest(self.root / self.manifest.videos[camera], digest)
        return digest.hexdigest()[:16]


def check_real_dtype(array: zarr.Array, name: str, where: str) -> None:
    """Refuse an input array that does not hold real numbers (complex, text, records): scores and
    affines are compared and thresholded, which has no meaning for them."""
    dtype = np.dtype(array.dtype)
    if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
        raise SessionError(f"{where}: array {name} has dtype {dtype}, expected real numbers (float16, float32, "
                           "float64 or integers)")


def _check_external_heatmaps(session: Session) -> None:
    group = session.external_heatmaps
    where = session.manifest.heatmaps
    for name in ("heatmaps", "rois"):
        if name not in group:
            raise SessionError(f"{where}: missing array {name!r} (expected heatmaps[f, c, j, v, u] and rois[f, c, 2, 3])")
    for attr in ("joint_names", "camera_names"):
        if attr not in group.attrs:
            raise SessionError(f"{where}: missing group attribute {attr!r}")
    cameras = list(group.attrs["camera_names"])
    for kind, attr in (("camera", "camera_names"), ("joint", "joint_names")):
        for name in group.attrs[attr]:
            check_name(kind, name, f"{where}: attribute {attr}", error=SessionError)
    missing = [c for c in session.camera_names if c not in cameras]
    if missing:
        raise SessionError(f"{where}: cameras {cameras} do not match the calibration's {session.camera_names} "
                           f"(no heatmaps for {missing})")
    _refuse_uncalibrated(session, cameras, f"{where} has heatmaps")
    heatmaps, rois = group["heatmaps"], group["rois"]
    check_real_dtype(heatmaps, "heatmaps", where)
    check_real_dtype(rois, "rois", where)
    if heatmaps.ndim != 5 or heatmaps.shape[1] != len(cameras) or heatmaps.shape[2] != len(group.attrs["joint_names"]):
        raise SessionError(f"{where}: heatmaps shape {heatmaps.shape} does not match (frames, {len(cameras)} cameras, "
                           f"{len(group.attrs['joint_names'])} joints, height, width)")
    if tuple(rois.shape) != (heatmaps.shape[0], heatmaps.shape[1], 2, 3):
        raise SessionError(f"{where}: rois shape {rois.shape}, expected {(heatmaps.shape[0], heatmaps.shape[1], 2, 3)}")
    session.external_joint_map  # raises on joints missing by name


def _refuse_uncalibrated(session: Session, recorded: list[str], what: str) -> None:
    """Recordings (videos, image folders or heatmaps) of cameras the calibration does not have are
    an error, not silently left out (a misnamed camera would lose a view), unless session.toml's
    `cameras` lists the cameras to harvest: the others are then left out on purpose."""
    if session.manifest.cameras is not None:
        return
    extra = [c for c in recorded if c not in session.camera_names]
    if extra:
        raise SessionError(f"{what} for cameras {extra} the calibration does not have (calibrated: "
                           f"{session.camera_names}); rename them, or list the cameras to harvest in "
                           "session.toml's `cameras`")


def load_session(path: str | Path, frames: FrameRange | None = None) -> Session:
    root = Path(path)
    if not root.is_dir():
        raise SessionError(f"session directory {root} does not exist")
    manifest = infer_manifest(root)
    if frames is not None:
        manifest = manifest.model_copy(update={"frames": frames})
    calibration = root / manifest.calibration
    try:
        rig = load_calibration(calibration)
    except CalibrationError as err:
        raise SessionError(str(err)) from None
    except FileNotFoundError:
        raise SessionError(f"session {root}: calibration {manifest.calibration} does not exist") from None
    if manifest.cameras is not None:
        unknown = [c for c in manifest.cameras if c not in rig.names]
        if unknown or len(set(manifest.cameras)) != len(manifest.cameras):
            raise SessionError(f"session {root}: cameras {manifest.cameras} must be distinct calibrated cameras "
                               f"(calibrated: {rig.names}" + (f"; unknown: {unknown})" if unknown else ")"))
        rig = rig.subset(manifest.cameras)
    try:
        skeleton = load_skeleton(manifest.skeleton)
    except (FileNotFoundError, ValueError) as err:
        raise SessionError(f"session {root}: {err}") from None
    session = Session(root=root, manifest=manifest, rig=rig, skeleton=skeleton)
    if manifest.heatmaps is not None:
        if not (root / manifest.heatmaps).exists():
            raise SessionError(f"session {root}: heatmaps {manifest.heatmaps} does not exist")
        _check_external_heatmaps(session)
    elif manifest.keypoints is not None:
        if not (root / manifest.keypoints).is_dir():
            raise SessionError(f"session {root}: keypoint folder {manifest.keypoints} does not exist")
        session.keypoints  # every file parsed and checked before anything is written
    else:
        missing = [c for c in rig.names if c not in manifest.videos]
        if missing:
            raise SessionError(f"session {root}: no video for calibrated cameras {missing} (found {sorted(manifest.videos)})")
        _refuse_uncalibrated(session, list(manifest.videos), f"session {root} has videos")
    session.frames  # validates the frame range against the recordings
    session.evidence  # the kind of evidence, decided once: every stage and product asks its adapter
    return session
