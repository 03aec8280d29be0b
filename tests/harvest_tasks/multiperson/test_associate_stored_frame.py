"""A stored frame's people are associated once per process (harvest_tasks/evidence/people.py): the
video evidence and the persons stage then share the work, and only the same inputs share it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from harvest_tasks.evidence import people
from harvest_tasks.multiperson import association
from harvest_tasks.synthetic.scenes import walking_sequence
from storage_schemas.configs import AssociationConfig, PersonsConfig, PipelineConfig
from storage_schemas.skeleton import load_skeleton


@pytest.fixture
def frame(rig):
    """A context and one frame's stored 2D people (C, K=3, J, 3): one person seen by every view."""
    skeleton = load_skeleton("coco17")
    joints = walking_sequence(1, 30.0, skeleton, seed=0)[0]
    pixels = np.moveaxis(rig.project(joints[None]), 0, 1)[0]  # (C, J, 2)
    views = np.full((len(rig), 3, skeleton.num_joints, 3), np.nan, np.float32)
    views[:, 0, :, :2], views[:, 0, :, 2] = pixels, 0.9
    ctx = SimpleNamespace(session=SimpleNamespace(rig=rig, skeleton=skeleton), config=PipelineConfig())
    return ctx, views


@pytest.fixture
def counted(monkeypatch):
    monkeypatch.setattr(people, "_ASSOCIATED", type(people._ASSOCIATED)())
    calls = []
    real = association.associate_frame

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(association, "associate_frame", counting)
    return calls


def test_the_same_frame_is_associated_once(frame, counted):
    ctx, views = frame
    first = people.associate_stored_frame(ctx, views)
    assert len(first) == 1 and np.isfinite(first[0].joints).all()
    # As the store gives it back: another dtype and another NaN bit pattern, the same values.
    stored = views.astype(np.dtype("<f4"))
    stored.view(np.uint32)[np.isnan(stored)] = 0x7FC00001
    again = people.associate_stored_frame(ctx, stored)
    assert again is first and len(counted) == 1
    with pytest.raises(ValueError):  # shared: nobody may change it in place
        again[0].joints[0, 0] = 0.0


def test_other_values_or_another_config_are_associated_afresh(frame, counted):
    ctx, views = frame
    people.associate_stored_frame(ctx, views)
    moved = views.copy()
    moved[0, 0, 0, 0] += 1.0
    people.associate_stored_frame(ctx, moved)
    stricter = SimpleNamespace(session=ctx.session, config=PipelineConfig(
        persons=PersonsConfig(association=AssociationConfig(min_joints=8))))
    people.associate_stored_frame(stricter, views)
    assert len(counted) == 3
