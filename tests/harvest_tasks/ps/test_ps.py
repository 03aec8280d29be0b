"""Tests for harvest_tasks.ps: exact sum-product on a skeleton tree over a voxel grid."""

from __future__ import annotations

import math

import pytest
import torch

import harvest_tasks.ps.convolution as convolution
from harvest_tasks.ps import (
    Window,
    ZeroPosteriorError,
    brute_force_marginals,
    marginal_covariance,
    marginal_mean,
    marginal_moments,
    shell_kernel,
    shell_offsets,
    tree_marginal_windows,
    tree_marginals,
    window_moments,
    windows_to_dense,
)
from harvest_tasks.ps.convolution import fft_shell_correlate
from harvest_tasks.ps.direct import direct_shell_correlate
from harvest_tasks.ps.tree import children_lists, leaves_to_root_order, root_to_leaves_order, validate_parents
from harvest_tasks.synthetic.ps_problems import (
    COCO17_PARENTS,
    coco17_pose_voxels,
    limb_lengths_from_pose,
    peaked_unaries,
)


def random_tree(num_joints: int, seed: int) -> tuple[int, ...]:
    """Random labelled tree: joints taken in random order, each attached to an earlier one."""
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(num_joints, generator=generator).tolist()
    parents = [-1] * num_joints
    for position in range(1, num_joints):
        parents[order[position]] = order[int(torch.randint(0, position, (1,), generator=generator))]
    return tuple(parents)


TREES = {
    "chain4": (-1, 0, 1, 2),
    "star4": (-1, 0, 0, 0),
    "rooted_in_middle4": (1, -1, 1, 2),
    "chain3": (-1, 0, 1),
    "branch3": (2, 2, -1),
    "random4a": random_tree(4, seed=1),
    "random4b": random_tree(4, seed=4),
    "random3": random_tree(3, seed=3),
}


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def random_problem(parents, grid, seed, dtype=torch.float64):
    generator = torch.Generator().manual_seed(seed)
    unaries = torch.rand((len(parents), grid, grid, grid), generator=generator, dtype=dtype) ** 3
    limb_lengths = 1.0 + 1.5 * torch.rand(len(parents), generator=generator, dtype=torch.float64)
    return unaries, limb_lengths


# --- exactness against enumeration -------------------------------------------------------------


@pytest.mark.parametrize("eps", [0.5, 1.0])
@pytest.mark.parametrize("tree", list(TREES))
def test_fft_and_direct_match_brute_force(tree, eps):
    parents = TREES[tree]
    grid = 3 if len(parents) == 4 else 4  # 27^4 or 64^3 joint states
    for seed in range(2):
        unaries, limb_lengths = random_problem(parents, grid, seed=seed + 10 * len(parents))
        exact = brute_force_marginals(unaries, parents, limb_lengths, eps)
        for method in ("fft", "direct"):
            marginals = tree_marginals(unaries, parents, limb_lengths, eps, method=method)
            assert marginals.shape == unaries.shape
            assert torch.allclose(marginals.sum(dim=(1, 2, 3)), torch.ones(len(parents), dtype=torch.float64))
            assert relative_error(marginals, exact) < 1e-6, method


@pytest.mark.parametrize("tree", ["chain4", "star4", "chain3"])
def test_sparse_path_exact_when_nothing_is_pruned(tree):
    parents = TREES[tree]
    grid = 3 if len(parents) == 4 else 4
    unaries, limb_lengths = random_problem(parents, grid, seed=3)
    exact = brute_force_marginals(unaries, parents, limb_lengths, 1.0)
    marginals = tree_marginals(
        unaries, parents, limb_lengths, 1.0, method="sparse", unary_threshold=0.0, message_tolerance=0.0
    )
    assert relative_error(marginals, exact) < 1e-6


