"""What every export shares: reading a finished round, writing files and folders atomically (and
refusing to replace a folder that is not the export's own), and projecting the harvested means
into the views."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.session.loading import Session, SessionError
from harvest_tasks.store.atomic import atomic_file  # noqa: F401  (re-exported for the exports)
from harvest_tasks.store.uris import local_path
from harvest_tasks.products.rounds import RoundData


class ExportError(HarvestError):
    """An export that cannot be made as asked (a heatmap-only session for images, a URI target, ...)."""


def local_target(out: str | os.PathLike, what: str) -> Path:
    path = local_path(out)
    if path is None:
        raise ExportError(f"{what} export writes to a local path, got {str(out)!r}")
    return path


def plain_file(path: Path) -> bool:
    return path.is_file() and not path.is_symlink()


def plain_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink()


def check_replaceable(out: Path, what: str, previous_export: Callable[[Path], bool]) -> None:
    """Refuse an `out` folder that an export may not replace: replacing deletes everything in it, so
    only a new path, an empty folder, or a previous export holding nothing but its own files
    (`previous_export`) will do; never a folder of the user's (`--out ~`), nor a link to one."""
    if out.is_symlink():
        raise ExportError(f"{out} is a symbolic link: give a new folder or a previous {what} export itself")
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not out.is_dir() or not previous_export(out):
        raise ExportError(f"{out} exists and is not a Harvest {what} export (or holds files it did not write): "
                          "choose a new folder")


@contextlib.contextmanager
def atomic_dir(out: Path, check: Callable[[Path], None]) -> Iterator[Path]:
    """A temporary folder beside `out`, swapped in for `out` when the block ends without an error
    (an existing `out` is replaced whole; readers never see a half-written folder). `check(out)`
    runs again just before the swap: what was added to `out` during the export is not deleted."""
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        yield temporary
        check(out)
        os.chmod(temporary, 0o755)
        if out.exists() or out.is_symlink():
            old = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(out, old)
            os.replace(temporary, out)
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink(missing_ok=True)
        else:
            os.replace(temporary, out)
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)


def check_session(session: Session, data: RoundData) -> None:
    if session.session_id != data.session_id and data.session_id:
        raise SessionError(f"session {session.session_id} does not match the store's session {data.session_id}")
    if list(session.camera_names) != list(data.camera_names):
        raise SessionError(f"session cameras {session.camera_names} do not match the store's {data.camera_names}")


def has_video(session: Session) -> bool:
    return session.manifest.heatmaps is None and all(c in session.manifest.videos for c in session.camera_names)


def project_means(data: RoundData, rig) -> tuple[np.ndarray, np.ndarray]:
    """(C, F, J, 2) image pixels of the harvested means in every view and (C, F, J) a mask of those
    that are finite and in front of the camera."""
    finite = np.isfinite(data.mean).all(-1)
    pixels, depth = rig.project_with_depth(np.where(finite[..., None], data.mean, 0.0))
    valid = finite[None] & (depth > 0) & np.isfinite(pixels).all(-1)
    return pixels, valid
