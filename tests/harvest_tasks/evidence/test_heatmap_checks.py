"""The value checks of a session's own heatmaps, which read every one of its gigabytes before a run
writes anything: exact on float16 and float32 maps read as integers, as on the floats themselves."""

import numpy as np
import pytest

from harvest_tasks.evidence.heatmap_checks import HeatmapError, check_heatmap_values, non_negative_argmax

CAMERAS, JOINTS = ["cam0", "cam1"], ["nose", "neck", "hip"]


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_heatmap_values_are_finite_and_not_negative_and_a_bad_one_is_named(dtype):
    rng = np.random.default_rng(0)
    maps = rng.random((2, 2, 3, 5, 7)).astype(dtype)
    maps[0, 1, 2, 0, 0] = -0.0  # a negative zero is zero
    maps[1, 0, 0] = 0.0
    check_heatmap_values(maps, 10, CAMERAS, JOINTS)
    for bad in (np.nan, -np.nan, np.inf, -np.inf, -1e-3):
        broken = maps.copy()
        broken[1, 1, 2, 4, 6] = bad
        with pytest.raises(HeatmapError, match="frame 11, camera cam1, joint hip have NaN, infinite or negative"):
            check_heatmap_values(broken, 10, CAMERAS, JOINTS)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_argmax_of_non_negative_maps_is_numpys_ties_included(dtype):
    rng = np.random.default_rng(1)
    values = (np.round(rng.random((4, 6, 50)) * 5) / 5).astype(dtype)  # many ties at each row's maximum
    values[0, 0] = 0.0
    values[0, 1, 7] = -0.0
    np.testing.assert_array_equal(non_negative_argmax(values), values.argmax(-1))
