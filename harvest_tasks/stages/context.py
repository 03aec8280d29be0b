"""What every stage of a session's round shares: its context (session, store, config, chunk
plan), the chained cache keys and the small StageResult each stage returns."""

from __future__ import annotations

import hashlib
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import zarr
from pydantic import BaseModel

from harvest_tasks import __version__
from harvest_tasks.evidence import Evidence, evidence_adapter, every_evidence_array
from harvest_tasks.evidence.heatmap_checks import check_external_heatmaps
from harvest_tasks.session.loading import Session, SessionError
from harvest_tasks.chunk_plan import ChunkPlan
from harvest_tasks.store.done import done_flags, mark_done, pending_chunks, reset_stage, stage_record
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.layout import open_session, pending_chunks_read_only, require_array, round_group
from harvest_tasks.store.reads import unreadable_blocks
from harvest_tasks.store.uris import session_uri
from harvest_tasks.store.schema import PERSON_STAGES, ArraySpec, person_stage_arrays
from storage_schemas.configs import PipelineConfig

STAGE_VERSIONS = {"evidence": 3, "persons": 3, "cubes": 3, "limbs": 2, "ps": 2, "selection": 3}
STAGES = tuple(STAGE_VERSIONS)
CHUNKED_STAGES = ("evidence", "ps")
Progress = Callable[[str, int, int], None]


class StageResult(BaseModel):
    stage: str
    uri: str
    key: str
    chunks_total: int
    chunks_computed: int
    seconds: float
    figures: dict[str, float] = {}
    cached: bool = False  # answered from the orchestrator's cache, without running


def _key(*parts: object) -> str:
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:16]


