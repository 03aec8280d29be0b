"""Training on every person of a round: the training set, the personalisation targets and crops and
the single-view samples of a hand-written two-person video round (each person's own crops, a person
absent from a frame, a person missing from a view) and of its one-subject twin."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import zarr
from tests.conftest import FAST_PERSONALIZE, write_noise_video_session

import harvest_tasks.products.personalize.rounds as rounds
from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.geometry.crops import crop_affine, warp
from harvest_tasks.heatmaps.video.opening import open_frames
from harvest_tasks.products.exports import ExportError, export_training_set, open_training_set
from harvest_tasks.products.personalize import PersonalizeConfig, personalize_round, view_annotations
from harvest_tasks.products.personalize.targets import training_weights
from harvest_tasks.products.single_view import camera_targets, root_indices, single_view_samples
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.done import mark_done
from harvest_tasks.store.layout import open_session, require_array, round_group
from harvest_tasks.synthetic.scenes import person_roi, walking_sequence
from storage_schemas.configs import PipelineConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
J = SKELETON.num_joints
F, P, C, K = 12, 2, 4, 2  # frames, people, cameras, crop slots per view
IDS = (1, 0)  # ids are 0..P-1, each once: these in another order than the person axis
ABSENT = (5, 1)  # (frame, person): person 1 has left in frame 5
UNSEEN = (0, 1, 3)  # (frame, person, camera): frame 0, person 1 is not in camera 3
RIG = random_rig(4, radius=4.5, height=1.6, size=(320, 240), focal=180.0, seed=1, target=(0.0, 0.0, 0.9))


def _people(rng):
    """Every array of the two-person round, by hand: person 0 in every frame and view, person 1
    absent in ABSENT and missing from a view in UNSEEN; in camera 0 the crop slots are swapped."""
    mean = np.stack([walking_sequence(F, 30.0, SKELETON, seed=s) for s in (0, 5)], axis=1)  # (F, P, J, 3)
    pixels = np.moveaxis(RIG.project(mean), 0, 2)  # (F, P, C, J, 2)
    members = np.broadcast_to(np.arange(P, dtype=np.int16)[None, :, None], (F, P, C)).copy()
    members[:, :, 0] = members[:, ::-1, 0]
    present = np.ones((F, P), bool)
    present[ABSENT] = False
    members[ABSENT] = -1
    members[UNSEEN] = -1
    mean[ABSENT] = np.nan
    crop_rois = np.full((F, C, K, 2, 3), np.nan)
    peaks = np.full((F, P, C, J, 3), np.nan)
    for f, p, c in np.argwhere(members >= 0):
        crop_rois[f, c, members[f, p, c]] = person_roi(pixels[f, p, c], 64)
        peaks[f, p, c] = np.concatenate([pixels[f, p, c] + rng.normal(0, 2.0, (J, 2)), rng.uniform(0.2, 1, (J, 1))], -1)
    selected = (rng.random((F, P, J)) < 0.7) & present[..., None]
    return {"mean": mean.astype(np.float32), "cov": np.broadcast_to(0.01 * np.eye(3), (F, P, J, 3, 3)).copy(),
            "selected": selected, "selection_weight": selected.astype(np.float32),  # soft_band 0's weights
            "peaks": peaks.astype(np.float32), "present": present, "members": members,
            "crop_rois": crop_rois, "persons": np.array([[IDS[0], 0, F - 1, F], [IDS[1], 0, F - 1, F - 1]], np.int64)}


def _write_round(store, session, arrays, heatmaps_shape):
    group = open_session(store, session.session_id, joint_names=list(SKELETON.joint_names), camera_names=RIG.names,
                         skeleton=SKELETON.model_dump(mode="json"))
    r = round_group(group, 0)
    for name, values in arrays.items():
        require_array(r, name, values.shape, values.dtype, F)[:] = values
    # never written: the exports only read their heatmap size
    require_array(r, "crop_heatmaps" if "crop_rois" in arrays else "heatmaps", heatmaps_shape, np.float16, F)
    for stage in ("ps", "selection"):
        mark_done(r, stage, 1, 0)
    r.attrs.update({"heatmap_model": "hourglass", "frame_start": 0, "frame_stop": F,
                    "evidence": "video-people" if "crop_rois" in arrays else "subject"})
    return r


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    """The session's videos, the two-person round (store "two") and its person 0 as a one-subject
    round (store "one": `rois`, a person axis of 1)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("every-person")
    rng = np.random.default_rng(0)
    session = load_session(write_noise_video_session(root / "tiny", RIG, F, rng))
    arrays = _people(rng)
    two = _write_round(str(root / "two"), session, arrays, (F, C, K, J, 64, 64))
    rois = np.take_along_axis(arrays["crop_rois"], arrays["members"][:, 0, :, None, None, None].astype(int), 2)[:, :, 0]
    one_arrays = {name: arrays[name][:, :1] for name in ("mean", "cov", "selected", "selection_weight", "peaks",
                                                             "present")}
    one = _write_round(str(root / "one"), session, {**one_arrays, "rois": rois}, (F, C, J, 64, 64))
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    images = np.stack([s.read(range(F), channels="bgr") for s in sources], axis=1)  # (F, C, H, W, 3)
    for s in sources:
        s.close()
    return {"session": session, "arrays": arrays, "two": two, "one": one, "root": root, "images": images}


