"""The one reader of a round for the products: one person's small arrays (means, covariances,
selection, peaks, ROIs, limb lengths) read once into a RoundData, with a handle on the group and
the round's evidence adapter for the person's own views frame by frame, every person's
(read_finished_persons), how its identities were made (round_lineage), and the check that a round
has finished, its persons table and lineage whole, before anything is exported or reported from it."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from harvest_tasks.evidence import Evidence, round_evidence
from harvest_tasks.selection.rules import LOG_DET_FLOOR, covariance_uncertainty
from harvest_tasks.store.done import done_flags
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.layout import open_session, round_group
from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE, StoredLineage, check_persons_table, parse_lineage
from harvest_tasks.store.reads import check_readable, read_array
from storage_schemas.configs import PersonsConfig
from storage_schemas.skeleton import Skeleton

# The round's big arrays, a heatmap or a marginal window per joint and frame: too big to decode
# whole before every export.
PER_PIXEL_ARRAYS = ("heatmaps", "crop_heatmaps", "marginals")


@dataclass
class RoundData:
    """One person's small arrays of a round (read once; the store's person axis taken out) and a
    handle on the group for per-frame heatmaps."""

    session_id: str
    round_index: int
    frame_start: int
    joint_names: list[str]
    camera_names: list[str]
    skeleton: Skeleton
    mean: np.ndarray  # (F, J, 3) float64
    cov: np.ndarray  # (F, J, 3, 3) float64
    selected: np.ndarray  # (F, J) bool: the paper's hard cut, for figures and pictures
    selection_weight: np.ndarray  # (F, J) float64 in [0, 1]: what the annotation products carry
    peaks: np.ndarray | None  # (F, C, J, 3): x, y image px, score
    rois: np.ndarray | None  # (F, C, 2, 3) image -> heatmap affine
    limb_lengths: np.ndarray | None  # (J,) limb from each joint's parent
    present: np.ndarray  # (F,) bool: the frames the person is in
    group: zarr.Group | None = None
    evidence: Evidence | None = None  # the round's kind of evidence (its adapter)
    person_index: int = 0  # along the store's person axis
    person_id: int = 0  # the track's id (the persons table)

    @property
    def num_frames(self) -> int:
        return int(self.mean.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.mean.shape[1])

    @property
    def edges(self) -> list[tuple[int, int]]:
        """(parent, child) joint indices of the skeleton tree."""
        return [(int(p), int(c)) for p, c in self.skeleton.edge_indices]

    def log_det_cov(self) -> np.ndarray:
        """(F, J) log det(cov), det clamped at LOG_DET_FLOOR; NaN where the covariance is missing."""
        valid = np.isfinite(self.cov).all(axis=(-1, -2))
        det = covariance_uncertainty(np.where(valid[..., None, None], self.cov, np.eye(3)))
        return np.where(valid, np.log(np.maximum(det, LOG_DET_FLOOR)), np.nan)

    def views(self, frames: np.ndarray, config: PersonsConfig = PersonsConfig()) -> tuple[np.ndarray, np.ndarray]:
        """The person's own views on store-local `frames`, as its PS saw them (the round's adapter's
        `own_views`): heatmaps (F, C, J, H, W) float32 and rois (F, C, 2, 3)."""
        if self.group is None or self.evidence is None:
            raise StoreError(f"round {self.round_index} of {self.session_id} was not read from a store")
        return self.evidence.read_own_views(self.group, frames, self.person_index, config)

    def heatmaps(self, frame: int) -> np.ndarray | None:
        """(C, J, H, W) float32 heatmaps of the person's own views in store frame `frame`, or None
        for a round not read from a store."""
        if self.group is None or self.evidence is None:
            return None
        return self.views(np.array([frame]))[0][0]

    @classmethod
    def from_group(cls, group: zarr.Group, session_attrs: Mapping[str, Any] | None = None,
                   person: int = 0, decoded: dict[str, np.ndarray] | None = None) -> "RoundData":
        """Person `person` (an index along the person axis) of a round group; the session
        attributes (joints, cameras, skeleton) are read from the parent group unless given.
        `decoded`: the group's arrays already read, by name, filled as they are read (so the
        people of one round share one read of each array)."""
        decoded = {} if decoded is None else decoded
        if session_attrs is None:
            parent = group.path.rsplit("/", 1)[0] if "/" in group.path else ""
            session_attrs = dict(zarr.open_group(store=group.store, path=parent, mode="r").attrs)
        missing = [name for name in ("mean", "cov", "selected") if name not in group]
        if missing:
            raise StoreError(f"round {group.path} has no {', '.join(missing)}: run the ps and selection stages first")
        check_selection_weights(group)

        def read(name: str, dtype=None, person_axis: bool = True) -> np.ndarray | None:
            if name not in group:
                return None
            if name not in decoded:
                decoded[name] = read_array(group[name])
            values = np.asarray(decoded[name], dtype=dtype)
            # each person's own copy: the arrays are shared between the people of the round
            return np.array(values[:, person]) if person_axis else np.array(values)

        evidence = round_evidence(group)
        table = read("persons", person_axis=False)
        limb_lengths = read("limb_lengths", np.float64, person_axis=False)
        mean = read("mean", np.float64)
        present = read("present", bool)

        name = group.path.rsplit("/", 1)[-1]
        return cls(
            session_id=str(session_attrs.get("session_id", "")),
            round_index=int(name.split("-")[-1]) if name.startswith("round-") else 0,
            frame_start=int(group.attrs.get("frame_start", 0)),
            joint_names=list(session_attrs["joint_names"]),
            camera_names=list(session_attrs["camera_names"]),
            skeleton=Skeleton.model_validate(session_attrs["skeleton"]),
            mean=mean,
            cov=read("cov", np.float64),
            selected=read("selected", bool),
            selection_weight=read("selection_weight", np.float64),
            peaks=read("peaks", np.float64),
            rois=evidence.person_rois(group, person),
            limb_lengths=None if limb_lengths is None else limb_lengths[person],
            group=group,
            evidence=evidence,
            person_index=person,
            person_id=int(table[person, 0]) if table is not None else person,
            # a round without a persons stage (written by hand) is one subject in every frame
            present=np.ones(len(mean), bool) if present is None else present,
        )

    @staticmethod
    def num_persons(group: zarr.Group) -> int:
        """People along the person axis of a round group."""
        return int(group["mean"].shape[1])


def check_selection_weights(group: zarr.Group) -> None:
    """Refuse (one-line StoreError) a round harvested before the selection stored its weights
    (selection stage version 3): its products would have nothing to weigh the joints by."""
    if "selection_weight" not in group:
        raise StoreError(f"round {group.path} has no selection_weight: it was harvested before the selection "
                         "weighed its joints; run `harvest run` again (it recomputes the selection stage only)")


def as_persons(data: RoundData | Sequence[RoundData]) -> list[RoundData]:
    """The people of a round: one RoundData, or every person's (read_finished_persons)."""
    persons = [data] if isinstance(data, RoundData) else list(data)
    if not persons:
        raise ValueError("a round without any person")
    return persons


