"""The bound of the coarse-to-fine path (harvest_tasks/ps/frame.py, frame_unaries) at coarse strides
2 and 4: its means and per-joint uncertainties against exact dense inference on `harvest bench ps`'s
synthetic frames, and both modes of a frame whose evidence is bimodal kept."""

import numpy as np
import pytest
import torch

from bench.bench_ps import STRIDES, deviations, synthetic_frames
from harvest_tasks.fusion.grid import voxel_centres
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.ps.frame import fine_cells, frame_marginals, frame_unaries, harvest_frame
from harvest_tasks.synthetic import scenes as synthetic
from storage_schemas.configs import FusionConfig, PSConfig, exact_dense
from storage_schemas.skeleton import load_skeleton

pytestmark = pytest.mark.slow  # exact dense inference at 64^3 in float64: about a second a frame

# The documented bound (docs/method.md, Fast exact inference), mm, at every stride of STRIDES. Measured
# on the bench's 20 frames: means 1.23 mm (stride 2) and 0.59 mm (stride 4) at worst, 0.0003 mm
# at the median; uncertainties 0.12 and 0.07 mm at worst, 0.0001 mm at the median.
MEANS_MAX_MM, MEANS_MEDIAN_MM = 2.0, 0.01
UNCERTAINTY_MAX_MM, UNCERTAINTY_MEDIAN_MM = 0.25, 0.01
# The bench's worst frames of its 20: 19 for the means at both strides and for the uncertainty at
# stride 2, 12 for the uncertainty at stride 4, 2 the next after them at stride 4.
BENCH_FRAMES = (2, 12, 19)


def as_tensors(frame, dtype):
    """One frame of `synthetic_frames` -> heatmaps (C, J, H, W), rois (C, 2, 3), cube (4,) of `dtype`."""
    return tuple(torch.as_tensor(np.asarray(part), dtype=dtype) for part in frame)


def solve(rig, skeleton, frame, limb_lengths, fusion, ps, dtype=torch.float32):
    """harvest_frame of one frame of `synthetic_frames` with `fusion` and `ps`, in `dtype`."""
    cameras = fusion_cameras(rig, torch.device("cpu"), dtype)
    heatmaps, rois, cube = as_tensors(frame, dtype)
    return harvest_frame(heatmaps, rois, cameras, cube, skeleton.parents, limb_lengths, fusion, ps)


@pytest.fixture(scope="module")
def bench_frames():
    """The bench's frames BENCH_FRAMES with their exact dense inference (float64)."""
    rig, skeleton, frames, limb_lengths = synthetic_frames(max(BENCH_FRAMES) + 1, 4)
    chosen = [frames[index] for index in BENCH_FRAMES]
    exact = [solve(rig, skeleton, frame, limb_lengths, *exact_dense(FusionConfig(), PSConfig()), torch.float64)
             for frame in chosen]
    return rig, skeleton, chosen, limb_lengths, exact


def mirrored_in_two_views():
    """A frame whose left and right joints trade places in views 0 and 1 of 4: two poses, the true
    one and its mirror, each fit every limb (the synthetic body is symmetric) and each agree with
    two views. Returns the rig, the skeleton, the frame as synthetic_frames gives one, the limb
    lengths (J,), the true joints (J, 3) and each joint's mirror partner (J,)."""
    skeleton = load_skeleton("coco17")
    rng = np.random.default_rng(0)
    rig = random_rig(4, radius=4.5, height=1.6, seed=0, target=(0.0, 0.0, 0.9))
    truth = synthetic.walking_sequence(1, 30.0, skeleton, seed=0)[0]
    pixels = rig.project(truth)
    failures = synthetic.DetectorFailures(outlier=0, swap=0, miss=0, second_peak=0)
    rois = np.stack([synthetic.person_roi(pixels[c], 64) for c in range(4)])
    heatmaps = np.stack([
        synthetic.render_heatmaps(synthetic.apply_affine(rois[c], pixels[c]), 64, skeleton, failures, rng)
        for c in range(4)]).astype(np.float32)
    partner = np.arange(skeleton.num_joints)
    for left, right in skeleton.symmetric_pairs:
        i, j = skeleton.index(left), skeleton.index(right)
        partner[i], partner[j] = j, i
    heatmaps[:2] = heatmaps[:2, partner]
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    limb_lengths = np.array([np.linalg.norm(truth[j] - truth[p]) if p >= 0 else np.nan
                             for j, p in enumerate(skeleton.parents)])
    return rig, skeleton, (heatmaps, rois, np.array([*((lo + hi) / 2), 2.2])), limb_lengths, truth, partner


@pytest.mark.parametrize("stride", STRIDES)
def test_the_coarse_to_fine_path_keeps_its_bound_on_the_bench_frames(bench_frames, stride):
    rig, skeleton, frames, limb_lengths, exact = bench_frames
    fusion = FusionConfig(coarse_stride=stride)
    fast = [solve(rig, skeleton, frame, limb_lengths, fusion, PSConfig()) for frame in frames]
    found = deviations(np.stack([f.mean for f in fast]), np.stack([f.covariance for f in fast]),
                       np.stack([e.mean for e in exact]), np.stack([e.covariance for e in exact]))
    assert found["means_max_mm"] < MEANS_MAX_MM and found["means_median_mm"] < MEANS_MEDIAN_MM, found
    assert found["uncertainty_max_mm"] < UNCERTAINTY_MAX_MM, found
    assert found["uncertainty_median_mm"] < UNCERTAINTY_MEDIAN_MM, found