def test_sparse_path_boxes_are_exact_on_compactly_supported_unaries():
    # Unaries vanish outside random sub-boxes, so every window is a proper sub-box of the grid,
    # and the only thing pruned is exact zeros: the windowed result must equal enumeration.
    parents, grid = (-1, 0, 1), 4
    generator = torch.Generator().manual_seed(7)
    for trial in range(4):
        unaries = torch.zeros((3, grid, grid, grid), dtype=torch.float64)
        for joint in range(3):
            lo = torch.randint(0, 2, (3,), generator=generator).tolist()
            hi = [l + int(torch.randint(2, 3, (1,), generator=generator)) for l in lo]
            unaries[joint, lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = 0.5 + 0.5 * torch.rand(
                (hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]), generator=generator, dtype=torch.float64
            )
        limb_lengths = torch.tensor([0.0, 1.5, 1.2], dtype=torch.float64)
        try:
            exact = brute_force_marginals(unaries, parents, limb_lengths, 1.0)
        except ValueError:
            continue  # incompatible draw
        windows = tree_marginal_windows(unaries, parents, limb_lengths, 1.0)
        assert any(w.values.numel() < grid**3 for w in windows)
        assert relative_error(windows_to_dense(windows, (grid,) * 3), exact) < 1e-6


# --- fft vs direct at scale --------------------------------------------------------------------


def coco_problem(grid, seed, voxel_size_mm, **unary_options):
    generator = torch.Generator().manual_seed(seed)
    positions = coco17_pose_voxels(generator, grid, voxel_size_mm=voxel_size_mm)
    limb_lengths = limb_lengths_from_pose(positions, COCO17_PARENTS)
    return peaked_unaries(positions, grid, generator, **unary_options), limb_lengths


def test_fft_matches_direct_on_16_grid_with_coco_tree():
    grid = 16
    unaries, limb_lengths = coco_problem(grid, seed=0, voxel_size_mm=130.0, sigma=1.0, noise_floor=1e-3)
    assert float(limb_lengths[1:].min()) < 2.5
    assert float(limb_lengths.max()) > 3.5  # short and long shells
    # Random limb lengths 2-6 voxels, as in the brief (the pose's own lengths are checked above).
    generator = torch.Generator().manual_seed(1)
    random_lengths = 2.0 + 4.0 * torch.rand(17, generator=generator, dtype=torch.float64)
    for lengths in (limb_lengths, random_lengths):
        fft = tree_marginals(unaries, COCO17_PARENTS, lengths, 1.0, method="fft")
        direct = tree_marginals(unaries, COCO17_PARENTS, lengths, 1.0, method="direct")
        for joint in range(17):
            assert relative_error(fft[joint], direct[joint]) < 1e-6, joint


@pytest.mark.parametrize("axis_wise", [False, True])
def test_fft_correlate_matches_direct_on_arbitrary_output_boxes(axis_wise, monkeypatch):
    monkeypatch.setattr(convolution, "AXIS_WISE_MAX_FILL", 2.0 if axis_wise else 0.0)
    generator = torch.Generator().manual_seed(5)
    cases = [
        ((5, 7, 6), 3.3, (-4, -2, 0), (9, 11, 6)),
        ((9, 4, 8), 2.0, (-3, 0, 2), (12, 7, 5)),
        ((4, 4, 4), 1.0, (0, 0, 0), (4, 4, 4)),
        ((10, 10, 10), 6.5, (-7, 3, -7), (2, 17, 17)),
    ]
    for shape, length, lo, hi in cases:
        belief = torch.rand(shape, generator=generator, dtype=torch.float64)
        expected = direct_shell_correlate(belief, length, 1.0, lo, hi)
        got = fft_shell_correlate(belief, length, 1.0, lo, hi)
        assert got.shape == expected.shape == tuple(h - l for l, h in zip(lo, hi))
        assert relative_error(got, expected) < 1e-10
        assert bool((got >= 0).all())


# --- the fast path ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "unary_options",
    [
        dict(sigma=1.5, noise_floor=1e-4, second_peak_height=0.2),
        dict(sigma=1.0, noise_floor=1e-4, second_peak_height=0.5),
        dict(sigma=1.5, noise_floor=0.0, second_peak_height=0.3),
    ],
)
def test_fast_path_means_match_dense_fft(unary_options):
    grid = 32
    unaries, limb_lengths = coco_problem(grid, seed=3, voxel_size_mm=70.0, **unary_options)
    dense = tree_marginals(unaries, COCO17_PARENTS, limb_lengths, 1.0, method="fft")
    windows = tree_marginal_windows(unaries.float(), COCO17_PARENTS, limb_lengths, 1.0)
    fast_mean, fast_covariance = window_moments(windows)
    dense_mean, dense_covariance = marginal_moments(dense)
    assert float((fast_mean - dense_mean).abs().max()) < 0.03
    assert float((fast_covariance - dense_covariance).abs().max()) < 0.05
    # It must actually be windowed: the marginal windows hold well under the dense volume.
    assert sum(w.values.numel() for w in windows) < 0.5 * 17 * grid**3
    assert all(abs(float(w.values.sum()) - 1.0) < 1e-4 for w in windows)


