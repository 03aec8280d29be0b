"""One evidence model: the kind is decided once when a session loads, recorded in the round, and
every stage and product reads a person's evidence through its kind's adapter, so the products see
the views PS solved on; `harvest evaluate` scores every person against multi-person ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harvest_tasks.evidence import KIND_MODULES, evidence_adapter, every_evidence_array, round_evidence
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.products.evaluation import evaluate_round
from harvest_tasks.products.rounds import read_finished_persons
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.store.errors import StoreError
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import FusionConfig, PipelineConfig

CONFIG = PipelineConfig(fusion=FusionConfig(grid_size=32), chunk_frames=8)


def _with_persons(path, persons: int):
    toml = path / "session.toml"
    toml.write_text((toml.read_text() if toml.exists() else "") + f"persons = {persons}\n")
    return path


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """One session of each kind of evidence, harvested: kind -> (session, context)."""
    root = tmp_path_factory.mktemp("evidence")
    paths = {
        "keypoints": make_multiperson_session(root / "keypoints", num_frames=8, num_people=2).path,
        "full-frame": make_multiperson_session(root / "full-frame", num_frames=8, num_people=2, form="heatmaps").path,
        "subject": make_synthetic_session(root / "subject", num_frames=8).path,
    }
    harvested = {}
    for kind, path in paths.items():
        ctx = HarvestContext(load_session(path), str(root / f"store-{kind}"), CONFIG)
        run_all_stages(ctx)
        harvested[kind] = ctx
    return harvested


@pytest.mark.slow
def test_the_kind_is_decided_when_the_session_loads(tmp_path, rig):
    from tests.conftest import tiny_video_session

    video = tiny_video_session(tmp_path / "video", rig)
    assert load_session(video).evidence == "video-people"  # a video leaves `persons` unset: everyone
    assert load_session(_with_persons(video, 1)).evidence == "subject"
    full_frame = make_multiperson_session(tmp_path / "full", num_frames=2, num_people=2, form="heatmaps").path
    assert load_session(full_frame).evidence == "full-frame"
    # The same full-frame maps followed as one subject: their single peaks, as crop heatmaps are.
    assert load_session(_with_persons(full_frame, 1)).evidence == "subject"
    assert load_session(make_synthetic_session(tmp_path / "crops", num_frames=2).path).evidence == "subject"
    keypoints = make_multiperson_session(tmp_path / "keypoints", num_frames=2, num_people=2).path
    assert load_session(keypoints).evidence == "keypoints"
    assert load_session(_with_persons(keypoints, 1)).evidence == "keypoints"  # one person found among the 2D people


@pytest.mark.slow
def test_each_kind_writes_only_arrays_it_declares(sessions):
    assert set(KIND_MODULES) == {"subject", "video-people", "full-frame", "keypoints"}
    for kind, ctx in sessions.items():
        adapter = evidence_adapter(kind)
        written = set(ctx.output_specs("evidence"))
        assert written == set(adapter.evidence_names)
        assert written <= every_evidence_array()
        # The round holds this kind's evidence arrays and none of another kind's.
        assert {name for name in every_evidence_array() if name in ctx.round} == written


@pytest.mark.slow
def test_the_round_records_its_kind_and_products_read_it(sessions, tmp_path):
    for kind, ctx in sessions.items():
        assert ctx.round.attrs["evidence"] == kind
        assert round_evidence(ctx.round).kind == kind
    group = sessions["subject"].round
    del group.attrs["evidence"]
    try:
        with pytest.raises(StoreError, match="does not record its kind of evidence"):
            read_finished_persons(sessions["subject"].store_uri, sessions["subject"].session.session_id)
    finally:
        group.attrs["evidence"] = "subject"
    with pytest.raises(StoreError, match="unknown kind of evidence 'crowd'"):
        evidence_adapter("crowd")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["keypoints", "full-frame", "subject"])
def test_products_see_the_views_ps_solved_on(sessions, kind):
    """A product's view of a person (RoundData.views) is the evidence PS solved on: solved again
    with the stored cube and limb lengths, it gives the stored mean."""
    ctx = sessions[kind]
    cameras = fusion_cameras(ctx.session.rig, torch.device("cpu"))
    checked = 0
    for person in read_finished_persons(ctx.store_uri, ctx.session.session_id):
        frame = int(np.flatnonzero(person.present)[len(np.flatnonzero(person.present)) // 2])
        heatmaps, rois = person.views(np.array([frame]), ctx.config.persons)
        cube = ctx.round["cubes"][frame, person.person_index]
        again = harvest_frame(torch.as_tensor(heatmaps[0]), torch.as_tensor(rois[0], dtype=torch.float32), cameras,
                              torch.as_tensor(cube, dtype=torch.float32), ctx.session.skeleton.parents,
                              person.limb_lengths, ctx.config.fusion, ctx.config.ps)
        stored = person.mean[frame]
        found = np.isfinite(stored).all(-1)
        assert found.sum() >= stored.shape[0] // 2
        np.testing.assert_allclose(again.mean[found], stored[found], atol=1e-5)
        checked += 1
    assert checked == (1 if kind == "subject" else 2)


def test_full_frame_products_see_each_persons_own_cells(sessions):
    """In a full-frame round, a person's view is the crop the first stage stored for its 2D person:
    the session's full-frame maps cut around it to its own cells (what PS solved on, `view_crop`),
    blank where it is not seen, not the whole map, which holds the other person's peaks too."""
    from harvest_tasks.evidence.heatmap_checks import read_external_chunk
    from harvest_tasks.evidence.people import other_people
    from harvest_tasks.multiperson.full_frame_crops import view_crop

    ctx = sessions["full-frame"]
    session, persons_config = ctx.session, ctx.config.persons
    persons = read_finished_persons(ctx.store_uri, session.session_id)
    frame = int(np.flatnonzero(persons[0].present & persons[1].present)[0])
    whole, rois = read_external_chunk(session.external_heatmaps, ctx.plan, slice(frame, frame + 1),
                                      session.external_camera_map, session.external_joint_map)
    whole, rois = whole[0].astype(np.float32), rois[0]  # (C, J, H, W), (C, 2, 3)
    keypoints2d = np.asarray(ctx.round["keypoints2d"][frame], np.float64)  # (C, K, J, 3)
    members = np.asarray(ctx.round["members"][frame], np.int64)  # (P, C)
    own = [person.heatmaps(frame) for person in persons]  # each a crop around the person (C, J, S, S)
    for p, view in enumerate(own):
        others = other_people(keypoints2d, members[p])
        seen_in = np.flatnonzero(members[p] >= 0)
        # The joints the grouping found for this person: those of its 2D person in any view.
        grouped = np.isfinite(keypoints2d[seen_in, members[p][seen_in], :, 0]).any(0)
        for c, k in enumerate(members[p]):
            if k < 0:
                assert not view[c].any()
                continue
            expected, _ = view_crop(whole[c], rois[c], keypoints2d[c, k], others[c], persons_config.bottom_up,
                                    persons_config.person_heatmaps, grouped)
            expected = np.where(expected < ctx.config.heatmaps.noise_floor, 0, expected)
            np.testing.assert_allclose(view[c], expected, atol=2e-3 * expected.max())  # stored as float16
    peak = whole.max(axis=(-1, -2))[..., None, None]
    assert all((view <= peak + 1e-3).all() for view in own)  # nothing but the maps' own values
    assert all(view.sum() < whole.sum() for view in own)  # not the whole maps
    assert not np.allclose(own[0], own[1])  # each person its own cells


