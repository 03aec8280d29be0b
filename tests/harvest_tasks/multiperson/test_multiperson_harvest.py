"""Every person of a keypoint session through the stages: found, tracked, harvested per person,
stored with a person axis, exported; bad keypoint input refused before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from harvest_tasks.products.exports.npz import export_npz
from harvest_tasks.session.loading import SessionError, load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.layout import STORE_FORMAT_VERSION, open_session
from harvest_tasks.products.rounds import read_finished_persons, read_finished_round
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import FusionConfig, PipelineConfig

CONFIG = PipelineConfig(fusion=FusionConfig(grid_size=32), chunk_frames=8)
NUM_FRAMES = 16


def _harvest(path, store):
    ctx = HarvestContext(load_session(path), str(store), CONFIG)
    return ctx, run_all_stages(ctx)


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    root = tmp_path_factory.mktemp("multiperson")
    # Persons 0 and 1 pass 0.5 m apart at frame 8; person 2 enters at frame 4 and leaves at 12.
    synthetic = make_multiperson_session(root / "three", num_frames=NUM_FRAMES, num_people=3)
    ctx, results = _harvest(synthetic.path, root / "store")
    return synthetic, ctx, results


def _match(persons, truth):
    """For each true person, the harvested person whose mean is nearest over the frames both share."""
    poses = np.stack([person.mean for person in persons], axis=1)
    return [int(np.nanargmin([np.nanmean(np.linalg.norm(poses[:, p] - truth[:, q], axis=-1))
                              for p in range(poses.shape[1])])) for q in range(truth.shape[1])]


@pytest.mark.slow
def test_every_person_is_found_and_tracked_with_one_id(harvested):
    synthetic, ctx, results = harvested
    persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
    assert len(persons) == 3
    match = _match(persons, synthetic.truth)
    assert sorted(match) == [0, 1, 2]  # no two true people share a track, none is split
    for q, p in enumerate(match):
        truth_present = np.isfinite(synthetic.truth[:, q]).all(-1).any(-1)
        np.testing.assert_array_equal(persons[p].present, truth_present)
        error = np.linalg.norm(persons[p].mean - synthetic.truth[:, q], axis=-1)[truth_present]
        assert np.nanmean(error) < 0.04  # metres, 2D noise of 1.5 px at 5 m
        assert np.isnan(persons[p].mean[~truth_present]).all()
    table = ctx.round["persons"][:]
    assert {r.stage: r.figures.get("persons") for r in results}["persons"] == 3
    for p, person in enumerate(persons):
        frames = np.flatnonzero(person.present)
        assert tuple(table[p]) == (person.person_id, frames[0], frames[-1], len(frames))


@pytest.mark.slow
def test_people_passing_close_are_not_pulled_together(harvested):
    """At the pass the pair is 0.5 m apart: each one's PS sees only its own 2D joints."""
    synthetic, ctx, _ = harvested
    persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
    match = _match(persons, synthetic.truth)
    for q in (0, 1):
        error = np.linalg.norm(persons[match[q]].mean[NUM_FRAMES // 2] - synthetic.truth[NUM_FRAMES // 2, q], axis=-1)
        assert np.nanmax(error) < 0.15


@pytest.mark.slow
def test_selection_is_per_person(harvested):
    _, ctx, _ = harvested
    selected, present = ctx.round["selected"][:], ctx.round["present"][:]
    assert not selected[~present].any()
    for p in range(present.shape[1]):
        share = selected[present[:, p], p].mean(axis=0)  # per joint type, over the person's frames
        np.testing.assert_allclose(share, CONFIG.selection.fraction, atol=1.0 / present[:, p].sum())


def test_npz_export_has_a_person_axis(harvested, tmp_path):
    _, ctx, _ = harvested
    data = np.load(export_npz(ctx.round, list(ctx.session.skeleton.joint_names), tmp_path / "out.npz"))
    assert data["joints3d"].shape == (NUM_FRAMES, 3, 17, 3)
    assert data["cov"].shape == (NUM_FRAMES, 3, 17, 3, 3) and data["selected"].shape == (NUM_FRAMES, 3, 17)
    np.testing.assert_array_equal(data["person_ids"], ctx.round["persons"][:, 0])
    present = ctx.round["present"][:]
    assert np.isnan(data["joints3d"][~present]).all() and np.isfinite(data["joints3d"][present]).all()


@pytest.mark.slow
def test_persons_limit_keeps_the_longest_tracks(harvested, tmp_path):
    synthetic, _, _ = harvested
    limited = tmp_path / "limited"
    make_multiperson_session(limited, num_frames=NUM_FRAMES, num_people=3)
    with open(limited / "session.toml", "a") as f:
        f.write("persons = 2\n")
    ctx, _ = _harvest(limited, tmp_path / "store")
    persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
    assert len(persons) == 2
    assert all(person.present.all() for person in persons)  # the late entrant is the one left out
    assert sorted(_match(persons, synthetic.truth[:, :2])) == [0, 1]


@pytest.mark.slow
def test_one_person_session_has_one_person_axis(tmp_path):
    single = tmp_path / "one"
    synthetic = make_multiperson_session(single, num_frames=8, num_people=1)
    ctx, _ = _harvest(single, tmp_path / "store")
    assert ctx.round["mean"].shape == (8, 1, 17, 3)
    data = read_finished_round(ctx.store_uri, ctx.session.session_id)
    assert np.nanmean(np.linalg.norm(data.mean - synthetic.truth[:, 0], axis=-1)) < 0.04


def _break_one_file(path, text):
    files = sorted((path / "pose" / "cam01").glob("*.json"))
    files[3].write_text(text)
    return files[3]


@pytest.mark.parametrize("text, problem", [
    ("{not json", "not valid JSON"),
    (json.dumps({"people": [{"pose_keypoints_2d": [1.0, 2.0, 0.5] * 5}]}), "values"),
])
def test_bad_keypoint_json_is_one_line_naming_the_file(tmp_path, text, problem):
    path = tmp_path / "bad"
    make_multiperson_session(path, num_frames=6, num_people=2)
    broken = _break_one_file(path, text)
    with pytest.raises(SessionError) as err:
        load_session(path)
    message = str(err.value)
    assert broken.name in message and problem in message and "\n" not in message


def test_missing_keypoint_frame_is_refused_before_anything_is_written(tmp_path):
    path = tmp_path / "gap"
    make_multiperson_session(path, num_frames=6, num_people=2)
    missing = sorted((path / "pose" / "cam02").glob("*.json"))[2]
    missing.unlink()
    with pytest.raises(SessionError, match="frame 2 is missing"):
        _harvest(path, tmp_path / "store")
    assert not (tmp_path / "store").exists()


def test_a_store_of_the_previous_format_is_refused_in_one_line(tmp_path):
    path = tmp_path / "old"
    make_multiperson_session(path, num_frames=4, num_people=1)
    group = open_session(tmp_path / "store", "old")
    group.update_attributes({"harvest_store_version": STORE_FORMAT_VERSION - 1})
    with pytest.raises(StoreError, match=f"store format {STORE_FORMAT_VERSION - 1}.*reprocess"):
        _harvest(path, tmp_path / "store")


@pytest.mark.slow
def test_a_thrown_off_frame_keeps_its_cube_on_the_persons_path(harvested, tmp_path):
    """Stray joints (a double's, a bad triangulation) that would move one frame's cube half a metre
    leave it on the identity's path; every other cube stays where the joints put it."""
    import shutil

    import zarr

    synthetic, ctx, _ = harvested
    store = tmp_path / "store"
    shutil.copytree(ctx.store_uri, store)
    copy = HarvestContext(load_session(synthetic.path), str(store), CONFIG)
    before = copy.evidence.place_cubes(copy)["cubes"]
    present = np.asarray(copy.round["present"][:])
    frame = int(np.flatnonzero(present[:, 0])[5])
    joints = zarr.open_array(str(store / f"{ctx.session.session_id}.zarr" / "round-0" / "person_joints"), mode="r+")
    thrown = np.asarray(joints[frame])
    thrown[0, :5] += np.array([0.0, 1.2, 0.0], np.float32)
    joints[frame] = thrown
    after = copy.evidence.place_cubes(copy)["cubes"]
    assert np.linalg.norm(after[frame, 0, :3] - before[frame, 0, :3]) < 0.05
    untouched = np.ones(present.shape, bool)
    untouched[frame, 0] = False
    np.testing.assert_array_equal(after[untouched & present], before[untouched & present])