def test_fast_path_box_bookkeeping_is_exact_on_the_coco_tree():
    # Clean unaries (Gaussian tails only): boxes at 1e-12 of the peak are proper sub-boxes, and with
    # message_tolerance 0 nothing else is pruned, so windows must reproduce dense inference.
    grid = 32
    unaries, limb_lengths = coco_problem(grid, seed=4, voxel_size_mm=70.0, sigma=1.0, noise_floor=0.0)
    dense = tree_marginals(unaries, COCO17_PARENTS, limb_lengths, 1.0, method="fft")
    windows = tree_marginal_windows(
        unaries, COCO17_PARENTS, limb_lengths, 1.0, unary_threshold=1e-12, message_tolerance=0.0
    )
    assert all(w.values.numel() < grid**3 for w in windows)
    assert relative_error(windows_to_dense(windows, (grid,) * 3), dense) < 1e-6


def test_fast_path_falls_back_to_dense_when_pruning_removes_all_agreement():
    # Joint 1's only location compatible with joint 0 is a voxel at 1e-6 of its peak: below the
    # send cut-off, so the windowed pass finds no agreeing pose and must fall back to dense.
    grid = 8
    unaries = torch.zeros((2, grid, grid, grid), dtype=torch.float64)
    unaries[0, 2, 2, 2] = 1.0
    unaries[1, 6, 6, 6] = 1.0
    unaries[1, 2, 2, 5] = 1e-6
    parents, limb_lengths = (-1, 0), (0.0, 3.0)
    dense = tree_marginals(unaries, parents, limb_lengths, 0.5, method="fft")
    assert float(dense[1, 2, 2, 5]) == pytest.approx(1.0)
    sparse = tree_marginals(unaries, parents, limb_lengths, 0.5, method="sparse")
    assert relative_error(sparse, dense) < 1e-9


# --- double counting ----------------------------------------------------------------------------


def naive_full_marginal_downward(unaries, parents, limb_lengths, eps):
    """The published reference code's downward pass: send the parent's full marginal."""
    children = children_lists(parents)
    upward, downward = {}, {}
    for child in leaves_to_root_order(parents):
        if parents[child] != -1:
            belief = unaries[child].clone()
            for k in children[child]:
                belief = belief * upward[k]
            upward[child] = fft_shell_correlate(belief / belief.max(), limb_lengths[child], eps)
    full = {}
    for joint in root_to_leaves_order(parents):
        belief = unaries[joint].clone()
        for k in children[joint]:
            belief = belief * upward[k]
        if joint in downward:
            belief = belief * downward[joint]
        full[joint] = belief / belief.sum()
        for child in children[joint]:
            downward[child] = fft_shell_correlate(full[joint] / full[joint].max(), limb_lengths[child], eps)
    return torch.stack([full[j] for j in range(len(parents))])


def test_sending_the_full_parent_marginal_double_counts_evidence():
    parents = (-1, 0, 1)
    unaries, limb_lengths = random_problem(parents, 4, seed=11)
    limb_lengths = limb_lengths.tolist()
    exact = brute_force_marginals(unaries, parents, limb_lengths, 1.0)
    naive = naive_full_marginal_downward(unaries, parents, limb_lengths, 1.0)
    ours = tree_marginals(unaries, parents, limb_lengths, 1.0)
    assert relative_error(naive[0], exact[0]) < 1e-9  # the root has no downward message: same
    assert relative_error(naive[2], exact[2]) > 1e-2  # the leaf's own evidence counted twice
    assert relative_error(ours, exact) < 1e-9


