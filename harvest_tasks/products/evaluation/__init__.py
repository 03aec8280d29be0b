"""Evaluation of harvested rounds: ground-truth metrics (MPJPE, PA-MPJPE, 3D PCP, per joint),
checks without ground truth (leave-one-camera-out, reprojection, limb-length stability) and
reports beside the store.

    result = evaluate_round(store_uri, session, round_index)   # writes evaluation.json/.md/.png
    compare_rounds({"generic": r0, "fine-tuned": r1}, out)     # table + bar plot
"""

from harvest_tasks.products.evaluation.comparison import Comparison, compare_rounds
from harvest_tasks.products.evaluation.evaluate import evaluate_round
from harvest_tasks.products.evaluation.evaluation_result import EvaluationResult, GroundTruthMetrics, load_evaluation
from harvest_tasks.products.evaluation.groundtruth_scoring import groundtruth_metrics
from harvest_tasks.products.evaluation.metrics import (
    STANDARD_LIMBS,
    joint_errors,
    mpjpe,
    mpjpe_per_joint,
    pa_mpjpe,
    pcp,
    pcp_per_limb,
    procrustes_align,
    similarity_transform,
)
from harvest_tasks.products.evaluation.no_groundtruth import (
    CameraLoco,
    LocoResult,
    leave_one_camera_out,
    loco_errors,
    loco_means,
)

__all__ = [
    "STANDARD_LIMBS", "CameraLoco", "Comparison", "EvaluationResult", "GroundTruthMetrics", "LocoResult",
    "compare_rounds", "evaluate_round", "groundtruth_metrics",
    "joint_errors", "leave_one_camera_out", "load_evaluation", "loco_errors", "loco_means", "mpjpe",
    "mpjpe_per_joint", "pa_mpjpe", "pcp", "pcp_per_limb", "procrustes_align", "similarity_transform",
]
