"""Who is who in `harvest evaluate`: the ground truth's person ids read (or refused in one line),
and motmetrics' identity figures of a finished 3-person round against its true ground truth and
against one whose people swap midway, in evaluation.json, .md, the terminal's lines and the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from flows.cli import main
from harvest_tasks.products.evaluation import evaluate_round
from harvest_tasks.products.evaluation.groundtruth_identities import groundtruth_person_ids, tracks_identity_score
from harvest_tasks.session.loading import load_session
from storage_schemas.errors import HarvestError
from tests.harvest_tasks.products.exports.conftest import ROOM_FRAMES, room  # noqa: F401 (the fixture)

SWAP_FRAME = ROOM_FRAMES // 2


def _write_truth(path, joints3d, **extra):
    np.savez(path, joints3d=np.asarray(joints3d, np.float32), joint_names=np.array(["a", "b"]), **extra)
    return path


@pytest.mark.parametrize("shape, extra, expected", [
    ((3, 2, 2, 3), {"person_ids": np.array([5, 3])}, [5, 3]),
    ((3, 2, 2, 3), {}, [0, 1]),  # several people without ids: the person axis
    ((3, 2, 3), {"person_ids": np.array([7])}, [7]),  # one subject with its id
    ((3, 2, 3), {}, None),  # one subject, no ids: nothing to score
])
def test_person_ids_read_back(tmp_path, shape, extra, expected):
    ids = groundtruth_person_ids(_write_truth(tmp_path / "groundtruth.npz", np.zeros(shape), **extra))
    assert (ids is None and expected is None) or ids.tolist() == expected


@pytest.mark.parametrize("ids, message", [
    (np.array([0, 1, 2]), r"person_ids has shape \(3,\), expected \(2,\)"),
    (np.array([[0, 1]]), r"person_ids has shape \(1, 2\)"),
    (np.array([0.0, 1.0]), "person_ids are float64, expected integers"),
    (np.array([4, 4]), "repeat an id"),
])
def test_malformed_person_ids_are_one_line(tmp_path, ids, message):
    path = _write_truth(tmp_path / "groundtruth.npz", np.zeros((3, 2, 2, 3)), person_ids=ids)
    with pytest.raises(HarvestError, match=message) as raised:
        groundtruth_person_ids(path)
    assert "\n" not in str(raised.value)


def test_tracks_score_counts_a_track_that_changes_person():
    truth = np.zeros((4, 2, 2, 3))
    truth[:, 1] = 2.0
    poses = truth[:, ::-1].copy()  # our ids the other way round, consistently: no switch
    assert tracks_identity_score(truth, [10, 11], poses, np.ones((4, 2), bool)).id_switches == 0
    poses[2:] = truth[2:]  # from frame 2 on each track follows the other person
    score = tracks_identity_score(truth, [10, 11], poses, np.ones((4, 2), bool), ids=[8, 9])
    assert score.id_switches == 2
    assert score.identities_per_person == {10: 2, 11: 2}


def _session_with_truth(source, folder, joints3d, person_ids):
    """A copy of the session directory `source` (same name, so the same session id) whose
    groundtruth.npz holds joints3d and person_ids instead."""
    copy = folder / source.name
    shutil.copytree(source, copy)
    with np.load(source / "groundtruth.npz") as data:
        names = data["joint_names"]
    np.savez(copy / "groundtruth.npz", joints3d=joints3d, person_ids=person_ids, joint_names=names)
    return copy


@pytest.mark.slow
def test_evaluate_scores_the_identities_against_the_true_people(room, tmp_path):
    result = evaluate_round(room["store"], room["session"], loco=False, out=tmp_path / "true")
    identity = result.identity
    assert identity is not None
    assert identity.id_switches == 0 and identity.fragmentations == 0
    assert identity.idf1 == pytest.approx(1.0)
    assert identity.identities_per_person == {"0": 1, "1": 1, "2": 1}
    assert identity.unmatched_identities == []
    written = json.loads((tmp_path / "true" / "evaluation.json").read_text())
    assert written["identity"]["idf1"] == pytest.approx(1.0)
    assert "identities: ID switches / fragmentations | 0 / 0" in (tmp_path / "true" / "evaluation.md").read_text()
    assert any("IDF1 1, 0 ID switches" in line for line in result.summary_lines())


@pytest.mark.slow
def test_evaluate_counts_switches_against_people_that_swap_midway(room, tmp_path, capfd):
    with np.load(room["path"] / "groundtruth.npz") as data:
        truth, ids = data["joints3d"], data["person_ids"]
    # the same bodies, but true people 0 and 1 exchange their ids from SWAP_FRAME on
    swapped = truth.copy()
    swapped[SWAP_FRAME:, [0, 1]] = truth[SWAP_FRAME:, [1, 0]]
    session = _session_with_truth(room["path"], tmp_path / "swapped", swapped, ids)
    result = evaluate_round(room["store"], load_session(session), loco=False, write=False)
    assert result.identity.id_switches == 2  # each of the two swapped people once
    assert result.identity.idf1 < 0.95
    assert max(result.identity.identities_per_person.values()) == 2

    # malformed ids: one line, exit 2, nothing written
    bad = _session_with_truth(room["path"], tmp_path / "bad", truth, np.array([0, 0, 1]))
    code = main(["evaluate", str(bad), "--store", room["store"], "--out", str(tmp_path / "bad-out")])
    _, err = capfd.readouterr()
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "repeat an id" in err
    assert not (tmp_path / "bad-out").exists()
