"""How a round's identities were made, as the store keeps it: the `lineage` attribute of the
round's `persons` table (docs/formats.md, Store layout), written by the persons stage from the
identity model's Lineage (harvest_tasks/identity) and checked, with the table, before anything is
read from a finished round: a table or lineage that is not what the persons stage writes is a
one-line StoreError naming it, before any product is written."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.schema import PERSON_COLUMNS

LINEAGE_ATTRIBUTE = "lineage"


class _Strict(BaseModel):
    # strict: a number written as text, or a float where a frame or index belongs, is damage
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class StoredTracklet(_Strict):
    first_frame: int  # session frames, as the persons table's
    last_frame: int
    identity: int  # -1: in no identity (a tentative birth nobody confirmed)


class StoredLink(_Strict):
    """Tracklet `before`'s person is tracklet `after`'s (indices into the tracklets)."""

    before: int
    after: int
    gap: int  # frames from before's last frame to after's first (<= 0: frames shared)
    motion: float
    absence: float
    signature: float
    cost: float


class StoredLineage(_Strict):
    tracklets: list[StoredTracklet]  # in order of their start
    identities: list[list[int]]  # by id: its tracklets in time order
    links: list[StoredLink]
    doubles_merged: int
    ambiguity_ends: int
    speed_vetoes: int


def lineage_attribute(lineage, first_frame: int) -> dict[str, Any]:
    """The JSON of an identity model's Lineage (identities.Lineage, frames of the persons stage's
    frames from 0) with its frames made session frames (`first_frame` + frame)."""
    stored = StoredLineage(
        tracklets=[StoredTracklet(first_frame=first_frame + t.start, last_frame=first_frame + t.last,
                                       identity=int(t.identity)) for t in lineage.tracklets],
        identities=[[int(i) for i in path] for path in lineage.identities],
        links=[StoredLink(before=int(k.before), after=int(k.after), gap=int(k.gap), motion=float(k.motion),
                               absence=float(k.absence), signature=float(k.signature), cost=float(k.cost))
                    for k in lineage.links],
        doubles_merged=int(lineage.doubles_merged), ambiguity_ends=int(lineage.ambiguity_ends),
        speed_vetoes=int(lineage.speed_vetoes))
    return stored.model_dump(mode="json")


def check_persons_table(table: np.ndarray, num_persons: int, name: str) -> None:
    """A persons table (`name` in messages) as the persons stage writes it: (P, columns), P the
    round's person axis, its ids 0..P-1 each once (in any order along the axis)."""
    if table.ndim != 2 or table.shape != (num_persons, len(PERSON_COLUMNS)):
        raise StoreError(f"{name} has shape {table.shape}, not ({num_persons}, {len(PERSON_COLUMNS)}) "
                         f"(id, first, last and frames of each of the round's {num_persons} persons): "
                         "the store is damaged; run `harvest run` on a new --store")
    ids = np.sort(table[:, 0])
    if not np.array_equal(ids, np.arange(num_persons)):
        # The greedy tracker before the identity model kept the N longest tracks under their own ids.
        raise StoreError(f"{name} has ids {table[:, 0].tolist()}, not 0..{num_persons - 1} each once: "
                         "the store is damaged, or older than the identity model; run `harvest run` on a new --store")


def parse_lineage(value: Any, num_persons: int, name: str) -> StoredLineage:
    """The lineage attribute `value` (`name` in messages) of a round of `num_persons` identities,
    checked: it parses, has an entry per identity, and its tracklets, identities and links agree."""

    def damaged(why: str) -> StoreError:
        return StoreError(f"{name} is damaged ({why}); run `harvest run` on a new --store")

    try:
        lineage = StoredLineage.model_validate(value)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "the lineage"
        raise damaged(f"{where}: {first['msg']}") from None
    tracklets = lineage.tracklets
    if len(lineage.identities) != num_persons:
        raise damaged(f"{len(lineage.identities)} identities for {num_persons} persons")
    for identity, path in enumerate(lineage.identities):
        if not path:
            raise damaged(f"identity {identity} has no tracklet")
        for index in path:
            if not 0 <= index < len(tracklets) or tracklets[index].identity != identity:
                raise damaged(f"identity {identity} names tracklet {index}, not one of its own")
    for index, tracklet in enumerate(tracklets):
        if not -1 <= tracklet.identity < num_persons or tracklet.first_frame > tracklet.last_frame:
            raise damaged(f"tracklet {index}")
        if tracklet.identity >= 0 and index not in lineage.identities[tracklet.identity]:
            raise damaged(f"tracklet {index} is not among identity {tracklet.identity}'s")
    for link in lineage.links:
        if not (0 <= link.before < len(tracklets) and 0 <= link.after < len(tracklets)) \
                or tracklets[link.before].identity != tracklets[link.after].identity \
                or tracklets[link.before].identity < 0:
            raise damaged(f"link {link.before} -> {link.after} joins no identity's tracklets")
    return lineage
