"""Harvested poses scored against true ones (a session's ground truth, or a reference harvest of
the same recording): the `GroundTruthMetrics` of one person (`groundtruth_metrics`), of any poses
(`pose_metrics`), and pooled over every matched person's frames
(`pooled_groundtruth_metrics`); the metrics themselves are `metrics.py`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harvest_tasks.products.evaluation import metrics
from harvest_tasks.products.evaluation.evaluation_result import GroundTruthMetrics, finite_or_none
from harvest_tasks.products.report.figures import RoundData


def groundtruth_metrics(data: RoundData, groundtruth: np.ndarray, alpha: float = 0.5,
                        limbs: Sequence[tuple[str, str]] | None = None) -> GroundTruthMetrics:
    """Ground-truth metrics of one person of a round; `groundtruth` (F, J, 3) aligned with the
    round's frames and joint names (NaN where unknown)."""
    return pose_metrics(data.mean, groundtruth, data.selected, data.joint_names, data.skeleton.edges, alpha, limbs)


def pose_metrics(pred: np.ndarray, groundtruth: np.ndarray, selected: np.ndarray, names: Sequence[str],
                 edges: Sequence[tuple[str, str]], alpha: float = 0.5,
                 limbs: Sequence[tuple[str, str]] | None = None) -> GroundTruthMetrics:
    """Ground-truth metrics of poses pred (N, J, 3) against groundtruth (N, J, 3) (NaN where
    unknown), selected (N, J); `names` the joints, `edges` the skeleton's tree."""
    names = list(names)
    gt = np.asarray(groundtruth, np.float64)
    limbs = list(limbs) if limbs is not None else metrics.default_pcp_limbs(names, edges)
    all_limbs = list(dict.fromkeys([*map(tuple, edges), *map(tuple, limbs)]))
    per_limb = metrics.pcp_per_limb(pred, gt, metrics.limb_indices(names, all_limbs), alpha)
    chosen = metrics.limb_indices(names, limbs)
    per_joint = metrics.mpjpe_per_joint(pred, gt)
    per_joint_sel = metrics.mpjpe_per_joint(pred, gt, selected)
    return GroundTruthMetrics(
        mpjpe_all=finite_or_none(metrics.mpjpe(pred, gt)), mpjpe_selected=finite_or_none(metrics.mpjpe(pred, gt, selected)),
        pa_mpjpe_all=finite_or_none(metrics.pa_mpjpe(pred, gt)),
        pa_mpjpe_selected=finite_or_none(metrics.pa_mpjpe(pred, gt, selected)),
        pcp=finite_or_none(metrics.pcp(pred, gt, chosen, alpha)),
        pcp_selected=finite_or_none(metrics.pcp(pred, gt, chosen, alpha, selected)),
        pcp_alpha=float(alpha),
        pcp_per_limb={f"{a}-{b}": finite_or_none(v) for (a, b), v in zip(all_limbs, per_limb)},
        pcp_limbs=[f"{a}-{b}" for a, b in limbs],
        mpjpe_per_joint={n: finite_or_none(v) for n, v in zip(names, per_joint)},
        mpjpe_selected_per_joint={n: finite_or_none(v) for n, v in zip(names, per_joint_sel)},
    )


def pooled_groundtruth_metrics(persons: Sequence[RoundData], truths: Sequence[np.ndarray | None]) -> GroundTruthMetrics | None:
    """The metrics over every matched person's frames, pooled (None when no person is matched)."""
    matched = [(person, truth) for person, truth in zip(persons, truths) if truth is not None]
    if not matched:
        return None
    first = matched[0][0]
    return pose_metrics(np.concatenate([person.mean for person, _ in matched]),
                        np.concatenate([truth for _, truth in matched]),
                        np.concatenate([person.selected for person, _ in matched]),
                        first.joint_names, first.skeleton.edges)