@pytest.fixture(scope="module")
def mirrored():
    """mirrored_in_two_views with its exact dense inference: the whole-grid marginals (J, G, G, G)
    and the frame's FrameMarginals."""
    rig, skeleton, frame, limb_lengths, truth, partner = mirrored_in_two_views()
    exact_fusion, exact_ps = exact_dense(FusionConfig(), PSConfig())
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    heatmaps, rois, cube = as_tensors(frame, torch.float64)
    lengths = torch.as_tensor(np.nan_to_num(limb_lengths) / (2.2 / 64))
    unaries = frame_unaries(heatmaps, rois, cameras, cube, skeleton.parents, lengths, exact_fusion, exact_ps)
    dense = torch.stack([w.values for w in frame_marginals(unaries, skeleton.parents, lengths, exact_ps)])
    exact = solve(rig, skeleton, frame, limb_lengths, exact_fusion, exact_ps, torch.float64)
    return rig, skeleton, frame, limb_lengths, truth, partner, dense, exact


def test_the_mirrored_frame_is_bimodal(mirrored):
    """Its exact marginals hold mass near the true joint and near its mirror partner, for the
    joints whose two are far apart: the frame the next test needs."""
    _, skeleton, frame, _, truth, partner, dense, _ = mirrored
    centres = voxel_centres(torch.as_tensor(frame[2]), 64)
    for joint in np.flatnonzero(np.linalg.norm(truth - truth[partner], axis=-1) > 0.3):
        share = dense[joint] / dense[joint].sum()
        for position in (truth[joint], truth[partner[joint]]):
            near = (centres - torch.as_tensor(position)).norm(dim=-1) < 0.1
            assert share[near].sum() > 0.01, (skeleton.joint_names[joint], position)


@pytest.mark.parametrize("stride", STRIDES)
def test_pruning_keeps_both_modes_of_a_frame_mirrored_in_two_views(mirrored, stride):
    rig, skeleton, frame, limb_lengths, truth, partner, _, exact = mirrored
    fusion = FusionConfig(coarse_stride=stride)
    heatmaps, rois, cube = as_tensors(frame, torch.float32)
    lengths = torch.as_tensor(np.nan_to_num(limb_lengths) / (2.2 / 64))
    unaries = frame_unaries(heatmaps, rois, fusion_cameras(rig, torch.device("cpu")), cube, skeleton.parents,
                            lengths, fusion, PSConfig())
    centre, side = frame[2][:3], frame[2][3]
    voxels = np.floor((truth - (centre - side / 2)) / (side / 64)).astype(int)  # (J, 3) grid indices
    for joint in np.flatnonzero(np.linalg.norm(truth - truth[partner], axis=-1) > 0.3):  # 9 voxels and more apart
        for voxel in (voxels[joint], voxels[partner[joint]]):
            assert unaries[(joint, *voxel)] > 0, (skeleton.joint_names[joint], voxel)  # evaluated at both modes
    fast = solve(rig, skeleton, frame, limb_lengths, fusion, PSConfig())
    found = deviations(fast.mean[None], fast.covariance[None], exact.mean[None], exact.covariance[None])
    assert found["means_max_mm"] < MEANS_MAX_MM and found["uncertainty_max_mm"] < UNCERTAINTY_MAX_MM, found


def _cells(rig, skeleton, frame, limb_lengths, fusion):
    heatmaps, rois, cube = as_tensors(frame, torch.float32)
    lengths = torch.as_tensor(np.nan_to_num(limb_lengths) / (float(cube[3]) / fusion.grid_size))
    return fine_cells(heatmaps, rois, fusion_cameras(rig, torch.device("cpu")), cube, skeleton.parents, lengths,
                      fusion, PSConfig())


@pytest.mark.parametrize("stride", STRIDES)
def test_the_windowed_coarse_pass_keeps_the_cells_of_whole_grid_messages(bench_frames, mirrored, stride):
    """The coarse pass's windowed messages (fusion.coarse_message_tolerance, coarse_unary_threshold)
    choose exactly the fine cells that whole-grid messages choose: on the bench's worst frames and
    on the mirrored frame, whose weak mode is what the coarse pass is there to find."""
    rig, skeleton, frames, limb_lengths, _ = bench_frames
    windowed = FusionConfig(coarse_stride=stride)
    assert windowed.coarse_message_tolerance > 0 and windowed.coarse_unary_threshold > 0  # the defaults window
    whole_grid = windowed.model_copy(update={"coarse_message_tolerance": 0.0, "coarse_unary_threshold": 0.0})
    mirrored_rig, mirrored_skeleton, mirrored_frame, mirrored_lengths = mirrored[:4]
    cases = [(rig, skeleton, frame, limb_lengths) for frame in frames]
    cases.append((mirrored_rig, mirrored_skeleton, mirrored_frame, mirrored_lengths))
    for case in cases:
        chosen, reference = _cells(*case, windowed), _cells(*case, whole_grid)
        assert reference.any()
        assert torch.equal(chosen, reference), (int((chosen & ~reference).sum()), int((reference & ~chosen).sum()))
