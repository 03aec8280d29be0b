"""The session manifest: `session.toml`, or inferred from the session directory."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from harvest_tasks.errors import HarvestError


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
        """'A:B', 'A:' or ':B' as on the command line."""
        if ":" not in text:
            raise HarvestError(f"--frames must look like A:B, got {text!r}")
        a, b = text.split(":", 1)
        try:
            return cls(start=int(a) if a else 0, stop=int(b) if b else None)
        except ValueError as err:
            raise HarvestError(f"--frames {text!r}: {err}") from None


class SessionManifest(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    session_id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9._-]+$")
    fps: float | None = Field(None, gt=0)
    frames: FrameRange = FrameRange()
    calibration: str = Field(description="calibration file or directory, relative to the session")
    videos: dict[str, str] = Field(default_factory=dict, description="camera name -> video path or image folder")
    heatmaps: str | None = Field(None, description="precomputed heatmaps.zarr, relative to the session")
    groundtruth: str | None = None
    skeleton: str = "coco17"
    subject: str | None = None
    cameras: list[str] | None = Field(
        None, min_length=1,
        description="harvest only these calibrated cameras, in this order (None: all of the calibration's)")