@pytest.mark.slow
def test_evaluate_scores_every_person_against_multi_person_ground_truth(sessions):
    ctx = sessions["keypoints"]
    result = evaluate_round(ctx.store_uri, ctx.session, loco=True, max_loco_frames=3, write=False, config=CONFIG)
    assert result.groundtruth_people == 2 and result.matched_people == 2
    assert len(result.persons) == 2
    for person in result.persons:
        assert person.groundtruth is not None
        assert person.groundtruth.mpjpe_all < 0.05  # metres: the synthetic keypoints are near exact
        assert person.groundtruth.pcp > 0.95
        assert person.loco_median_px is not None and person.loco_median_px < 15
    errors = [p.groundtruth.mpjpe_all for p in result.persons]
    assert min(errors) - 1e-9 <= result.groundtruth.mpjpe_all <= max(errors) + 1e-9  # pooled over both
    assert set(result.loco.persons) == {str(p.person) for p in result.persons}
    lines = "\n".join(result.summary_lines())
    assert "2 of 2 true people matched" in lines and f"person {result.persons[1].person}" in lines
    assert "| person | frames |" in result.markdown()


@pytest.mark.slow
def test_a_round_written_before_the_evidence_model_is_completed_by_the_next_run(tmp_path):
    """A round of the layout before the evidence model (no `evidence` attribute, its first stage
    called `heatmaps`) is refused by the products in one line; the next run records its kind and
    computes its evidence again, bit for bit the same, and nothing after it."""
    import zarr

    session = make_synthetic_session(tmp_path / "walk", num_frames=8).path
    ctx = HarvestContext(load_session(session), str(tmp_path / "store"), CONFIG)
    run_all_stages(ctx)
    heatmaps_before = ctx.round["heatmaps"][:]
    # The old layout: the same arrays and keys, the first stage under its old name.
    stages = dict(ctx.round.attrs["stages"])
    stages["heatmaps"] = stages.pop("evidence")
    attrs = {k: v for k, v in ctx.round.attrs.items() if k != "evidence"}
    ctx.round.attrs.clear()
    ctx.round.update_attributes({**attrs, "stages": stages})
    old_done = zarr.open_group(store=ctx.round.store, path=f"{ctx.round.path}/done")
    old_done.create_array("heatmaps", data=old_done["evidence"][:], chunks=(1,))
    del old_done["evidence"]
    with pytest.raises(StoreError, match="does not record its kind of evidence"):
        read_finished_persons(ctx.store_uri, ctx.session.session_id)

    again = HarvestContext(load_session(session), str(tmp_path / "store"), CONFIG)
    computed = {result.stage: result.chunks_computed for result in run_all_stages(again)}
    assert computed == {"evidence": again.plan.num_chunks, "persons": 0, "cubes": 0, "limbs": 0, "ps": 0,
                        "selection": 0}
    np.testing.assert_array_equal(again.round["heatmaps"][:], heatmaps_before)
    assert [p.evidence.kind for p in read_finished_persons(again.store_uri, again.session.session_id)] == ["subject"]
