"""`train3d`: the single-view network from harvested sessions, end to end (samples, hold-out split,
training, held-out figures, checkpoint)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.products.single_view.data import SingleViewSet, latest_round, single_view_samples
from harvest_tasks.products.single_view.train import (
    SingleViewConfig,
    evaluate_single_view,
    mean_pose_errors,
    save_single_view,
    train_single_view,
)
from harvest_tasks.products.rounds import finished_round_group

__all__ = ["train3d", "heldout_mask"]


def heldout_mask(frames: np.ndarray, config: SingleViewConfig) -> np.ndarray:
    """True for store-local `frames` in every `holdout_every`-th block of `block_frames` (blocks 1,
    3, ... for 2): the frames personalisation holds out (`personalize.split_frames`) too."""
    if not config.holdout:
        return np.zeros(len(frames), bool)
    return (np.asarray(frames) // config.block_frames) % config.holdout_every == 1


def train3d(session_paths: Sequence[str | Path], store_uri: str, out: str | Path, config: SingleViewConfig | None = None,
            round_index: int | None = None, device: torch.device | str | None = None,
            progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Train on every session's harvested round (latest finished by default), hold out frame blocks,
    save the model to `out`; returns figures (train loss, held-out errors against the harvest, and
    the same errors of the training set's mean pose, the baseline the network has to beat)."""
    from harvest_tasks.session.loading import load_session

    config = config or SingleViewConfig()
    sessions = [load_session(p) for p in session_paths]
    rounds = [latest_round(store_uri, s.session_id) if round_index is None else round_index for s in sessions]
    parts = []
    for n, (session, k) in enumerate(zip(sessions, rounds)):
        report = (lambda d, t, sid=session.session_id: progress(f"train3d crops {sid}", d, t)) if progress else None
        parts.append(single_view_samples(session, store_uri, k, session_index=n, progress=report))
    data = SingleViewSet.concatenate(parts)
    skeletons = {tuple(s.skeleton.flip_permutation) for s in sessions}
    if len(skeletons) != 1:
        raise HarvestError("the sessions use different skeletons; train them separately")
    starts = np.array([int(finished_round_group(store_uri, s.session_id, k).attrs.get("frame_start", s.frames.start))
                       for s, k in zip(sessions, rounds)])
    held = heldout_mask(data.frames - starts[data.sessions], config)
    train_set, test_set = data.subset(np.flatnonzero(~held)), data.subset(np.flatnonzero(held))
    model, figures = train_single_view(train_set, config, skeletons.pop(), device, progress)
    meta = {"sessions": [s.session_id for s in sessions], "rounds": rounds, "config": config.model_dump(mode="json"),
            "train_views": len(train_set), "heldout_views": len(test_set)}
    path = save_single_view(model, out, data.joint_names, meta)
    return {"model": str(path), "sessions": meta["sessions"], "rounds": rounds, "train": figures,
            "train_fit": evaluate_single_view(model, train_set), "heldout": evaluate_single_view(model, test_set),
            "heldout_mean_pose": mean_pose_errors(train_set, test_set)}