@dataclass
class HarvestContext:
    """What every stage of one session's round needs; cheap to rebuild in each task process."""

    session: Session
    store_uri: str
    config: PipelineConfig
    round_index: int = 0
    progress: Progress = field(default=lambda stage, done, total: None)
    precomputed_keys: dict[str, str] | None = None  # from a planning step, to skip re-hashing inputs

    def __post_init__(self) -> None:
        frames = self.session.frames
        self.plan = ChunkPlan(frames.start, frames.stop, self.config.chunk_frames)

    @cached_property
    def evidence(self) -> Evidence:
        """The adapter of the session's kind of evidence (decided when it loaded)."""
        return evidence_adapter(self.session.evidence)

    @cached_property
    def group(self) -> zarr.Group:
        """The session's group, opened (and created) on first use: begin_all checks the inputs
        before anything is written. Its `instance` attribute identifies this store's copy of
        the session: a wiped and rebuilt store gets a new one, so orchestration caches keyed on it
        cannot claim outputs that are gone."""
        group = open_session(
            self.store_uri, self.session.session_id,
            joint_names=list(self.session.skeleton.joint_names),
            camera_names=self.session.camera_names,
            skeleton=self.session.skeleton.model_dump(mode="json"),
        )
        stored_cameras = group.attrs.get("camera_names")
        if stored_cameras != self.session.camera_names:
            raise SessionError(
                f"store {self.uri} holds cameras {stored_cameras}, the session has {self.session.camera_names}: use a new --store"
            )
        return group

    @cached_property
    def round(self) -> zarr.Group:
        group = round_group(self.group, self.round_index)
        round_attrs = self.round_attributes()
        if any(group.attrs.get(k) != v for k, v in round_attrs.items()):
            group.update_attributes(round_attrs)  # one write of zarr.json
        return group

    def round_attributes(self) -> dict[str, Any]:
        """What the round group records of the run that writes it: code version, frames and the
        kind of evidence, which every product reads the round's people through."""
        return {"code_version": __version__, "frame_start": self.plan.start, "frame_stop": self.plan.stop,
                "evidence": self.session.evidence}

    @property
    def uri(self) -> str:
        return session_uri(self.store_uri, self.session.session_id)

    @cached_property
    def keys(self) -> dict[str, str]:
        """Each stage's cache key chains its upstream key, so a change recomputes what follows it."""
        if self.precomputed_keys is not None:
            return dict(self.precomputed_keys)
        cfg = self.config
        evidence_digest = self.evidence.evidence_digest(self)
        keys = {"evidence": _key(self.session.input_digest(), cfg.heatmaps.digest(), evidence_digest, cfg.chunk_frames,
                                 STAGE_VERSIONS["evidence"], self.plan.start, self.plan.stop)}
        keys["persons"] = _key(keys["evidence"], cfg.persons.digest(), STAGE_VERSIONS["persons"])
        keys["cubes"] = _key(keys["persons"], cfg.cube.digest(), STAGE_VERSIONS["cubes"])
        keys["limbs"] = _key(keys["cubes"], cfg.fusion.digest(), cfg.ps.digest(), cfg.limbs.digest(), STAGE_VERSIONS["limbs"])
        keys["ps"] = _key(keys["limbs"], cfg.fusion.digest(), cfg.ps.digest(), STAGE_VERSIONS["ps"])
        keys["selection"] = _key(keys["ps"], cfg.selection.digest(), STAGE_VERSIONS["selection"])
        return keys

    @cached_property
    def heatmap_model(self):
        from harvest_tasks.device import default_device
        from harvest_tasks.heatmaps.shared_models import inference_model

        return inference_model(self.config.heatmaps.model, default_device())

    def num_chunks(self, stage: str) -> int:
        return self.plan.num_chunks if stage in CHUNKED_STAGES else 1

    def record(self, stage: str) -> dict[str, Any]:
        """What a stage's finished chunks were computed under (see reset_stage)."""
        return {"key": self.keys[stage], "version": STAGE_VERSIONS[stage]}

    def begin_all(self) -> None:
        """Prepare the round before any chunk runs, in one process: check the session's own
        heatmaps and ROIs before the first write; record every stage's key (stages whose key
        changed start afresh); mark chunks whose outputs cannot be read back as not done; create
        the output arrays, replacing those of another shape where nothing of their stage is done."""
        self.check_inputs()
        for stage in STAGES:
            self.begin(stage, self.num_chunks(stage))
        if self.drop_unreadable_chunks():
            # The repaired chunks must run again: an orchestrator's cache keyed on the old
            # instance would answer them as done.
            self.group.update_attributes({"instance": uuid.uuid4().hex})
        self.create_outputs(STAGES)

    def create_outputs(self, stages: tuple[str, ...]) -> None:
        """The output arrays of `stages`, replacing those of another shape where nothing of their
        stage is done; the person stages' only once the people are known (num_persons)."""
        people_known = self.num_persons is not None
        if "evidence" in stages and not done_flags(self.round, "evidence").any():
            # Evidence of another layout (the session's `persons` changed) must not be read as this one's.
            for name in every_evidence_array() - set(self.output_specs("evidence")):
                if name in self.round:
                    del self.round[name]
        for stage in stages:
            if stage not in PERSON_STAGES or people_known:
                self.outputs(stage, replace=not done_flags(self.round, stage).any())

    @property
    def num_persons(self) -> int | None:
        """The round's people, once the persons stage is done (None before)."""
        if "persons" not in self.round or not done_flags(self.round, "persons").all():
            return None
        return int(self.round["persons"].shape[0])

    def check_inputs(self) -> None:
        """The session's own heatmaps and ROIs of the heatmap chunks this run will compute (read
        only: nothing is written before they pass)."""
        source = self.session.external_heatmaps
        if self.session.inputs == "video":
            self.check_video_sizes()
        if source is None:
            return
        chunks = pending_chunks_read_only(self.store_uri, self.session.session_id, self.round_index, "evidence",
                                          self.record("evidence"), self.plan.num_chunks)
        check_external_heatmaps(source, str(self.session.manifest.heatmaps), self.plan, chunks,
                                self.session.external_camera_map, self.session.camera_names,
                                self.session.external_joint_map, self.session.skeleton.joint_names,
                                [camera.size for camera in self.session.rig])

    def check_video_sizes(self) -> None:
        """Warn (never fail) where a camera's video is not the size its calibration is for."""
        from harvest_tasks.heatmaps.video.opening import open_frames
        from harvest_tasks.session.calibration import check_video_sizes

        sizes = {}
        for camera in self.session.camera_names:
            with open_frames(self.session.root / self.session.manifest.videos[camera]) as source:
                sizes[camera] = source.size
        check_video_sizes(self.session.rig, sizes)

    def drop_unreadable_chunks(self) -> bool:
        """Mark as not done every done chunk with an output chunk that cannot be read back (or
        an output array that is gone); True if there was one."""
        dropped = False
        for stage in STAGES:
            bad = self.unreadable_done_chunks(self.round, stage)
            for chunk in sorted(bad):
                mark_done(self.round, stage, self.num_chunks(stage), chunk, done=False)
            dropped = dropped or bool(bad)
        return dropped

    def unreadable_done_chunks(self, group: zarr.Group, stage: str) -> set[int]:
        """The done chunks of `stage` in round `group` with an output that cannot be read back."""
        done = np.flatnonzero(done_flags(group, stage))
        bad: set[int] = set()
        if not len(done):
            return bad
        for name in self.output_specs(stage):
            if name not in group:
                bad.update(int(c) for c in done)
            elif stage in CHUNKED_STAGES:
                bad.update(unreadable_blocks(group[name], done))
            elif unreadable_blocks(group[name], range(group[name].cdata_shape[0])):
                bad.add(0)
        return bad

    def finished_results(self) -> list[StageResult] | None:
        """Every stage's result, computing nothing, when the store already holds this round whole
        under the current keys with every output readable; None when anything is left to do.
        Read only: a run that finds its session finished needs no lock, no flow and no write."""
        started = time.perf_counter()
        try:
            group = round_group(open_session(self.store_uri, self.session.session_id, mode="r"), self.round_index,
                                create=False)
        except StoreError:
            return None
        if any(group.attrs.get(k) != v for k, v in self.round_attributes().items()):
            return None
        for stage in STAGES:
            num_chunks = self.num_chunks(stage)
            done = done_flags(group, stage, num_chunks)
            if stage_record(group, stage) != self.record(stage) or done.shape != (num_chunks,) or not done.all():
                return None
            if self.unreadable_done_chunks(group, stage):
                return None
        return [self.result(stage, self.keys[stage], self.num_chunks(stage), 0, started).model_copy(
                    update={"cached": True, "seconds": 0.0}) for stage in STAGES]

    def heatmap_size(self) -> tuple[int, int]:
        source = self.session.external_heatmaps
        if source is not None:
            return tuple(source["heatmaps"].shape[-2:])
        return (self.heatmap_model.heatmap_size,) * 2

    def output_specs(self, stage: str, persons: int | None = None) -> dict[str, ArraySpec]:
        """The arrays `stage` writes, by name; `persons` people (default: the round's, else 1),
        on axis 1 of every per-person array (docs/formats.md, Store layout)."""
        if stage == "evidence":  # the model's heatmap size is only looked up there: loading it is slow
            return self.evidence.evidence_arrays(self)
        return person_stage_arrays(stage, self.plan.num_frames, persons or self.num_persons or 1,
                                   len(self.session.camera_names), self.session.skeleton.num_joints,
                                   min(self.config.ps.window, self.config.fusion.grid_size))

    def outputs(self, stage: str, replace: bool = False, persons: int | None = None) -> dict[str, zarr.Array]:
        """The output arrays of `stage`, created where missing (see require_array for `replace`)."""
        return {name: require_array(self.round, name, spec.shape, spec.dtype,
                                    spec.chunk_length or self.plan.chunk_frames, spec.fill_value, replace=replace)
                for name, spec in self.output_specs(stage, persons).items()}

    def begin(self, stage: str, num_chunks: int, chunks: list[int] | None = None) -> tuple[str, list[int]]:
        """The stage's key and its chunks not done, in order: of all of them, or of `chunks`."""
        reset_stage(self.round, stage, self.record(stage), num_chunks)
        return self.keys[stage], pending_chunks(self.round, stage, num_chunks, chunks)

    def result(self, stage: str, key: str, total: int, computed: int, started: float, **figures: float) -> StageResult:
        return StageResult(stage=stage, uri=self.uri, key=key, chunks_total=total, chunks_computed=computed,
                           seconds=round(time.perf_counter() - started, 3), figures=figures)