# --- kernels ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "length, eps, count",
    [
        (1.0, 0.0, 6),  # axis neighbours only
        (1.0, 0.5, 18),  # distances 1 and sqrt(2)
        (1.5, 0.5, 32),  # 1, sqrt(2), sqrt(3), 2: 6 + 12 + 8 + 6
        (0.5, 1.0, 19),  # 0 .. 1.5: the centre, 6 faces, 12 edges; corners (sqrt 3) excluded
        (2.0, 0.0, 6),  # only (+-2, 0, 0) and permutations
        (3.0, 0.0, 30),  # (3,0,0) x6 and (2,2,1) x24
    ],
)
def test_shell_kernel_voxel_counts(length, eps, count):
    kernel = shell_kernel(length, eps)
    radius = math.floor(length + eps)
    assert kernel.shape == (2 * radius + 1,) * 3
    assert int(kernel.sum()) == count
    assert bool((kernel == kernel.flip(0, 1, 2)).all())
    assert bool((kernel == kernel.permute(1, 2, 0)).all())
    assert bool((kernel == kernel.permute(1, 0, 2)).all())


def test_shell_offsets_are_within_bounds():
    for length, eps in [(4.3, 1.0), (2.0, 0.5), (7.0, 1.0)]:
        offsets = shell_offsets(length, eps).to(torch.float64)
        norms = torch.linalg.vector_norm(offsets, dim=1)
        assert bool((norms >= length - eps - 1e-9).all())
        assert bool((norms <= length + eps + 1e-9).all())
        assert len(offsets) == int(shell_kernel(length, eps).sum())


# --- moments ------------------------------------------------------------------------------------


