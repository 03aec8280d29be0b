"""The session manifest: `session.toml`, or inferred from the session directory."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from storage_schemas.errors import HarvestError
from storage_schemas.file_names import name_problem


class FrameRange(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    start: int = Field(0, ge=0)
    stop: int | None = Field(None, ge=1, description="exclusive; None runs to the end")

    @model_validator(mode="after")
    def _ordered(self) -> "FrameRange":
        if self.stop is not None and self.stop <= self.start:
            raise ValueError(f"frame range stop ({self.stop}) must be after start ({self.start})")
        return self

    @classmethod
    def parse(cls, text: str) -> "FrameRange":
        """'A:B', 'A:' or ':B' as on the command line (B exclusive); a HarvestError says what is wrong."""
        a, sep, b = text.partition(":")
        if not sep:
            raise HarvestError(f"--frames {text}: must look like A:B, A: or :B (frames A to B-1)")
        try:
            start = int(a) if a.strip() else 0
            stop = int(b) if b.strip() else None
        except ValueError:
            raise HarvestError(f"--frames {text}: A and B must be whole numbers") from None
        if start < 0:
            raise HarvestError(f"--frames {text}: start must be 0 or more")
        if stop is not None and stop <= start:
            raise HarvestError(f"--frames {text}: stop must be after start")
        return cls(start=start, stop=stop)


class SessionManifest(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    session_id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9._-]+$")
    fps: float | None = Field(None, gt=0)
    frames: FrameRange = FrameRange()
    calibration: str = Field(description="calibration file or directory, relative to the session")
    videos: dict[str, str] = Field(default_factory=dict, description="camera name -> video path or image folder")
    heatmaps: str | None = Field(None, description="precomputed heatmaps.zarr, relative to the session")
    keypoints: str | None = Field(
        None, description="2D keypoint JSON (OpenPose / Pose2Sim) folder, relative to the session: "
                          "<keypoints>/<camera>/ or <keypoints>/<camera>_json/, one file per frame")
    keypoint_layout: str | None = Field(
        None, description="body_25, body_25b, coco17 or halpe26 (None: told from the number of values)")
    # strict: "2", 2.0 or true in session.toml is a mistake to name, not a count to guess
    persons: int | None = Field(
        None, ge=1, strict=True, description="at most this many identities, the capacity of their linking over "
                                             "the session (None: everyone found)")
    groundtruth: str | None = None
    skeleton: str = "coco17"
    subject: str | None = None
    cameras: list[str] | None = Field(
        None, min_length=1,
        description="harvest only these calibrated cameras, in this order (None: all of the calibration's)")

    @model_validator(mode="after")
    def _one_evidence(self) -> "SessionManifest":
        if self.heatmaps is not None and self.keypoints is not None:
            raise ValueError("give heatmaps or keypoints, not both")
        return self

    @field_validator("session_id")
    @classmethod
    def _session_file_name(cls, session_id: str) -> str:
        return _plain_name("session", session_id)

    @field_validator("videos")
    @classmethod
    def _video_camera_file_names(cls, videos: dict[str, str]) -> dict[str, str]:
        for camera in videos:
            _plain_name("camera", camera)
        return videos

    @field_validator("cameras")
    @classmethod
    def _camera_file_names(cls, cameras: list[str] | None) -> list[str] | None:
        for camera in cameras or []:
            _plain_name("camera", camera)
        return cameras


def _plain_name(kind: str, name: str) -> str:
    """A pydantic field error (ValueError) for a name that is not a plain file name."""
    problem = name_problem(name)
    if problem is not None:
        raise ValueError(f"{kind} name {name!r} {problem} (names become file names)")
    return name
