"""What every stage of a session's round shares: its context (session, store, config, chunk
plan), the chained cache keys and the small StageResult each stage returns."""

from __future__ import annotations

import hashlib
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

from pydantic import BaseModel

from harvest_tasks import __version__
from harvest_tasks.ps.frame import default_device
from harvest_tasks.session.loading import Session, SessionError
from harvest_tasks.store.layout import ChunkPlan, open_session, pending_chunks, reset_stage, round_group, session_uri
from storage_schemas.configs import PipelineConfig

STAGE_VERSIONS = {"heatmaps": 1, "cubes": 1, "limbs": 1, "ps": 1, "selection": 1}
STAGES = tuple(STAGE_VERSIONS)
CHUNKED_STAGES = ("heatmaps", "ps")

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


class HeatmapError(ValueError):
    """Heatmaps that cannot be fused (NaN, negative, wrong shape); names frame, camera and joint."""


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
        self.group = open_session(
            self.store_uri, self.session.session_id,
            joint_names=list(self.session.skeleton.joint_names),
            camera_names=self.session.camera_names,
            skeleton=self.session.skeleton.model_dump(mode="json"),
        )
        stored_cameras = self.group.attrs.get("camera_names")
        if stored_cameras != self.session.camera_names:
            raise SessionError(
                f"store {self.uri} holds cameras {stored_cameras}, the session has {self.session.camera_names}: use a new --store"
            )
        self.round = round_group(self.group, self.round_index)
        round_attrs = {"code_version": __version__, "frame_start": frames.start, "frame_stop": frames.stop}
        if any(self.round.attrs.get(k) != v for k, v in round_attrs.items()):
            self.round.attrs.update(round_attrs)
        if "instance" not in self.group.attrs:
            # Identifies this store's copy of the session: a wiped and rebuilt store gets a new
            # one, so orchestration caches keyed on it cannot claim outputs that are gone.
            self.group.attrs["instance"] = uuid.uuid4().hex

    @property
    def uri(self) -> str:
        return session_uri(self.store_uri, self.session.session_id)

    @cached_property
    def keys(self) -> dict[str, str]:
        """Each stage's cache key chains its upstream key, so a change recomputes what follows it."""
        if self.precomputed_keys is not None:
            return dict(self.precomputed_keys)
        cfg = self.config
        model_hash = self.heatmap_model.weights_sha256 if self.session.external_heatmaps is None else "external"
        keys = {"heatmaps": _key(self.session.input_digest(), cfg.heatmaps.digest(), model_hash, cfg.chunk_frames,
                                 STAGE_VERSIONS["heatmaps"], self.plan.start, self.plan.stop)}
        keys["cubes"] = _key(keys["heatmaps"], cfg.cube.digest(), STAGE_VERSIONS["cubes"])
        keys["limbs"] = _key(keys["cubes"], cfg.fusion.digest(), cfg.ps.digest(), cfg.limbs.digest(), STAGE_VERSIONS["limbs"])
        keys["ps"] = _key(keys["limbs"], cfg.fusion.digest(), cfg.ps.digest(), STAGE_VERSIONS["ps"])
        keys["selection"] = _key(keys["ps"], cfg.selection.digest(), STAGE_VERSIONS["selection"])
        return keys

    @cached_property
    def heatmap_model(self):
        from harvest_tasks.heatmaps.registry import load_heatmap_model

        return load_heatmap_model(self.config.heatmaps.model, default_device())

    def num_chunks(self, stage: str) -> int:
        return self.plan.num_chunks if stage in CHUNKED_STAGES else 1

    def begin_all(self) -> None:
        """Record every stage's key before any chunk runs; stages whose key changed start afresh."""
        for stage in STAGES:
            self.begin(stage, self.num_chunks(stage))

    def begin(self, stage: str, num_chunks: int) -> tuple[str, list[int]]:
        key = self.keys[stage]
        reset_stage(self.round, stage, {"key": key, "version": STAGE_VERSIONS[stage]}, num_chunks)
        return key, pending_chunks(self.round, stage, num_chunks)

    def result(self, stage: str, key: str, total: int, computed: int, started: float, **figures: float) -> StageResult:
        return StageResult(stage=stage, uri=self.uri, key=key, chunks_total=total, chunks_computed=computed,
                           seconds=round(time.perf_counter() - started, 3), figures=figures)


