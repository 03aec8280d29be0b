"""Personalisation's hold-out: the held-out frames never reach the training set (its frames, and the
ps-sel selection ranked over the fine-tune frames only), and the held-out figures (per-joint LOCO,
camera agreement, limb-length stability) with known answers on tiny synthetic rounds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import FAST_PERSONALIZE

import harvest_tasks.products.personalize.rounds as rounds
from harvest_tasks.products.personalize import (
    PersonalizeConfig,
    PersonalizeResult,
    camera_agreement_errors,
    heldout_figures,
    limb_stability_pct,
    personalize_round,
    split_frames,
    training_selection,
    view_annotations,
)
from harvest_tasks.products.rounds import read_finished_persons
from harvest_tasks.selection.rules import covariance_uncertainty, select_most_confident, selection_weights
from storage_schemas.configs import PipelineConfig, SelectionConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
J = SKELETON.num_joints
# Blocks of 6 frames, alternate ones held out, no subsampling: fine-tune frames 0-5 and 12-17.
SPLIT = {**FAST_PERSONALIZE, "max_train_frames": None}


def _confident_heldout(group, num_frames: int, heldout: np.ndarray) -> np.ndarray:
    """Covariances that make the held-out frames the most confident of every joint type, and the
    stored selection the selection stage would rank from them over every frame: (F, J) bool."""
    scale = np.linspace(1.0, 2.0, num_frames)  # later frames less sure, ...
    scale[heldout] = 1e-3 * (1 + np.arange(len(heldout)))  # ... held-out frames surest of all
    cov = (scale[:, None, None, None, None] * 1e-4 * np.eye(3)).repeat(J, axis=2).astype(np.float32)
    group["round-0/cov"][:] = cov
    stored = select_most_confident(covariance_uncertainty(cov[:, 0].astype(np.float64)), 0.7)
    group["round-0/selected"][:] = stored[:, None]
    return stored


def _spy(monkeypatch):
    """Capture every `view_annotations` call of a personalisation round and its training set,
    with the fine-tuning itself skipped."""
    seen = {"calls": [], "sets": []}
    real = rounds.view_annotations

    def view_annotations(group, rig, frames, arm, *args, **kwargs):
        seen["calls"].append({"frames": np.asarray(frames).copy(), "weights": kwargs.get("weights")})
        return real(group, rig, frames, arm, *args, **kwargs)

    monkeypatch.setattr(rounds, "view_annotations", view_annotations)
    monkeypatch.setattr(rounds, "fine_tune", lambda module, data, *a, **k: seen["sets"].append(data) or {})
    return seen


@pytest.mark.slow
def test_training_set_holds_fine_tune_frames_only_and_their_own_selection(tiny_round, monkeypatch):
    session, store, group = tiny_round
    pconfig = PersonalizeConfig(**SPLIT)
    train, heldout = split_frames(24, pconfig)
    assert train.tolist() == [*range(6), *range(12, 18)]
    stored = _confident_heldout(group, 24, heldout)
    # the stored ranking over every frame keeps all 12 held-out frames and only 5 fine-tune frames
    assert (stored[heldout].sum(0) == 12).all() and (stored[train].sum(0) == 5).all()
    seen = _spy(monkeypatch)

    result = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    call = seen["calls"][0]
    assert call["frames"].tolist() == train.tolist()
    assert not set(result.train_frames) & set(result.heldout_frames)
    assert set(result.train_frames) == set(train.tolist())
    uncertainty = covariance_uncertainty(group["round-0/cov"][:][train, 0].astype(np.float64))
    expected = select_most_confident(uncertainty, 0.7)
    weights = selection_weights(uncertainty, 0.7, SelectionConfig().soft_band)
    np.testing.assert_allclose(call["weights"][:, 0], weights)
    assert np.array_equal(weights >= 0.5, expected)
    assert (expected.sum(0) == math.ceil(0.7 * len(train))).all()  # 9 of the 12 fine-tune frames per joint
    assert not np.array_equal(expected, stored[train])
    assert result.selection == {"rule": "covariance_det", "fraction": 0.7, "soft_band": 0.005,
                                "ranked_over": "fine-tune frames", "selected_joints": int(expected.sum()),
                                "weight_sum": round(float(weights.sum()), 3)}
    first = seen["sets"][0]
    # the targets are the fine-tune frames' own weights, in every view they project inside
    ann = view_annotations(group["round-0"], session.rig, train, "ps-sel", first.heatmap_size,
                           weights=weights[:, None])
    keep = ann.mask.reshape(-1, J).any(-1)
    np.testing.assert_array_equal(first.weight, ann.weight.reshape(-1, J)[keep])
    assert not (ann.mask & ~(weights > 0)[:, None]).any()
    np.testing.assert_allclose(ann.weight, np.where(ann.mask, weights[:, None], 0.0), rtol=1e-6)

    # whatever the held-out frames hold, the training set is the same (the key changes: cov is hashed)
    cov = group["round-0/cov"][:]
    cov[heldout] = np.float32(1e-2) * np.eye(3, dtype=np.float32)
    group["round-0/cov"][:] = cov
    group["round-0/selected"][:] = select_most_confident(covariance_uncertainty(cov[:, 0].astype(np.float64)), 0.7)[:, None]
    again = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    assert not again.reused and again.key != result.key
    second = seen["sets"][1]
    np.testing.assert_array_equal(second.weight, first.weight)
    np.testing.assert_array_equal(second.points, first.points)
    np.testing.assert_array_equal(second.contexts, first.contexts)


def test_record_round_trips_with_its_selection(tiny_round, monkeypatch):
    session, store, _ = tiny_round
    _spy(monkeypatch)
    pconfig = PersonalizeConfig(**FAST_PERSONALIZE)
    result = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    record = json.loads((Path(store) / "tiny.models" / f"round-1-{result.key}.json").read_text())
    assert record["selection"] == result.selection
    assert PersonalizeResult(**{k: v for k, v in record.items() if k != "config"}) == result
    again = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    assert again.reused and again.selection == result.selection


def test_training_selection_ranks_each_person_over_its_present_frames(tiny_round):
    _, _, group = tiny_round
    r = group["round-0"]
    frames = np.array([0, 2, 4, 6, 8, 10])
    cov = r["cov"][:].astype(np.float64)
    cov[frames[::-1], 0] *= np.arange(1, 7)[:, None, None, None]  # the later of `frames`, the surer
    cov[4, 0, 3] = np.nan  # an empty joint is never selected
    r["cov"][:] = cov.astype(np.float32)
    chosen = training_selection(r, frames, SelectionConfig(fraction=0.5))
    assert chosen.shape == (6, 1, J)
    expected = np.zeros((6, J), bool)
    expected[3:] = True  # frames 6, 8, 10: the surest half
    np.testing.assert_array_equal(chosen[:, 0], expected)
    assert training_selection(r, frames, SelectionConfig(rule="all"))[:, 0].sum() == 6 * J - 1
    assert training_selection(r, frames, SelectionConfig(rule="heatmap_max", fraction=0.5))[:, 0].sum(0).tolist() == [3] * J


# --------------------------------------------------------------------------- held-out figures

def _exact_peaks(rig, mean):
    """(F, C, J, 3) the exact projections of `mean` (F, J, 3), score 1."""
    pixels = np.moveaxis(rig.project(mean), 0, 1)
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1)


def test_camera_agreement_is_zero_for_one_point_and_grows_in_the_pairs_of_a_shifted_view(rig):
    from harvest_tasks.synthetic.scenes import walking_sequence

    mean = walking_sequence(5, 30.0, SKELETON, seed=3)
    peaks = _exact_peaks(rig, mean)
    agreement = camera_agreement_errors(rig, peaks)
    assert agreement.shape == (5, 6, J)  # 4 cameras: 6 pairs
    assert np.nanmax(agreement) < 1e-3
    shifted = peaks.copy()
    shifted[:, 0, :, :2] += np.array([6.0, -8.0])  # camera 0 off by 10 px
    agreement = camera_agreement_errors(rig, shifted)
    with_zero = [0, 1, 2]  # (0, 1), (0, 2), (0, 3) in combinations order
    assert np.nanmax(agreement[:, 3:]) < 1e-3
    assert (agreement[:, with_zero] > 0.1).all() and (agreement[:, with_zero] < 10).all()
    shifted[2, 1, 4] = np.nan  # no peak in camera 1: the pairs with it have no figure there
    agreement = camera_agreement_errors(rig, shifted)
    assert np.isnan(agreement[2, [0, 3, 4], 4]).all() and np.isfinite(agreement[2, [1, 2, 5], 4]).all()


def test_limb_stability_known_answer(tiny_round):
    session, store, group = tiny_round
    data = read_finished_persons(store, session.session_id, 0)[0]
    parent, child = data.edges[0]
    mean = data.mean.copy()
    bone = mean[:, child] - mean[:, parent]
    length = np.linalg.norm(bone, axis=-1)
    # the first limb 1.0 or 1.2 world units long on alternate frames; frame 5 lost
    target = np.where(np.arange(len(mean)) % 2 == 0, 1.0, 1.2)
    mean[:, child] = mean[:, parent] + bone * (target / length)[:, None]
    mean[5, child] = np.nan
    data.mean = mean
    frames = np.array([0, 1, 2, 3, 5])
    stability = limb_stability_pct(data, frames)
    limb = f"{data.joint_names[parent]}-{data.joint_names[child]}"
    lengths = np.array([1.0, 1.2, 1.0, 1.2])
    assert stability[limb] == pytest.approx(100 * lengths.std() / np.median(lengths), abs=1e-3)
    assert set(stability) == {f"{data.joint_names[p]}-{data.joint_names[c]}" for p, c in data.edges}
    assert limb_stability_pct(data, np.array([5, 0]))[limb] is None  # one finite length


def test_heldout_figures_per_joint_limb_and_agreement_on_a_tiny_round(tiny_round):
    session, store, group = tiny_round
    r = group["round-0"]
    mean = r["mean"][:][:, 0].astype(np.float64)
    r["peaks"][:] = _exact_peaks(session.rig, mean)[:, None].astype(np.float32)
    frames = np.arange(6, 12)
    figures = heldout_figures(session, store, 0, frames, loco=False)
    joints, limbs = list(SKELETON.joint_names), {f"{SKELETON.joint_names[p]}-{SKELETON.joint_names[c]}"
                                                 for p, c in SKELETON.edge_indices}
    for scope in (figures, figures["persons"][0]):
        assert list(scope["camera_agreement_median_px_per_joint"]) == joints
        assert max(scope["camera_agreement_median_px_per_joint"].values()) < 0.01
        assert scope["camera_agreement_count"] == len(frames) * 6 * J
        assert set(scope["limb_stability_pct"]) == limbs
        assert scope["limb_stability_pct_median"] < 1e-3  # the walking body's limbs are rigid
        assert scope["reprojection_median_px"] < 0.01
    assert figures["frames"] == 6 and figures["persons"][0]["frames"] == 6


@pytest.fixture(scope="module")
def synthetic_round(tmp_path_factory):
    """A synthetic walk (its own heatmaps) harvested from 4 cameras."""
    from harvest_tasks import stages
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    root = tmp_path_factory.mktemp("heldout")
    session = load_session(make_synthetic_session(root / "walk", num_frames=8, seed=2).path)
    stages.run_all_stages(stages.HarvestContext(session, str(root / "store"), PipelineConfig(chunk_frames=8)))
    return session, str(root / "store")


@pytest.mark.slow
def test_heldout_figures_give_leave_one_camera_out_per_joint(synthetic_round):
    session, store = synthetic_round
    figures = heldout_figures(session, store, 0, np.arange(4, 8))
    per_joint = figures["loco_median_px_per_joint"]
    assert list(per_joint) == list(session.skeleton.joint_names)
    finite = [v for v in per_joint.values() if v is not None]
    assert len(finite) == J
    assert min(finite) <= figures["loco_median_px"] <= max(finite)
    assert figures["persons"][0]["loco_median_px_per_joint"] == per_joint  # one person: the pooled figures
    assert figures["camera_agreement_count"] > 0 and figures["camera_agreement_median_px"] >= 0