def finished_round_group(store_uri: str | os.PathLike, session_id: str, round_index: int = 0) -> zarr.Group:
    """A finished round's group, read-only; refuses (one-line StoreError) a round whose PS or
    selection has not finished or that has no selection weights (check_selection_weights), or
    whose per-joint arrays have a chunk that cannot be read back (ChunkError, naming it: the next
    `harvest run` recomputes it), so nothing is written for it.
    The per-pixel arrays (PER_PIXEL_ARRAYS) are read, and checked, frame by frame by their readers."""
    group = round_group(open_session(store_uri, session_id, mode="r"), round_index, create=False)
    for stage in ("ps", "selection"):
        done = done_flags(group, stage)
        if not done.size or not done.all():
            raise StoreError(f"session {session_id} round {round_index}: stage {stage} has not finished; "
                             "run `harvest run` first")
    check_selection_weights(group)
    try:
        arrays = list(group.arrays())
    except (ValueError, TypeError, KeyError):
        member = _member_that_does_not_open(group)
        if member is None:
            raise
        raise StoreError(f"{group.path}/{member} in the store does not parse (its zarr.json is damaged): "
                         "run `harvest run` on a new --store") from None
    for name, array in arrays:
        if name not in PER_PIXEL_ARRAYS:
            check_readable(array)
    round_lineage(group)
    return group


def _member_that_does_not_open(group: zarr.Group) -> str | None:
    """The first member of `group` whose metadata cannot be read, or None: which one to name when
    listing the group's arrays failed."""
    from zarr.core.sync import sync

    async def names() -> list[str]:
        return [name async for name in group.store.list_dir(group.path)]

    for name in sorted(member for member in sync(names()) if member != "zarr.json"):
        try:
            zarr.open(store=group.store, path=f"{group.path}/{name}", mode="r")
        except Exception:  # whatever a damaged zarr.json raises: this member is the one to name
            return name
    return None


def round_lineage(group: zarr.Group) -> StoredLineage | None:
    """How a round's identities were made (the persons table's lineage attribute), or None for a
    round without one (one subject, or a round written by hand); the table and the lineage checked
    first (store/lineage.py): a damaged one is a one-line StoreError naming it."""
    if "persons" not in group:
        return None
    name = f"{group.path}/persons"
    num_persons = int(group["mean"].shape[1]) if "mean" in group else int(group["persons"].shape[0])
    check_persons_table(np.asarray(read_array(group["persons"])), num_persons, f"the persons table {name}")
    value = group["persons"].attrs.get(LINEAGE_ATTRIBUTE)
    return None if value is None else parse_lineage(value, num_persons, f"the identity lineage of {name}")


def read_finished_round(store_uri: str | os.PathLike, session_id: str, round_index: int = 0,
                        person: int = 0) -> RoundData:
    """One person's small arrays of a finished round (see finished_round_group): the first, or
    the only one of a single-subject session. A chunk that cannot be read back is a one-line
    ChunkError naming it: the next `harvest run` recomputes it."""
    # from_group reads the session's attributes from the group's parent: no second open.
    return RoundData.from_group(finished_round_group(store_uri, session_id, round_index), person=person)


def read_finished_persons(store_uri: str | os.PathLike, session_id: str, round_index: int = 0) -> list[RoundData]:
    """Every person's RoundData of a finished round, in the order of its persons table."""
    group = finished_round_group(store_uri, session_id, round_index)
    parent = group.path.rsplit("/", 1)[0] if "/" in group.path else ""
    attrs = dict(zarr.open_group(store=group.store, path=parent, mode="r").attrs)
    decoded: dict[str, np.ndarray] = {}
    return [RoundData.from_group(group, attrs, person, decoded) for person in range(RoundData.num_persons(group))]
