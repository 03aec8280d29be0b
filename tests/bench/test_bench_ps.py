import numpy as np

from bench.bench_ps import STRIDES, bench_ps, deviations, uncertainty_mm


def test_uncertainty_is_the_determinant_as_a_length():
    covariance = np.diag([1e-4, 4e-4, 16e-4])  # standard deviations 10, 20 and 40 mm
    assert np.isclose(uncertainty_mm(covariance), 20.0)
    assert uncertainty_mm(np.zeros((2, 5, 3, 3))).shape == (2, 5)


def test_deviations_are_the_largest_and_median_over_joint_frames():
    exact_means, exact_covariances = np.zeros((2, 3, 3)), np.tile(1e-4 * np.eye(3), (2, 3, 1, 1))
    means = exact_means.copy()
    means[1, 2, 0] = 0.003  # one joint-frame 3 mm away
    covariances = exact_covariances.copy()
    covariances[0, 1] *= 1.21  # its uncertainty 10 mm -> 11 mm
    found = deviations(means, covariances, exact_means, exact_covariances)
    assert found == {"means_max_mm": 3.0, "means_median_mm": 0.0,
                     "uncertainty_max_mm": 1.0, "uncertainty_median_mm": 0.0}


def test_the_ps_benchmark_reports_every_stride_against_exact_inference():
    result = bench_ps(num_frames=2, grid_size=16)
    assert [arm["coarse_stride"] for arm in result["strides"]] == sorted(STRIDES)
    for arm in result["strides"]:
        assert arm["frames_per_s"] > 0 and 0 <= arm["means_median_mm"] <= arm["means_max_mm"]
        assert 0 <= arm["uncertainty_median_mm"] <= arm["uncertainty_max_mm"]
    default = next(arm for arm in result["strides"] if arm["coarse_stride"] == result["coarse_stride"])
    assert default["frames_per_s"] == result["frames_per_s"] and default["means_max_mm"] == result["max_marginal_error"]