def _roi(arrays, f, p, c):
    """The person's own crop in a view (its member slot), NaN where it is not in it."""
    slot = arrays["members"][f, p, c]
    return arrays["crop_rois"][f, c, slot] if slot >= 0 else np.full((2, 3), np.nan)


def _crop(images, f, c, roi, size, context=1.0):
    """The RGB (context) crop of a view through an image -> heatmap affine, as the model saw it."""
    m = crop_affine(roi, size, 64, 0.5)
    side = int(round(size * context))
    m[:, 2] += (side - size) / 2
    return cv2.cvtColor(warp(images[f, c], m, side), cv2.COLOR_BGR2RGB)


@pytest.mark.slow
def test_training_set_holds_every_persons_crops_and_targets(rooms, tmp_path):
    session, arrays, images = rooms["session"], rooms["arrays"], rooms["images"]
    group = open_training_set(export_training_set(str(rooms["root"] / "two"), session, tmp_path / "t.zarr"))
    crops, targets, mask, rois = group["crops"][:], group["targets"][:], group["mask"][:], group["rois"][:]
    assert crops.shape == (F, C, P, 256, 256, 3)
    assert targets.shape == (F, C, P, J, 2)
    assert mask.shape == (F, C, P, J)
    assert group["crop_affine"].shape == (F, C, P, 2, 3)
    assert group["person_ids"][:].tolist() == list(IDS)
    pixels = np.moveaxis(RIG.project(np.nan_to_num(arrays["mean"].astype(np.float64))), 0, 2)  # (F, P, C, J, 2)
    for f in range(F):
        for c in range(C):
            for p in range(P):
                roi = _roi(arrays, f, p, c)
                if np.isnan(roi).any():  # absent, or not in this view: nothing to train on, no crop
                    assert np.isnan(rois[f, c, p]).all() and np.isnan(targets[f, c, p]).all()
                    assert not mask[f, c, p].any() and not crops[f, c, p].any()
                    continue
                np.testing.assert_array_equal(rois[f, c, p], roi)
                np.testing.assert_array_equal(crops[f, c, p], _crop(images, f, c, roi, 256))
                expected = apply_affine(roi, pixels[f, p, c])
                inside = ((expected >= -0.5) & (expected <= 63.5)).all(-1)
                np.testing.assert_allclose(targets[f, c, p], expected, atol=1e-3)
                np.testing.assert_array_equal(mask[f, c, p], arrays["selected"][f, p] & inside)
            if arrays["members"][f, 1, c] >= 0:
                assert not np.array_equal(crops[f, c, 0], crops[f, c, 1])  # each person's own crop
    assert not mask[ABSENT[0], :, ABSENT[1]].any()
    assert mask[:, :, 1].sum() > 0.5 * mask[:, :, 0].sum() > 0


@pytest.mark.slow
def test_one_subject_training_set_is_person_zero_of_the_two(rooms, tmp_path):
    session = rooms["session"]
    one = open_training_set(export_training_set(str(rooms["root"] / "one"), session, tmp_path / "one.zarr"))
    two = open_training_set(export_training_set(str(rooms["root"] / "two"), session, tmp_path / "two.zarr"))
    assert one["crops"].shape == (F, C, 1, 256, 256, 3)
    assert one["person_ids"][:].tolist() == [0]  # a round without a persons table
    for name in ("crops", "targets", "mask", "weight", "rois", "crop_affine"):
        np.testing.assert_array_equal(one[name][:], two[name][:, :, :1])


@pytest.mark.parametrize("old", [1, 2])  # 1: no person axis, 2: no weights
def test_older_training_set_format_is_refused(tmp_path, old):
    zarr.open_group(str(tmp_path / "old.zarr"), mode="w").attrs["harvest_training_set"] = old
    with pytest.raises(ExportError, match=f"training set of format {old}, this Harvest reads format 3") as err:
        open_training_set(tmp_path / "old.zarr")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("arm", ["ps-sel", "hm"])
