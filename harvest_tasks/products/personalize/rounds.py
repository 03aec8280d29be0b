"""One personalisation round: round k's annotations -> fine-tuned 2D model k+1, versioned beside
the store, ready for round k+1 to harvest with it.

Files (beside the session's zarr store, like the report)::

    <store>/<session_id>.models/round-<k+1>-<sha16>.pt   plain state dict (loads through the model registry),
                                                         named by its weights' hash
    <store>/<session_id>.models/round-<k+1>-<key>.json   key, arm, config, frames, figures, model spec
    <store>/<session_id>.models/round-<k+1>.json         the latest of those records

The fine-tuning sees the fine-tune frames only: their crops, and for `ps-sel` the selection
weights re-ranked over them (`training_weights`), not the round's stored ones, which rank every
frame; each joint's loss term is multiplied by its weight.

The key hashes round k's annotations of every person (means, covariances, selection, peaks, crops, presence),
the stage keys that produced them, the split and the `PersonalizeConfig`: rerunning with the same
inputs reuses the checkpoint. For a local store the next round's model spec names the checkpoint
in the store; for s3:// or memory:// stores the checkpoint is written there and a copy cached
locally (`$HARVEST_CACHE/personalized/`), which the spec names (the registry reads local files only).
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Callable

import numpy as np
import torch
from pydantic import BaseModel

from harvest_tasks.device import default_device
from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.crops import crop_affine
from harvest_tasks.heatmaps.checkpoints import state_dict_sha256
from harvest_tasks.heatmaps.registry import load_heatmap_model, parse_model_spec
from storage_schemas.file_names import safe_file_name
from harvest_tasks.products.personalize.config import PersonalizeConfig
from harvest_tasks.products.personalize.crops import read_context_crops
from harvest_tasks.products.personalize.finetune import TrainingSet, fine_tune
from harvest_tasks.products.personalize.targets import training_selection, training_weights, view_annotations
from harvest_tasks.products.report._io import join, read_bytes, write_bytes
from harvest_tasks.session.loading import Session, SessionError
from harvest_tasks.store.done import stage_record
from harvest_tasks.store.uris import local_path
from harvest_tasks.products.rounds import finished_round_group
from storage_schemas.configs import PipelineConfig, SelectionConfig

__all__ = [
    "PERSONALIZE_VERSION", "PersonalizeResult", "split_frames", "models_dir", "spec_with_checkpoint",
    "next_round_config", "personalize_round", "check_personalizable",
]

# bumped when the fine-tuning maths changes: old checkpoints are retrained (2: ps-sel's selection
# ranked over the fine-tune frames only)
PERSONALIZE_VERSION = 3

Progress = Callable[[str, int, int], None]


class PersonalizeResult(BaseModel):
    session_id: str
    source_round: int
    round_index: int  # the round this model harvests (source_round + 1)
    arm: str
    key: str
    checkpoint: str  # where the checkpoint is kept (store path or URI)
    model_spec: str  # heatmaps.model of the next round
    base_model: str
    weights_sha256: str
    annotations: int  # view-joints that carried a target
    train_frames: list[int]
    heldout_frames: list[int]
    # the ps-sel selection's rule, fraction, soft band, the frames it ranked, joints selected, weights' sum
    selection: dict = {}
    reused: bool
    figures: dict = {}


def split_frames(num_frames: int, config: PersonalizeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Store-local (fine-tune, held-out) frames: blocks of `block_frames`, every `holdout_every`-th
    block from `holdout_offset` held out. A session shorter than two blocks is an error."""
    block = np.arange(num_frames) // config.block_frames
    held = (block % config.holdout_every) == (config.holdout_offset % config.holdout_every)
    train, heldout = np.flatnonzero(~held), np.flatnonzero(held)
    if len(train) == 0 or len(heldout) == 0:
        raise HarvestError(f"{num_frames} frames in blocks of {config.block_frames} leave no "
                         f"{'fine-tune' if len(train) == 0 else 'held-out'} frames: lower block_frames")
    if config.max_train_frames is not None and len(train) > config.max_train_frames:
        train = train[np.unique(np.linspace(0, len(train) - 1, config.max_train_frames).round().astype(int))]
    return train, heldout


def models_dir(store_uri: str, session_id: str) -> str:
    return join(store_uri, safe_file_name("session", session_id, ".models"))


