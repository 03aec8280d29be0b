"""`StoreError`: a store that cannot be used as asked (another version, another session, missing
arrays). The base of the store's other errors (`reads.ChunkError`, `lock.StoreLockedError`)."""

from __future__ import annotations

from storage_schemas.errors import HarvestError

__all__ = ["StoreError"]


class StoreError(HarvestError):
    """A store that cannot be used as asked: another version, another session, missing arrays."""
