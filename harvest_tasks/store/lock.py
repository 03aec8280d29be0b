"""One writer per session store: `SessionLock`, a lock object beside the session's zarr group
(`<store>/<session_id>.lock`), and `StoreLockedError` when another live run holds it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import fsspec

from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.uris import session_file_uri, storage_options

__all__ = ["StoreLockedError", "SessionLock"]


class StoreLockedError(StoreError):
    """Another live run holds the session's lock."""


def _lock_holder_alive(holder: dict[str, Any], stale_after_s: float) -> bool:
    import socket
    import time

    if holder.get("host") == socket.gethostname():
        try:
            os.kill(int(holder["pid"]), 0)
        except ProcessLookupError:
            return False  # killed (even by SIGKILL): the lock is stale
        except PermissionError:
            return True
        return True
    return time.time() - float(holder.get("time", 0)) < stale_after_s


class SessionLock:
    """One writer per session store: a lock object beside the session's zarr group.

    Created with an exclusive create where the filesystem has one (local disk, memory). A lock
    left by a run that died (its process is gone on this host, or it is older than
    `stale_after_s` elsewhere) is taken over, so a killed run never blocks its own resume.
    """

    def __init__(self, store_uri: str | Path, session_id: str, stale_after_s: float = 3600.0) -> None:
        uri = session_file_uri(store_uri, session_id, ".lock")
        self.fs, self.path = fsspec.core.url_to_fs(uri, **storage_options(uri))
        self.stale_after_s = stale_after_s
        self.token: str | None = None

    def _read(self) -> dict[str, Any] | None:
        import json

        try:
            with self.fs.open(self.path, "rb") as f:
                return json.loads(f.read() or b"{}")
        except FileNotFoundError:
            return None
        except ValueError:
            return {}

    def acquire(self) -> None:
        import json
        import socket
        import time
        import uuid

        token = uuid.uuid4().hex
        record = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "time": time.time(), "token": token}).encode()
        self.fs.makedirs(self.fs._parent(self.path), exist_ok=True)
        for _ in range(2):
            try:
                with self.fs.open(self.path, "xb") as f:
                    f.write(record)
                self.token = token
                return
            except FileExistsError:
                holder = self._read()
                if holder and _lock_holder_alive(holder, self.stale_after_s):
                    raise StoreLockedError(
                        f"session store is being written by another run (pid {holder.get('pid')} on {holder.get('host')}); "
                        f"wait for it, or delete {self.path} if that run is gone"
                    ) from None
                self.fs.rm(self.path)
            except (NotImplementedError, ValueError):
                # No exclusive create on this filesystem (object stores): last writer wins, so
                # rely on the deployment's per-session concurrency limit there.
                with self.fs.open(self.path, "wb") as f:
                    f.write(record)
                self.token = token
                return
        raise StoreLockedError(f"could not take the session lock {self.path}")

    def release(self) -> None:
        holder = self._read()
        if self.token and holder and holder.get("token") == self.token:
            self.fs.rm(self.path)
        self.token = None

    def __enter__(self) -> "SessionLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