def test_annotations_are_every_persons_in_its_own_crops(rooms, arm):
    arrays, two = rooms["arrays"], rooms["two"]
    ann = view_annotations(two, RIG, np.arange(F), arm, 64)
    rows = [(f, p) for f in range(F) for p in range(P) if arrays["present"][f, p]]
    assert list(zip(ann.frames.tolist(), ann.persons.tolist())) == rows
    total = 0
    for p in range(P):
        mine = ann.persons == p
        frames = ann.frames[mine]
        rois = np.stack([[_roi(arrays, f, p, c) for c in range(C)] for f in frames])
        np.testing.assert_array_equal(ann.rois[mine], rois)
        if arm == "ps-sel":
            points = np.moveaxis(RIG.project(arrays["mean"][frames, p].astype(np.float64)), 0, 1)
            chosen = arrays["selected"][frames, p][:, None]
        else:
            points, chosen = arrays["peaks"][frames, p, ..., :2].astype(np.float64), True
        expected = apply_affine(rois[:, :, None], points)  # (rows, C, J, 2): NaN where the person is not seen
        inside = ((expected >= -0.5) & (expected <= 63.5)).all(-1)
        np.testing.assert_array_equal(ann.mask[mine], inside & chosen)
        np.testing.assert_allclose(ann.uv[mine][ann.mask[mine]], expected[inside & chosen], atol=1e-3)
        total += int((inside & chosen).sum())
    assert ann.count == total > 0
    f, p, c = UNSEEN
    assert not ann.mask[(ann.frames == f) & (ann.persons == p), c].any()


@pytest.mark.slow
def test_personalisation_fine_tunes_on_every_persons_crops(rooms, monkeypatch):
    session, images, two = rooms["session"], rooms["images"], rooms["two"]
    seen = []
    monkeypatch.setattr(rounds, "fine_tune", lambda module, data, *args, **kwargs: seen.append(data) or {})
    store, pconfig = str(rooms["root"] / "two"), PersonalizeConfig(**FAST_PERSONALIZE)
    result = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    train = np.array(result.train_frames)
    assert train.tolist() == [0, 5]
    ann = view_annotations(two, RIG, train, pconfig.arm, 64,
                           weights=training_weights(two, train, PipelineConfig().selection))
    assert ann.persons.tolist() == [0, 1, 0]  # person 1 is absent in frame 5
    keep = ann.mask.any(-1)  # (rows, C): the views with a target
    data = seen[0]
    assert len(data) == int(keep.sum()) == result.figures["views"]
    for n, (row, c) in enumerate(np.argwhere(keep)):
        roi = ann.rois[row, c]
        np.testing.assert_array_equal(data.contexts[n], _crop(images, ann.frames[row], c, roi, 256, pconfig.context))
        np.testing.assert_array_equal(data.weight[n], ann.weight[row, c])
    assert not keep[1, UNSEEN[2]]  # person 1 is not in camera 3 in frame 0

    # the key holds every person's annotations: another selection of person 1 is another model
    assert personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu").reused
    selected = two["selected"][:]
    two["selected"][:] = np.where(np.arange(P)[None, :, None] == 1, ~selected, selected)
    try:
        other = personalize_round(session, store, PipelineConfig(), 0, pconfig, device="cpu")
    finally:
        two["selected"][:] = selected
    assert other.key != result.key and not other.reused


def test_single_view_samples_are_every_persons_views(rooms):
    session, arrays, images = rooms["session"], rooms["arrays"], rooms["images"]
    frames = np.array([0, 5, 7])
    data = single_view_samples(session, str(rooms["root"] / "two"), 0, frames=frames)
    expected = []  # (frame, camera, person, targets, mask) in the samples' order: frame, person, view
    for f in frames:
        for p in np.flatnonzero(arrays["present"][f]):
            rois = np.stack([_roi(arrays, f, p, c) for c in range(C)])[None]
            xyz, ok = camera_targets(session, arrays["mean"][f, p][None].astype(np.float64), rois, 256, 64, 0.5,
                                     root_indices(SKELETON.joint_names))
            for c in np.flatnonzero((ok & arrays["selected"][f, p][None, None]).any(-1)[0]):
                expected.append((f, c, p, xyz[0, c], ok[0, c] & arrays["selected"][f, p]))
    assert len(data) == len(expected) > 0
    assert sorted({e[2] for e in expected}) == [0, 1]
    assert data.frames.tolist() == [e[0] for e in expected]
    assert data.cameras.tolist() == [e[1] for e in expected]
    for n, (f, c, p, xyz, mask) in enumerate(expected):
        np.testing.assert_array_equal(data.mask[n], mask)
        np.testing.assert_allclose(data.xyz[n][mask], xyz[mask], atol=1e-6)
        np.testing.assert_array_equal(data.contexts[n], _crop(images, f, c, _roi(arrays, f, p, c), 256, 1.5))