def test_moments_of_a_delta_and_of_two_deltas():
    origin, voxel_size = torch.tensor([100.0, -50.0, 20.0]), 35.0
    marginals = torch.zeros((2, 6, 7, 8), dtype=torch.float64)
    marginals[0, 1, 2, 3] = 0.7  # unnormalised on purpose
    marginals[1, 1, 2, 3] = 1.0
    marginals[1, 4, 0, 5] = 1.0
    mean, covariance = marginal_moments(marginals, origin, voxel_size)
    assert torch.allclose(mean[0], origin.double() + voxel_size * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert torch.allclose(covariance[0], torch.zeros(3, 3, dtype=torch.float64))
    difference = voxel_size * torch.tensor([3.0, -2.0, 2.0], dtype=torch.float64)
    midpoint = origin.double() + voxel_size * torch.tensor([2.5, 1.0, 4.0], dtype=torch.float64)
    assert torch.allclose(mean[1], midpoint)
    assert torch.allclose(covariance[1], torch.outer(difference, difference) / 4)
    assert torch.allclose(marginal_mean(marginals, origin, voxel_size), mean)
    assert torch.allclose(marginal_covariance(marginals, origin, voxel_size), covariance)


def test_window_moments_equal_dense_moments():
    generator = torch.Generator().manual_seed(2)
    grid = (9, 10, 11)
    windows = [
        Window((1, 2, 3), torch.rand((4, 5, 6), generator=generator, dtype=torch.float64)),
        Window((0, 0, 0), torch.rand(grid, generator=generator, dtype=torch.float64)),
    ]
    dense = windows_to_dense(windows, grid)
    for got, expected in zip(window_moments(windows, (1.0, 2.0, 3.0), (10.0, 20.0, 30.0)), marginal_moments(dense, (1.0, 2.0, 3.0), (10.0, 20.0, 30.0))):
        assert torch.allclose(got, expected)


# --- validation ---------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["fft", "direct", "sparse", "brute"])
@pytest.mark.parametrize(
    "corruption, message",
    [
        ("nan", r"joint 1 has NaN"),
        ("inf", r"joint 1 has NaN or infinite"),
        ("negative", r"joint 1 has negative"),
        ("zero", r"joint 1 is all zero"),
    ],
)
def test_bad_unaries_name_the_joint(method, corruption, message):
    unaries, limb_lengths = random_problem((-1, 0, 1), 3, seed=0)
    if corruption == "nan":
        unaries[1, 0, 1, 2] = float("nan")
    elif corruption == "inf":
        unaries[1, 0, 1, 2] = float("inf")
    elif corruption == "negative":
        unaries[1, 2, 2, 2] = -1e-3
    else:
        unaries[1] = 0.0
    run = brute_force_marginals if method == "brute" else (lambda *a: tree_marginals(*a, method=method))
    with pytest.raises(ValueError, match=message):
        run(unaries, (-1, 0, 1), limb_lengths, 1.0)


@pytest.mark.parametrize(
    "parents, limb_lengths, message",
    [
        ((-1, 0, 1), (0.0, 1.0), r"limb_lengths has 2 entries but parents has 3"),
        ((-1, 0, 1, 2), (0.0, 1.0, 1.0, 1.0), r"unaries have 3 joints but parents has 4"),
        ((-1, -1, 1), (0.0, 1.0, 1.0), r"exactly one root"),
        ((2, 0, 1), (1.0, 1.0, 1.0), r"exactly one root"),
        ((-1, 2, 1), (0.0, 1.0, 1.0), r"cycle"),
        ((-1, 0, 5), (0.0, 1.0, 1.0), r"joint 2: parent 5 out of range"),
        ((-1, 0, 1), (0.0, float("nan"), 1.0), r"joint 1: limb length nan"),
        ((-1, 0, 1), (0.0, 1.0, -2.0), r"joint 2: limb length -2.0"),
    ],
)
def test_bad_structure_is_rejected(parents, limb_lengths, message):
    unaries, _ = random_problem((-1, 0, 1), 3, seed=0)
    for method in ("fft", "sparse"):
        with pytest.raises(ValueError, match=message):
            tree_marginals(unaries, parents, limb_lengths, 1.0, method=method)


def test_other_bad_arguments():
    unaries, limb_lengths = random_problem((-1, 0, 1), 3, seed=0)
    with pytest.raises(ValueError, match="eps"):
        tree_marginals(unaries, (-1, 0, 1), limb_lengths, eps=-1.0)
    with pytest.raises(ValueError, match="unknown method"):
        tree_marginals(unaries, (-1, 0, 1), limb_lengths, method="loopy")
    with pytest.raises(ValueError, match=r"shape \(J, X, Y, Z\)"):
        tree_marginals(unaries[0], (-1,), (0.0,))
    with pytest.raises(ValueError, match="max_states"):
        brute_force_marginals(torch.rand(4, 4, 4, 4), (-1, 0, 1, 2), (0.0, 1.0, 1.0, 1.0))


def test_incompatible_unaries_raise_zero_posterior():
    unaries = torch.zeros((2, 6, 6, 6), dtype=torch.float64)
    unaries[0, 0, 0, 0] = 1.0
    unaries[1, 5, 5, 5] = 1.0  # sqrt(75) ~ 8.7 voxels away, limb is 2 +- 1
    for method in ("fft", "direct", "sparse"):
        with pytest.raises(ZeroPosteriorError, match="zero"):
            tree_marginals(unaries, (-1, 0), (0.0, 2.0), 1.0, method=method)


def test_tree_schedules():
    parents = validate_parents(COCO17_PARENTS)
    upward = leaves_to_root_order(parents)
    downward = root_to_leaves_order(parents)
    assert sorted(upward) == sorted(downward) == list(range(17))
    assert downward[0] == 11
    assert upward[-1] == 11
    for joint, parent in enumerate(parents):
        if parent != -1:
            assert upward.index(joint) < upward.index(parent)
            assert downward.index(parent) < downward.index(joint)
    assert children_lists(parents)[11] == (5, 12, 13)


def test_dilate_cells_is_a_3x3x3_max_pool_per_joint():
    import torch.nn.functional as F

    from harvest_tasks.ps.frame import dilate_cells

    generator = torch.Generator().manual_seed(0)
    cells = torch.rand((3, 9, 7, 5), generator=generator) > 0.93
    cells[2] = False
    cells[1, 0, 0, 0] = cells[1, 8, 6, 4] = True  # corners: no wrap-around to the other side
    expected = F.max_pool3d(cells[None].float(), 3, stride=1, padding=1)[0] > 0
    dilated = dilate_cells(cells)
    assert torch.equal(dilated, expected)
    assert not dilated[2].any()
    assert dilated[1, 1, 1, 1] and dilated[1, 7, 5, 3]
