"""Who is who through the cameras: synthetic sessions of several people go through the evidence and
persons stages of a round (each view's 2D people associated across views, then the identity
model), scored by motmetrics against the true people. A camera that delivers nothing for 40
frames while two people cross changes no identity; a 2e-4 nudge of every keypoint, or of every
heatmap logit, changes no id, no persons table and no identity's lineage."""

import dataclasses
import shutil

import numpy as np
import pytest

from harvest_tasks.products.evaluation.identity_metrics import identity_score
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext
from harvest_tasks.stages.evidence import evidence_stage
from harvest_tasks.stages.persons import persons_stage
from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE
from harvest_tasks.synthetic.evidence_changes import blank_camera, nudged_keypoints, nudged_logits, rewrite_heatmaps
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import PipelineConfig

CONFIG = PipelineConfig()
NUDGE = 2e-4  # pixels on x and y, a share of itself on a keypoint's score; on a heatmap's logit
SEEDS = (0, 1, 2)
GAP = range(40, 80)  # frames camera 1 delivers nothing


def persons_round(session, store):
    """The round of `session` (a loaded Session) in `store` after its evidence and persons stages."""
    ctx = HarvestContext(session, str(store), CONFIG)
    ctx.begin_all()
    evidence_stage(ctx)
    persons_stage(ctx)
    return ctx.round


def round_identities(group) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per frame, the ids present in a round (P_f,) and their triangulated joints (P_f, J, 3)."""
    present, joints = group["present"][:], group["person_joints"][:]
    ids = [np.flatnonzero(row) for row in present]
    return ids, [joints[f, frame_ids] for f, frame_ids in enumerate(ids)]


def score(truth, group):
    """identity_score of a round's people against truth (F, P, J, 3), NaN where a person is absent."""
    truth_ids = [np.flatnonzero(np.isfinite(truth[f]).all(-1).any(-1)) for f in range(len(truth))]
    return identity_score(truth_ids, [truth[f, p] for f, p in enumerate(truth_ids)], *round_identities(group))


def identity_at(truth, group, person: int, frame: int) -> int:
    """The id of the round's person nearest the true `person` in `frame` (mean joint distance)."""
    ids, poses = round_identities(group)
    distances = np.nanmean(np.linalg.norm(poses[frame] - truth[frame, person], axis=-1), axis=-1)
    return int(ids[frame][np.argmin(distances)])


def identity_lineage(group) -> dict:
    """How a round's identities were made, each tracklet named by its frames: per id its
    tracklets, and the links between them (their costs left out: floats a nudge moves a little).
    A one-frame ghost, in no identity, is left out too: whether the association makes one of a
    2D joint whose score sits on `min_confidence` (the synthetic false people's lowest, 0.1, as
    the JSON's three decimals round it) is a decision a nudge can flip, and no id depends on it."""
    lineage = group["persons"].attrs[LINEAGE_ATTRIBUTE]
    spans = [(t["first_frame"], t["last_frame"]) for t in lineage["tracklets"]]
    return {"identities": [[spans[i] for i in path] for path in lineage["identities"]],
            "links": sorted((spans[link["before"]], spans[link["after"]], link["gap"]) for link in lineage["links"]),
            "doubles_merged": lineage["doubles_merged"]}


def assert_same_people(before, after):
    for name in ("persons", "present", "members"):
        np.testing.assert_array_equal(after[name][:], before[name][:], err_msg=name)
    assert identity_lineage(after) == identity_lineage(before)
    costs = [[link["cost"] for link in group["persons"].attrs[LINEAGE_ATTRIBUTE]["links"]] for group in (before, after)]
    np.testing.assert_allclose(sorted(costs[1]), sorted(costs[0]), atol=0.05)


