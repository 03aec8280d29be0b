"""The kinds of 2D evidence a round holds, one adapter each (docs/architecture.md, Evidence).

A session's kind is decided once, when it loads (`Session.evidence`), and recorded in each round's
`evidence` attribute; the stages and products ask that kind's adapter for the arrays the first
stage writes, the round's people and each person's own views, and never branch on the kind.
Adding a kind is one module with an `EVIDENCE` adapter and its line in `KIND_MODULES`.
"""

from __future__ import annotations

import importlib

import zarr

from harvest_tasks.evidence.base import Evidence, RoundContext
from harvest_tasks.store.errors import StoreError

KIND_MODULES = {
    "subject": "harvest_tasks.evidence.subject",
    "video-people": "harvest_tasks.evidence.video_people",
    "full-frame": "harvest_tasks.evidence.full_frame",
    "keypoints": "harvest_tasks.evidence.keypoints",
}


def evidence_adapter(kind: str) -> Evidence:
    """The adapter of evidence `kind` (a KIND_MODULES name)."""
    if kind not in KIND_MODULES:
        raise StoreError(f"unknown kind of evidence {kind!r}; this Harvest knows {', '.join(KIND_MODULES)}")
    return importlib.import_module(KIND_MODULES[kind]).EVIDENCE


def round_evidence(group: zarr.Group) -> Evidence:
    """The adapter of the evidence a round group records (its `evidence` attribute)."""
    kind = group.attrs.get("evidence")
    if kind is None:
        raise StoreError(f"round {group.path} does not record its kind of evidence (written by an older Harvest): "
                         "run `harvest run` on it again to record it")
    return evidence_adapter(str(kind))


def every_evidence_array() -> frozenset[str]:
    """The arrays the first stage of any kind may write."""
    return frozenset(name for kind in KIND_MODULES for name in evidence_adapter(kind).evidence_names)


__all__ = ["Evidence", "KIND_MODULES", "RoundContext", "evidence_adapter", "every_evidence_array", "round_evidence"]
