"""What every kind of 2D evidence answers (docs/architecture.md, Evidence): the arrays the first
stage writes, the round's people, and each person's own views, for cubes, limbs, PS and every
product. The stages and products ask a round's adapter and never branch on its kind."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar, Protocol

import numpy as np
import zarr

from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig, PipelineConfig


class RoundContext(Protocol):
    """What an adapter uses of a round being harvested (harvest_tasks/stages/context.HarvestContext)."""

    session: Any  # harvest_tasks.session.loading.Session
    config: PipelineConfig
    plan: Any  # the round's ChunkPlan
    progress: Callable[[str, int, int], None]

    @property
    def round(self) -> zarr.Group: ...

    @property
    def evidence(self) -> "Evidence": ...

    @property
    def heatmap_model(self) -> Any: ...

    def heatmap_size(self) -> tuple[int, int]: ...

    def outputs(self, stage: str, replace: bool = False, persons: int | None = None) -> dict[str, zarr.Array]: ...


class Evidence(ABC):
    """One kind of evidence; stateless: a round names its kind in its `evidence` attribute and
    `evidence_adapter(kind)` gives the one instance of it."""

    kind: ClassVar[str]
    # Every array the first stage of this kind may write (so a change of kind can drop the others).
    evidence_names: ClassVar[tuple[str, ...]]
    # The round arrays a person's views are made from (own_views), read once per block of frames.
    view_inputs: ClassVar[tuple[str, ...]]
    # Whether the round holds several people to find, associate and track (else one subject, in
    # every frame). Their PS chunks run one after another: many small per-person solves, whose
    # Python overhead holds the GIL, run slower as two tasks in one process than as one on both cores.
    several_people: ClassVar[bool]
    # What to check when no person is found (the persons stage's error).
    no_person_hint: ClassVar[str] = "check the calibration's units"

    # The first stage.

    @abstractmethod
    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        """The arrays the first stage writes, by name (docs/formats.md, Store layout)."""

    @abstractmethod
    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        """Compute and store the first stage's arrays of the chunks `todo`, marking each done."""

    @abstractmethod
    def evidence_digest(self, ctx: RoundContext) -> str:
        """What besides the session's inputs and the heatmaps config decides the first stage's
        arrays (the 2D model's weights, the grouping's config), for its cache key."""

    def runs_model(self, session) -> bool:
        """Whether the first stage runs the 2D model on the session's videos (one task through them)."""
        return session.inputs == "video"

    # The people.

    @abstractmethod
    def find_people(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        """The persons stage's arrays (store/schema.py): the persons table, presence, each person's
        member 2D person per view, its triangulated joints and their view counts; of identities
        made by the identity model, also their lineage's JSON (store/lineage.py, LINEAGE_ATTRIBUTE),
        which the stage keeps as the table's attribute."""

    @abstractmethod
    def place_cubes(self, ctx: RoundContext) -> dict[str, np.ndarray]:
        """The cubes stage's arrays: each person's 2D peaks, triangulated joints, their inlier views
        and a cube (F, P, 4) where it is present."""

    @abstractmethod
    def limb_lengths(self, ctx: RoundContext) -> tuple[np.ndarray, float]:
        """Each person's limb lengths (P, J) and the fewest frames any limb was measured on."""

    # A person's own views.

    @abstractmethod
    def own_views(self, arrays: dict[str, np.ndarray], i: int, person: int,
                  config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        """Heatmaps (C, J, H, W) float32 and rois (C, 2, 3) of person `person`'s own evidence in
        row `i` of `arrays` (the `view_inputs`, read for a block of frames): no other person's
        joints may pull its PS. A view without its evidence is blank (no say)."""

    @abstractmethod
    def person_rois(self, group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
        """(F, C, 2, 3) image -> heatmap affines of person `person`'s crop in each view on store-local
        `frames` (NaN in a view it is not in), the crops a product cuts from the images; None for a
        kind without image crops."""

    def read_view_inputs(self, group: zarr.Group, frames) -> dict[str, np.ndarray]:
        """The `view_inputs` of store-local `frames` (an index array, a slice or one frame as [f])."""
        from harvest_tasks.store.reads import read_array

        return {name: read_array(group[name], frames) for name in self.view_inputs}

    def read_own_views(self, group: zarr.Group, frames: np.ndarray, person: int,
                       config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        """Heatmaps (F, C, J, H, W) float32 and rois (F, C, 2, 3) of one person's own views on
        store-local `frames` (own_views), for the products."""
        frames = np.asarray(frames, np.int64)
        arrays = self.read_view_inputs(group, frames)
        views = [self.own_views(arrays, i, person, config) for i in range(len(frames))]
        if not views:
            raise ValueError("no frames to read a person's views of")
        return (np.stack([np.asarray(v, np.float32) for v, _ in views]),
                np.stack([np.asarray(r, np.float64) for _, r in views]))
