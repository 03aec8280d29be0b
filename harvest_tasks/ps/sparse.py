"""Windowed fast path: the same exact sum-product, with every tensor living in a small box.

Beliefs are concentrated, so each factor is kept only where it matters:

* Unary boxes. Joint j's unary is cropped to the bounding box of voxels >= unary_threshold * max
  (default 1e-7: only negligible values are dropped). Everything about j lives inside this box.
* Send boxes. Before a belief b goes through a shell of M offsets it is cropped to the bounding
  box of its voxels >= (message_tolerance / M) * max(b). The message is then the linear
  convolution of that small box with the shell kernel, evaluated only on the receiver's box (FFT
  size ~ send box + kernel, not grid + kernel). Error bound: each dropped voxel is below
  tolerance * max(b) / M and any message value sums at most M voxels, so the dropped part adds at
  most tolerance * max(b) anywhere, while the message's max is >= max(b) (the shell of some voxel
  contains b's argmax). Every message is thus exact up to tolerance x its max, in sup norm. The
  dropped part is mostly a faint floor spread over thousands of voxels: a nearly uniform haze.
* Receive boxes. The message c -> p is nonzero only on c's send box dilated by the kernel radius;
  a product of factors lives on the intersection of their boxes. A joint whose own unary has a
  noise floor keeps a marginal box spanning the whole shell around its neighbour, so that
  floor x shell mass is computed exactly.

Why the tolerance matters: with a unary noise floor (e.g. 1e-4 of the peak), dense inference lets
a joint sit, with small posterior weight, anywhere its neighbour's floor allows; that mass moves
means by a few hundredths of a voxel, so a fixed cut just above the floor is not accurate enough
(measured: up to 0.06 voxel). Scaling the cut by 1 / (shell voxel count) bounds the error per
message instead. Measured on bench/bench_ps_core.py (64^3, floor 1e-4, 35 mm voxels), max error of
the marginal means vs dense float64 inference: tolerance 0.01 -> < 0.001 voxel, 0.03 -> 0.0013,
0.3 -> 0.02, 1 -> 0.06; larger tolerances are faster on noisy unaries (smaller send boxes). On
clean unaries (no floor) the boxes are small whatever the tolerance.

Downward messages are built from all incoming messages except the receiver's own (exact BP, no
double counting). With unary_threshold = message_tolerance = 0 the result equals dense inference up
to round-off. If pruning leaves some product identically zero (all agreeing evidence was pruned),
the problem falls back to dense FFT inference, so a result is never empty.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from harvest_tasks.ps.boxes import (
    Box,
    Window,
    crop_window,
    dilate_box,
    grid_box,
    intersect_boxes,
    relative_box,
    support_box_and_peak,
    windows_to_dense,
)
from harvest_tasks.ps.convolution import fft_shell_correlate
from harvest_tasks.ps.inputs import check_unary_shape, check_unary_values, normalise_unaries, validate_structure
from harvest_tasks.ps.kernels import shell_radius, shell_voxel_count
from harvest_tasks.ps.sum_product import ZeroPosteriorError, dense_belief_propagation
from harvest_tasks.ps.tree import children_lists, leaves_to_root_order, root_to_leaves_order

DEFAULT_UNARY_THRESHOLD = 1e-7
DEFAULT_MESSAGE_TOLERANCE = 1e-2


def send_threshold(limb_length: float, eps: float, message_tolerance: float) -> float:
    """Relative belief cut-off for a send box through this shell: tolerance / (shell voxel count)."""
    return message_tolerance / shell_voxel_count(limb_length, eps)


def slab_maxima(unaries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-joint maxima over each axis' slabs: (J, X), (J, Y), (J, Z). One pass over the unaries
    (plus a pass over the (J, X, Y) partial maxima); NaN propagates."""
    max_xy = unaries.amax(dim=3)
    return max_xy.amax(dim=2), max_xy.amax(dim=1), unaries.amax(dim=(1, 2))