def spec_with_checkpoint(base_spec: str, checkpoint: str) -> str:
    """`blazepose-full@old.pt` + new.pt -> `blazepose-full@new.pt` (any registry id or torch: spec)."""
    parse_model_spec(base_spec)
    return f"{base_spec.strip().partition('@')[0]}@{checkpoint}"


def next_round_config(config: PipelineConfig, model_spec: str) -> PipelineConfig:
    return config.model_copy(update={"heatmaps": config.heatmaps.model_copy(update={"model": model_spec})})


def check_personalizable(session: Session) -> None:
    if session.inputs != "video":
        given = session.manifest.heatmaps or session.manifest.keypoints
        raise SessionError(
            f"session {session.session_id} brings its own {session.inputs} ({given}) and no videos: "
            "personalisation fine-tunes the 2D model on the video frames, so it needs videos/<camera>.mp4")


# Every person's annotations and crops, and who is where (the arrays a round has of these); the
# covariances rank the fine-tune frames' selection.
ANNOTATION_ARRAYS = ("mean", "cov", "selected", "selection_weight", "peaks", "rois", "present", "members",
                     "crop_rois")


def _annotation_key(group, frames_train: np.ndarray, config: PersonalizeConfig, base_sha: str, lr: float,
                    selection: SelectionConfig) -> str:
    digest = hashlib.sha256()
    for name in (n for n in ANNOTATION_ARRAYS if n in group):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(np.asarray(group[name][:])).tobytes())
    for stage in ("evidence", "selection"):
        digest.update(json.dumps(stage_record(group, stage), sort_keys=True).encode())
    digest.update(np.asarray(frames_train, np.int64).tobytes())
    digest.update(json.dumps(selection.model_dump(mode="json"), sort_keys=True).encode())
    digest.update(f"{config.digest()}|{lr!r}|{base_sha}|{PERSONALIZE_VERSION}".encode())
    return digest.hexdigest()[:16]


def _local_checkpoint(store_uri: str, session_id: str, name: str, sha: str) -> str:
    """The path the registry reads: the store file itself, or a local cached copy of a remote one."""
    target = join(models_dir(store_uri, session_id), name)
    if local_path(store_uri) is not None:
        return str(local_path(target).resolve())
    from harvest_tasks.cache_dir import cache_root

    path = cache_root() / "personalized" / safe_file_name("session", session_id) / f"{sha[:16]}.pt"
    if not path.is_file():
        write_bytes(read_bytes(target), path)
    return str(path)


def _read_record(uri: str) -> dict | None:
    try:
        return json.loads(read_bytes(uri))
    except (FileNotFoundError, OSError, ValueError):
        return None


