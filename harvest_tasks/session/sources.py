"""Session directories under a root URI (local or any fsspec URL such as s3://): listing with a
cheap change digest, and a local copy to process remote sessions from."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import fsspec
from pydantic import BaseModel

from storage_schemas.errors import HarvestError
from harvest_tasks.store.uris import local_path, storage_options

# A directory is a session when it holds one of these (docs/formats.md, Session directory).
SESSION_MARKERS = ("session.toml", "calibration.toml", "cameras.json", "intri.yml", "calibration")


class SessionEntry(BaseModel):
    session_id: str
    uri: str
    digest: str  # changes when any file of the session changes (size, mtime or ETag)


def _filesystem(uri: str):
    return fsspec.core.url_to_fs(uri, **storage_options(uri))


def _file_signature(info: dict) -> str:
    # Object stores give a content hash (ETag); local files their size and modification time.
    tag = info.get("ETag") or info.get("etag") or info.get("mtime") or info.get("LastModified") or ""
    return f"{info.get('size')}:{tag}"


def list_sessions(root: str) -> list[SessionEntry]:
    """Every session directory directly under `root`, sorted by name."""
    fs, path = _filesystem(root)
    if not fs.exists(path):
        raise HarvestError(f"sessions root {root} does not exist")
    entries = []
    for child in sorted(fs.ls(path, detail=True), key=lambda info: info["name"]):
        if child["type"] != "directory":
            continue
        names = {Path(p).name for p in fs.ls(child["name"], detail=False)}
        if not names & set(SESSION_MARKERS) and not any(n.endswith(".qca.txt") for n in names):
            continue
        digest = hashlib.sha256()
        for file_path, info in sorted(fs.find(child["name"], detail=True).items()):
            digest.update(f"{os.path.relpath(file_path, child['name'])}|{_file_signature(info)}\n".encode())
        prefix = root.split("://", 1)[0] + "://" if "://" in root else ""
        entries.append(SessionEntry(session_id=Path(child["name"]).name, uri=prefix + child["name"],
                                    digest=digest.hexdigest()[:16]))
    return entries


def materialize_session(entry: SessionEntry, cache_dir: str | os.PathLike | None = None) -> Path:
    """A local directory with the session's files: the directory itself when local, else a copy
    under the cache (HARVEST_CACHE/sessions/<id>/<digest>), downloaded once per digest."""
    fs, path = _filesystem(entry.uri)
    if local_path(entry.uri) is not None:
        return Path(path)
    cache = Path(cache_dir or os.environ.get("HARVEST_CACHE", Path.home() / ".cache" / "harvest"))
    target = cache / "sessions" / entry.session_id / entry.digest
    complete = target / ".complete"
    if not complete.exists():
        partial = target.with_name(target.name + ".partial")
        fs.get(path.rstrip("/") + "/", str(partial), recursive=True)
        partial.rename(target)
        complete.touch()
    return target
