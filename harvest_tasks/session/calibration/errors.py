"""The one error every calibration reader raises."""

from __future__ import annotations

from storage_schemas.errors import HarvestError


class CalibrationError(HarvestError):
    """A calibration file that cannot be used as it is. The message is one line naming the file,
    and where it applies the camera and the field."""