def personalize_round(session: Session, store_uri: str, config: PipelineConfig, round_index: int = 0,
                      pconfig: PersonalizeConfig | None = None, progress: Progress | None = None,
                      device: torch.device | str | None = None, force: bool = False) -> PersonalizeResult:
    """Fine-tune round `round_index`'s 2D model on its annotations (the `pconfig.arm`), on the
    fine-tune frames only; save model `round_index + 1` beside the store. Bad input (no videos, an
    unfinished round, too few annotations) raises a one-line ValueError before anything is written."""
    pconfig = pconfig or PersonalizeConfig()
    progress = progress or (lambda stage, done, total: None)
    check_personalizable(session)
    sid = session.session_id
    group = finished_round_group(store_uri, sid, round_index)
    base_spec = group.attrs.get("heatmap_model") or config.heatmaps.model
    device = default_device(device)
    model = load_heatmap_model(base_spec, device)
    stored_sha = group.attrs.get("heatmap_weights_sha256")
    if stored_sha is not None and stored_sha != model.weights_sha256:
        raise HarvestError(f"session {sid} round {round_index} was harvested with weights {stored_sha[:12]}, but "
                         f"{base_spec} now loads {model.weights_sha256[:12]}: the checkpoint changed; rerun round {round_index}")
    num_frames = group["mean"].shape[0]
    train, heldout = split_frames(num_frames, pconfig)
    selected = training_selection(group, train, config.selection)
    weights = training_weights(group, train, config.selection)
    annotations = view_annotations(group, session.rig, train, pconfig.arm, model.heatmap_size, pconfig.hm_fraction,
                                   weights=weights)
    if annotations.count < pconfig.min_annotations:
        raise HarvestError(f"session {sid} round {round_index}: {annotations.count} {pconfig.arm} annotations on the "
                         f"{len(train)} fine-tune frames, fewer than min_annotations={pconfig.min_annotations}: "
                         "not fine-tuning")
    learning_rate = pconfig.learning_rate_for(base_spec)
    key = _annotation_key(group, train, pconfig, model.weights_sha256, learning_rate, config.selection)
    name = f"round-{round_index + 1}"
    folder = models_dir(store_uri, sid)
    # Records are named by key (inputs + config), checkpoints by content: a model another arm or
    # config produced never overwrites one a harvested round refers to.
    record_uri = join(folder, f"{name}-{key}.json")
    frame_start = int(group.attrs.get("frame_start", session.frames.start))

    record = None if force else _read_record(record_uri)
    if record is not None and record.get("key") == key:
        ckpt_name = f"{name}-{record.get('weights_sha256', '')[:16]}.pt"
        try:
            state = torch.load(io.BytesIO(read_bytes(join(folder, ckpt_name))), map_location="cpu", weights_only=True)
        except (FileNotFoundError, OSError, RuntimeError, ValueError):
            state = None
        if state is not None and state_dict_sha256(state) == record.get("weights_sha256"):
            local = _local_checkpoint(store_uri, sid, ckpt_name, record["weights_sha256"])
            return PersonalizeResult(**{**record, "checkpoint": join(folder, ckpt_name),
                                        "model_spec": spec_with_checkpoint(base_spec, local), "reused": True})

    started = time.perf_counter()
    frames = frame_start + annotations.frames  # a frame once per person in it: its crops are the person's
    affines = crop_affine(annotations.rois, model.input_size, model.heatmap_size, model.heatmap_offset)
    from harvest_tasks.heatmaps.video.opening import open_frames

    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    try:
        contexts = read_context_crops(sources, frames, affines, model.input_size, pconfig.context,
                                      progress=lambda d, t: progress("fine-tune crops", d, t))
    finally:
        for source in sources:
            source.close()
    keep = annotations.mask.reshape(-1, annotations.mask.shape[-1]).any(-1)  # views with at least one target
    data = TrainingSet.from_heatmap_points(
        contexts.reshape(-1, *contexts.shape[2:])[keep], annotations.uv.reshape(-1, *annotations.uv.shape[2:])[keep],
        annotations.weight.reshape(-1, annotations.weight.shape[-1])[keep], model.input_size, model.heatmap_size,
        model.heatmap_offset, session.skeleton.flip_permutation)
    del contexts
    figures = fine_tune(model.module, data, pconfig, device, progress, logits=model.outputs_logits,
                        learning_rate=learning_rate)
    state = {k: v.detach().cpu() for k, v in model.module.state_dict().items()}
    sha = state_dict_sha256(state)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    ckpt_name = f"{name}-{sha[:16]}.pt"
    ckpt_uri = join(folder, ckpt_name)
    write_bytes(buffer.getvalue(), ckpt_uri)
    local = _local_checkpoint(store_uri, sid, ckpt_name, sha)
    result = PersonalizeResult(
        session_id=sid, source_round=round_index, round_index=round_index + 1, arm=pconfig.arm, key=key,
        checkpoint=ckpt_uri, model_spec=spec_with_checkpoint(base_spec, local), base_model=base_spec,
        weights_sha256=sha, annotations=annotations.count, train_frames=[int(frame_start + f) for f in train],
        heldout_frames=[int(frame_start + f) for f in heldout], reused=False,
        selection={"rule": config.selection.rule, "fraction": config.selection.fraction,
                   "soft_band": config.selection.soft_band, "ranked_over": "fine-tune frames",
                   "selected_joints": int(selected.sum()), "weight_sum": round(float(weights.sum()), 3)},
        figures={**figures, "total_seconds": round(time.perf_counter() - started, 2), "views": len(data)},
    )
    record = result.model_dump(mode="json")
    record["config"] = pconfig.model_dump(mode="json")
    blob = json.dumps(record, indent=1).encode()
    write_bytes(blob, record_uri)
    write_bytes(blob, join(folder, f"{name}.json"))  # the latest, for people
    return result
