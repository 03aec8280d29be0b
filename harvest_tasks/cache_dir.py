"""The folder Harvest keeps what it fetches and derives for every run: models, demo data, video
frame indices, personalised checkpoints, the claims of running harvests. $HARVEST_CACHE, default
~/.cache/harvest. A module of its own so that a process reads it at start without loading the
model packages (and torch with them)."""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "HARVEST_CACHE"


def cache_root(cache_dir: str | os.PathLike | None = None, create: bool = True) -> Path:
    """`cache_dir`, or $HARVEST_CACHE, or ~/.cache/harvest; created unless `create` is False."""
    if cache_dir is None:
        cache_dir = os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "harvest"
    root = Path(cache_dir).expanduser()
    if create:
        root.mkdir(parents=True, exist_ok=True)
    return root
