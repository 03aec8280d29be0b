"""Personalisation on the default multi-person video session (Pose2Sim's Demo_MultiPerson, frames
0-11, no `persons` set): `harvest personalize`'s flow fine-tunes on every person's annotations,
harvests round 1 with the new model and evaluates both rounds on held-out frames, leave-one-camera-
out included, per person; every arm fine-tunes. Skips when the demo or the model cannot be fetched
(fails under CI)."""

from __future__ import annotations

import numpy as np
import pytest

from harvest_tasks.products.personalize import PersonalizeConfig, personalize_round
from harvest_tasks.products.personalize.config import ARMS
from harvest_tasks.products.rounds import read_finished_persons

# Blocks of 3 frames, every other one held out: 6 fine-tune and 6 held-out frames of the 12.
FAST = PersonalizeConfig(epochs=1, block_frames=3, batch_size=8)


@pytest.fixture(scope="module")
def personalized(multiperson_demo_round, prefect_harness):
    from flows.personalize import personalize

    ctx = multiperson_demo_round
    frames = ctx.session.manifest.frames
    [summary] = personalize([str(ctx.session.root)], ctx.store_uri, rounds=1, config=ctx.config, pconfig=FAST,
                            frames=frames)
    return ctx, summary


@pytest.mark.slow
@pytest.mark.model
def test_round_one_is_harvested_for_every_person(personalized):
    ctx, summary = personalized
    assert ctx.session.evidence == "video-people"
    round0 = read_finished_persons(ctx.store_uri, ctx.session.session_id, 0)
    round1 = read_finished_persons(ctx.store_uri, ctx.session.session_id, 1)
    assert len(round0) >= 2 and len(round1) >= 2
    [model] = summary["models"]
    assert model["annotations"] >= FAST.min_annotations and not model["reused"]
    assert model["round_index"] == 1


@pytest.mark.model
def test_held_out_figures_are_per_person_with_leave_one_camera_out(personalized):
    ctx, summary = personalized
    assert [figures["round"] for figures in summary["evaluation"]] == [0, 1]
    for figures in summary["evaluation"]:
        people = read_finished_persons(ctx.store_uri, ctx.session.session_id, figures["round"])
        assert [p["person"] for p in figures["persons"]] == [p.person_id for p in people]
        assert "loco_skipped" not in figures
        assert figures["loco_median_px"] < 60  # image px at 1080p: the views agree on the people
        seen = [p for p in figures["persons"] if p["frames"] > 0]
        assert len(seen) >= 2
        for person in seen:
            assert np.isfinite(person["reprojection_median_px"])
            assert set(person["loco_median_px_per_camera"]) == set(ctx.session.camera_names)
        # The round's figures pool every person's: its median lies within theirs.
        medians = [p["loco_median_px"] for p in seen if "loco_median_px" in p]
        assert min(medians) - 1e-9 <= figures["loco_median_px"] <= max(medians) + 1e-9


@pytest.mark.slow
@pytest.mark.model
@pytest.mark.parametrize("arm", [arm for arm in ARMS if arm != "ps-sel"])
def test_every_arm_fine_tunes_on_every_persons_annotations(personalized, arm):
    ctx, _ = personalized
    result = personalize_round(ctx.session, ctx.store_uri, ctx.config, 0, FAST.model_copy(update={"arm": arm}),
                               device="cpu")
    assert result.arm == arm and result.annotations >= FAST.min_annotations