def unary_boxes(
    projections: Sequence[torch.Tensor], peaks: torch.Tensor, relative_thresholds: Sequence[Sequence[float]]
) -> list[list[Box]]:
    """Per-joint bounding boxes of unaries[j] >= t[j] * peaks[j], for each threshold vector t.

    projections: slab_maxima(unaries); peaks (J,); each t of length J -> boxes[t_index][joint].
    A slab holds a voxel above the cut iff its maximum is above it, so no further pass is needed.
    """
    projections = [p.cpu() for p in projections]
    peaks = peaks.cpu()
    result = []
    for thresholds in relative_thresholds:
        boxes = []
        for joint, threshold in enumerate(thresholds):
            lo, hi = [], []
            for projection in projections:
                above = projection[joint] > 0 if threshold <= 0 else projection[joint] >= threshold * peaks[joint]
                present = torch.nonzero(above).flatten()
                lo.append(int(present[0]))
                hi.append(int(present[-1]) + 1)
            boxes.append(Box(tuple(lo), tuple(hi)))  # type: ignore[arg-type]
        result.append(boxes)
    return result


def _product_on(box: Box, factors: Sequence[Window], what: str) -> torch.Tensor:
    if box.is_empty:
        raise ZeroPosteriorError(f"{what}: the supports of its factors do not overlap")
    if len(factors) == 1:
        return crop_window(factors[0], box)
    result = crop_window(factors[0], box) * crop_window(factors[1], box)
    for factor in factors[2:]:
        result.mul_(crop_window(factor, box))
    return result


def _send(
    belief: Window,
    send_box: Box | None,
    limb_length: float,
    eps: float,
    receiver_box: Box,
    threshold: float,
    what: str,
) -> Window:
    """Crop `belief` to its send box (voxels >= threshold * max; computed here unless given) and
    push it through the shell onto `receiver_box`. Returns the message window, max 1."""
    if send_box is None:
        local, peak = support_box_and_peak(belief.values, threshold)
        send_box = Box(
            tuple(o + l for o, l in zip(belief.origin, local.lo)),  # type: ignore[arg-type]
            tuple(o + h for o, h in zip(belief.origin, local.hi)),  # type: ignore[arg-type]
        )
    else:
        peak = crop_window(belief, send_box).max()
    if send_box.is_empty or not bool(peak > 0):
        raise ZeroPosteriorError(f"{what} is identically zero")
    # No rescaling of the belief: the message is renormalised to max 1 below.
    send_values = crop_window(belief, send_box)
    out_box = intersect_boxes(dilate_box(send_box, shell_radius(limb_length, eps)), receiver_box)
    if out_box.is_empty:
        raise ZeroPosteriorError(f"{what} does not reach the receiver's unary box")
    out_local = relative_box(out_box, send_box.lo)
    message = fft_shell_correlate(send_values, limb_length, eps, out_local.lo, out_local.hi)
    message_peak = message.max()
    if not bool(message_peak > 0):
        raise ZeroPosteriorError(f"message from {what} is identically zero on the receiver's box")
    return Window(out_box.lo, message.div_(message_peak))


def windowed_belief_propagation(
    unary_windows: Sequence[Window],
    parents: Sequence[int],
    limb_lengths: Sequence[float],
    eps: float,
    message_tolerance: float,
    leaf_send_boxes: Sequence[Box] | None = None,
) -> list[Window]:
    """Sum-product on windows (validated inputs).

    unary_windows[j]: j's unary on its box (any positive scale). leaf_send_boxes[j], optional: the
    box of j's unary above send_threshold of its own edge, used when j is a leaf (a leaf sends
    its bare unary). Returns J marginal windows, each normalised to sum 1 on its box.
    """
    children = children_lists(parents)
    receiver_boxes = [w.box for w in unary_windows]
    thresholds = [
        send_threshold(limb_lengths[j], eps, message_tolerance) if parents[j] != -1 else 0.0
        for j in range(len(parents))
    ]
    upward: dict[int, Window] = {}  # c -> m_{c -> parents[c]}
    for child in leaves_to_root_order(parents):
        parent = parents[child]
        if parent == -1:
            continue
        factors = [unary_windows[child]] + [upward[k] for k in children[child]]
        box = intersect_boxes(*(f.box for f in factors))
        what = f"upward belief of joint {child}"
        belief = Window(box.lo, _product_on(box, factors, what))
        known_box = leaf_send_boxes[child] if leaf_send_boxes is not None and not children[child] else None
        upward[child] = _send(
            belief, known_box, limb_lengths[child], eps, receiver_boxes[parent], thresholds[child], what
        )
    downward: dict[int, Window] = {}  # c -> m_{parents[c] -> c}
    for parent in root_to_leaves_order(parents):
        from_above = [downward[parent]] if parent in downward else []
        for child in children[parent]:
            # Every incoming message of the parent except the child's own: no double counting.
            factors = [unary_windows[parent]] + from_above + [upward[k] for k in children[parent] if k != child]
            box = intersect_boxes(*(f.box for f in factors))
            what = f"belief of joint {parent} sent to joint {child}"
            belief = Window(box.lo, _product_on(box, factors, what))
            downward[child] = _send(
                belief, None, limb_lengths[child], eps, receiver_boxes[child], thresholds[child], what
            )
    marginals = []
    for joint in range(len(parents)):
        factors = [unary_windows[joint]] + [upward[k] for k in children[joint]]
        factors += [downward[joint]] if joint in downward else []
        box = intersect_boxes(*(f.box for f in factors))
        values = _product_on(box, factors, f"marginal of joint {joint}")
        total = values.sum()
        if not bool(total > 0):
            raise ZeroPosteriorError(f"marginal of joint {joint} is identically zero")
        marginals.append(Window(box.lo, values / total))
    return marginals


