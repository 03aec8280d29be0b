"""Calibrated image size against the size of the video actually recorded.

A mismatch is a warning, never an error, and the calibration is kept as it is. The common case is
benign: encoders store frames in 16-pixel macroblocks and crop the padding at the right and
bottom (Pose2Sim's demo is calibrated at 1088x1920 and its videos are 1080x1920), and such a crop
leaves every remaining pixel's coordinates unchanged. Where the video was cropped elsewhere or
resampled, adapt the camera explicitly: `Camera.cropped(offset, size)` or `Camera.resized(size)`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from harvest_tasks.geometry.camera import Camera, CameraGroup

logger = logging.getLogger(__name__)

# Encoders pad to multiples of 16 (some of 8): a smaller video within this is codec cropping.
CODEC_PADDING_PX = 16


def check_video_size(camera: Camera, video_size: tuple[int, int]) -> str | None:
    """A one-line warning (also logged) when `video_size` (width, height) differs from the
    calibrated size, else None. The calibration is not changed."""
    width, height = (int(v) for v in video_size)
    calibrated_width, calibrated_height = camera.size
    if (width, height) == (calibrated_width, calibrated_height):
        return None
    message = (f"camera {camera.name!r}: video is {width}x{height} but the calibration is for "
               f"{calibrated_width}x{calibrated_height}; keeping the calibration as is")
    crop_x, crop_y = calibrated_width - width, calibrated_height - height
    if 0 <= crop_x < CODEC_PADDING_PX and 0 <= crop_y < CODEC_PADDING_PX:
        message += " (likely encoder cropping at the right/bottom, which leaves pixel coordinates unchanged)"
        # Nothing for the user to do (Pose2Sim's own demo is like this): logged, not shown.
        logger.info(message)
        return message
    if abs(width * calibrated_height - height * calibrated_width) <= max(width, height):
        message += " (same aspect ratio: if the video was resampled, use Camera.resized)"
    else:
        message += " (if the video was cropped, use Camera.cropped)"
    logger.warning(message)
    return message


def check_video_sizes(group: CameraGroup, video_sizes: Mapping[str, tuple[int, int]]) -> list[str]:
    """`check_video_size` for every camera of `group` found in `video_sizes` (name -> (w, h))."""
    warnings = []
    for camera in group:
        if camera.name in video_sizes:
            warning = check_video_size(camera, video_sizes[camera.name])
            if warning:
                warnings.append(warning)
    return warnings
