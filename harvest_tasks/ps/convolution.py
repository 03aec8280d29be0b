"""Shell messages by FFT: linear (not circular) correlation of a belief with the shell kernel.

A message evaluated at voxel i is out[i] = sum over shell offsets d of belief[i + d], with the
belief zero outside its array. Both the dense path (belief and output on the whole grid) and the
windowed path (belief in a box, output wanted in another box) are the same operation with output
coordinates given relative to the belief's [0, 0, 0].
"""

from __future__ import annotations

from functools import lru_cache

import torch

from harvest_tasks.ps.kernels import shell_kernel_spectrum, shell_radius

Triple = tuple[int, int, int]


@lru_cache(maxsize=1024)
def fast_length(n: int) -> int:
    """Smallest n' >= n that is a multiple of 8 with only factors 2, 3, 5 (8, 16, 24, 32, 40, 48, 64, ...).

    2-3-5 smooth lengths keep the FFT fast; the multiple of 8 makes the set of lengths coarse, so
    boxes that vary by a voxel or two from frame to frame reuse the same memoised kernel spectra
    (measured: ~95% spectrum cache hits on a pose sequence instead of ~55%, at no loss in speed).
    """
    candidate = max(8, (int(n) + 7) // 8 * 8)
    while not _only_factors_235(candidate):
        candidate += 8
    return candidate


def _only_factors_235(n: int) -> bool:
    for prime in (2, 3, 5):
        while n % prime == 0:
            n //= prime
    return n == 1


def fft_size(belief_shape: Triple, output_lo: Triple, output_hi: Triple, radius: int) -> Triple:
    """Circular FFT length per axis that makes the wanted outputs alias-free.

    With the belief at [0, s) in a buffer of length N, output i reads belief indices i + d,
    d in [-R, R]. Those left of 0 wrap to i + d + N and must land in the zero tail [s, N):
    N >= s - lo + R; those right of s must not wrap onto the belief: N >= hi + R. So we pad to
    max(s - lo, hi) + R rather than the full linear size s + 2R when fewer outputs are needed.
    """
    # The (2R + 1)-wide kernel itself must also fit in the buffer: N >= (R + 1) + R.
    return tuple(
        fast_length(max(s - lo, hi, s, radius + 1) + radius)
        for s, lo, hi in zip(belief_shape, output_lo, output_hi)
    )  # type: ignore[return-value]


def fft_shell_correlate(
    belief: torch.Tensor,
    limb_length: float,
    eps: float,
    output_lo: Triple | None = None,
    output_hi: Triple | None = None,
) -> torch.Tensor:
    """Message of `belief` through the shell (L = limb_length, eps), by FFT.

    belief: (..., A, B, C) non-negative, any leading (batch) dimensions, each its own belief.
    output_lo/output_hi: half-open output box in belief-relative voxel coordinates (default: the
    belief's own box [0, shape)). Returns (..., hi - lo per axis), out[i - lo] = sum_{d in shell}
    belief[i + d]. Values at the FFT's round-off level are set to 0.
    """
    shape: Triple = tuple(belief.shape[-3:])  # type: ignore[assignment]
    output_lo = (0, 0, 0) if output_lo is None else tuple(output_lo)
    output_hi = shape if output_hi is None else tuple(output_hi)
    radius = shell_radius(limb_length, eps)
    if any(lo < -radius for lo in output_lo):
        raise ValueError(f"output_lo {output_lo} starts more than R={radius} before the belief (message is 0 there)")
    fft_shape = fft_size(shape, output_lo, output_hi, radius)
    spectrum = shell_kernel_spectrum(limb_length, eps, fft_shape, belief.dtype, belief.device)
    # The kernel sits at [0, 2R] in its buffer (centre R), so output i lands at buffer index i + R;
    # only lo >= -R can be nonzero and hi + R <= N by construction, so outputs are a plain slice.
    wanted = tuple(slice(lo + radius, hi + radius) for lo, hi in zip(output_lo, output_hi))
    if _prefer_axis_wise(shape, tuple(hi - lo for lo, hi in zip(output_lo, output_hi)), fft_shape):
        message = _axis_wise_correlate(belief, spectrum, fft_shape, wanted)
    else:
        message = torch.fft.irfftn(torch.fft.rfftn(belief, s=fft_shape) * spectrum, s=fft_shape)[(..., *wanted)]
    # Every output is a sum of belief values, so the transform's round-off is about machine eps
    # times the belief's total: below that a value cannot be told from zero, and keeping it would
    # let an impossible pose (exactly zero) pass as a very unlikely one.
    round_off = 32 * torch.finfo(message.dtype).eps * belief.sum(dim=(-3, -2, -1), keepdim=True)
    return torch.where(message > round_off, message, torch.zeros_like(message))


# Measured on 2 CPU threads (MKL): the axis-by-axis transform skipping all-zero input rows and
# unwanted output rows is ~1.5x faster when belief and output fill < ~1/4 of the FFT volume
# (e.g. 20^3 in 48^3), on par at ~1/4 and ~30% slower when they nearly fill it (64^3 in 80^3).
AXIS_WISE_MAX_FILL = 0.25


def _prefer_axis_wise(belief_shape: Triple, output_shape: Triple, fft_shape: Triple) -> bool:
    volume = fft_shape[0] * fft_shape[1] * fft_shape[2]
    belief_fill = belief_shape[0] * belief_shape[1] * belief_shape[2] / volume
    output_fill = output_shape[0] * output_shape[1] * output_shape[2] / volume
    return max(belief_fill, output_fill) < AXIS_WISE_MAX_FILL


def _axis_wise_correlate(
    belief: torch.Tensor, spectrum: torch.Tensor, fft_shape: Triple, wanted: tuple[slice, slice, slice]
) -> torch.Tensor:
    """irfftn(rfftn(belief, s=fft_shape) * spectrum)[wanted], one axis at a time so that 1-D
    transforms run only over rows that are nonzero (forward) or wanted (inverse)."""
    spectral = torch.fft.rfft(belief, n=fft_shape[2], dim=-1)
    spectral = torch.fft.fft(spectral, n=fft_shape[1], dim=-2)
    spectral = torch.fft.fft(spectral, n=fft_shape[0], dim=-3) * spectrum
    spectral = torch.fft.ifft(spectral, dim=-3)[..., wanted[0], :, :]
    spectral = torch.fft.ifft(spectral, dim=-2)[..., wanted[1], :]
    return torch.fft.irfft(spectral, n=fft_shape[2], dim=-1)[..., wanted[2]]
