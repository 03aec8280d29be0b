"""3D pictorial structures: exact sum-product on a skeleton tree over a voxel grid.

Pure functions over torch tensors (CPU, or CUDA when the inputs are on CUDA); no I/O.

Entry points:
  tree_marginals(unaries, parents, limb_lengths, eps, method)   dense (J, X, Y, Z) marginals
      method "fft" (dense FFT messages), "direct" (explicit shell sums, slow reference),
      "sparse" (windowed fast path)
  tree_marginal_windows(...)                                   fast path, one Window per joint
  marginal_moments / marginal_mean / marginal_covariance / window_moments   world-unit moments
  brute_force_marginals(...)                                   enumeration, tiny problems only
"""

from harvest_tasks.ps.boxes import Box, Window, windows_to_dense
from harvest_tasks.ps.brute_force import brute_force_marginals
from harvest_tasks.ps.kernels import shell_kernel, shell_offsets, shell_voxel_count
from harvest_tasks.ps.marginals import tree_marginals
from harvest_tasks.ps.moments import marginal_covariance, marginal_mean, marginal_moments, window_moments
from harvest_tasks.ps.sparse import tree_marginal_windows, tree_marginals_sparse
from harvest_tasks.ps.sum_product import ZeroPosteriorError

__all__ = [
    "Box",
    "Window",
    "ZeroPosteriorError",
    "brute_force_marginals",
    "marginal_covariance",
    "marginal_mean",
    "marginal_moments",
    "shell_kernel",
    "shell_offsets",
    "shell_voxel_count",
    "tree_marginal_windows",
    "tree_marginals",
    "tree_marginals_sparse",
    "window_moments",
    "windows_to_dense",
]