@pytest.mark.slow
def test_a_camera_delivering_nothing_for_40_frames_changes_no_identity(tmp_path):
    # Four cameras; camera 1's keypoint files hold nobody in frames 40..79, while persons 0 and 1
    # cross 0.3 m apart at frame 60 and person 2 walks nearby: three views left to find them in.
    synthetic = make_multiperson_session(tmp_path / "gap", num_frames=120, num_people=3, cameras=4, min_separation=0.3,
                                         pass_frame=60)
    synthetic = blank_camera(synthetic, camera=1, frames=GAP)
    session = load_session(synthetic.path)
    assert np.isnan(session.keypoints[GAP.start:GAP.stop, 1]).all()
    assert np.isfinite(session.keypoints[GAP.start - 1, 1]).any() and np.isfinite(session.keypoints[GAP.stop, 1]).any()
    group = persons_round(session, tmp_path / "store")
    result = score(synthetic.truth, group)
    assert result.id_switches == 0, result
    assert result.identities_per_person == {0: 1, 1: 1, 2: 1}, result
    assert result.unmatched_identities == (), result
    assert len(group["persons"][:]) == 3
    for person in range(3):
        assert identity_at(synthetic.truth, group, person, GAP.start - 1) == \
            identity_at(synthetic.truth, group, person, GAP.stop), person


@pytest.fixture(scope="module")
def crossing_keypoints(tmp_path_factory):
    """A keypoint session of three people, persons 0 and 1 crossing 0.3 m apart, and its round."""
    root = tmp_path_factory.mktemp("nudged-keypoints")
    synthetic = make_multiperson_session(root / "crossing", num_frames=60, num_people=3, min_separation=0.3)
    return synthetic, root, persons_round(load_session(synthetic.path), root / "store")


@pytest.mark.slow
@pytest.mark.parametrize("form", ["keypoints", "heatmaps"])
def test_the_crossing_s_identities_are_right_before_any_nudge(request, form):
    synthetic, _, group = request.getfixturevalue(f"crossing_{form}")
    result = score(synthetic.truth, group)
    assert result.id_switches == 0 and result.identities_per_person == {0: 1, 1: 1, 2: 1}, result


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_a_nudge_of_every_keypoint_leaves_the_ids(crossing_keypoints, seed):
    synthetic, root, before = crossing_keypoints
    session = load_session(synthetic.path)
    stored = session.keypoints
    # The session's keypoints as its reader gives them (float32), every one nudged: the JSON files,
    # rounded to 0.001, could not hold a change of 2e-4.
    session.keypoints = nudged_keypoints(stored, NUDGE, np.random.default_rng(seed))
    changed = session.keypoints != stored
    assert changed[np.isfinite(stored)].mean() > 0.9 and changed[..., 2][stored[..., 2] > 0].mean() > 0.9
    assert_same_people(before, persons_round(session, root / f"store-{seed}"))


@pytest.fixture(scope="module")
def crossing_heatmaps(tmp_path_factory):
    """A full-frame heatmap session of three people, persons 0 and 1 crossing 0.3 m apart, its maps
    stored as float32 (float16 holds no change of 2e-4), and its round."""
    root = tmp_path_factory.mktemp("nudged-heatmaps")
    synthetic = make_multiperson_session(root / "crossing", num_frames=20, num_people=3, form="heatmaps",
                                         min_separation=0.3)
    rewrite_heatmaps(synthetic)
    return synthetic, root, persons_round(load_session(synthetic.path), root / "store")


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_a_nudge_of_every_heatmap_logit_leaves_the_ids(crossing_heatmaps, seed):
    synthetic, root, before = crossing_heatmaps
    nudged = dataclasses.replace(synthetic, path=root / f"nudged-{seed}")
    shutil.copytree(synthetic.path, nudged.path)
    rewrite_heatmaps(nudged, lambda heatmaps: nudged_logits(heatmaps, NUDGE, np.random.default_rng(seed)))
    after = persons_round(load_session(nudged.path), root / f"store-{seed}")
    assert_same_people(before, after)
    # The same 2D people in every view. A joint of one may differ: where two people's same joints
    # are about two cells apart in a view, the weaker is a local maximum of the float16 maps (as
    # written) only by a tie with the cell between them, which any nudge breaks one way or the other.
    people = [np.isfinite(group["keypoints2d"][:]).any(axis=(-1, -2)) for group in (before, after)]
    np.testing.assert_array_equal(people[1], people[0])
    joints = [np.isfinite(group["keypoints2d"][:]).all(-1) for group in (before, after)]
    assert (joints[1] != joints[0]).sum() <= 1