def tree_marginal_windows(
    unaries: torch.Tensor,
    parents: Sequence[int],
    limb_lengths: Sequence[float] | torch.Tensor,
    eps: float = 1.0,
    unary_threshold: float = DEFAULT_UNARY_THRESHOLD,
    message_tolerance: float = DEFAULT_MESSAGE_TOLERANCE,
) -> list[Window]:
    """Marginals of the PS posterior as one window per joint (the fast path).

    unaries: (J, X, Y, Z) non-negative, [x, y, z] index order. parents, limb_lengths (voxels), eps:
    as in marginals.tree_marginals. Returns J Windows: window.origin is the grid index of
    window.values[0, 0, 0]; window.values (A_j, B_j, C_j) sums to 1; the marginal is 0 outside.
    unary_threshold: relative cut-off of the unary boxes. message_tolerance: sup-norm error allowed
    on every message relative to its max (see module docstring). Both 0: exact dense inference.
    """
    check_unary_shape(unaries)
    parents, limb_lengths, eps = validate_structure(unaries.shape[0], parents, limb_lengths, eps)
    if not unary_threshold >= 0 or not message_tolerance >= 0:
        raise ValueError(f"thresholds must be >= 0, got {unary_threshold=} {message_tolerance=}")
    projections = slab_maxima(unaries)
    peaks = projections[0].amax(dim=1)
    check_unary_values(unaries, peaks, lowest=unaries.amin())
    leaf_thresholds = [
        send_threshold(limb_lengths[j], eps, message_tolerance) if parents[j] != -1 else 0.0
        for j in range(len(parents))
    ]
    boxes, leaf_send_boxes = unary_boxes(projections, peaks, ([unary_threshold] * len(parents), leaf_thresholds))
    unary_windows = [
        Window(box.lo, unaries[(joint, *(slice(l, h) for l, h in zip(box.lo, box.hi)))]) for joint, box in enumerate(boxes)
    ]
    # Scale only matters for range (products of several factors must not underflow); messages and
    # beliefs are renormalised anyway. Unaries already near max 1 (the usual case) are used as
    # views, saving a copy of every box.
    if not bool(((peaks > 1e-3) & (peaks < 1e3)).all()):
        unary_windows = [Window(w.origin, w.values / peaks[j]) for j, w in enumerate(unary_windows)]
    # A send box lies inside its unary box (a higher cut can only shrink it; this guards lower ones).
    leaf_send_boxes = [intersect_boxes(s, b) for s, b in zip(leaf_send_boxes, boxes)]
    try:
        return windowed_belief_propagation(
            unary_windows, parents, limb_lengths, eps, message_tolerance, leaf_send_boxes
        )
    except ZeroPosteriorError:
        # Pruning removed all the evidence some joint could agree on; the dense answer is exact.
        dense = dense_belief_propagation(normalise_unaries(unaries), parents, limb_lengths, eps, fft_shell_correlate)
        full = grid_box(unaries.shape[1:])
        return [Window(full.lo, marginal) for marginal in dense]


def tree_marginals_sparse(
    unaries: torch.Tensor,
    parents: Sequence[int],
    limb_lengths: Sequence[float] | torch.Tensor,
    eps: float = 1.0,
    unary_threshold: float = DEFAULT_UNARY_THRESHOLD,
    message_tolerance: float = DEFAULT_MESSAGE_TOLERANCE,
) -> torch.Tensor:
    """tree_marginal_windows scattered into dense (J, X, Y, Z) marginals (zeros outside windows)."""
    windows = tree_marginal_windows(unaries, parents, limb_lengths, eps, unary_threshold, message_tolerance)
    return windows_to_dense(windows, tuple(unaries.shape[1:]))
