"""The evaluation's picture (evaluation.png): per camera the held-out (leave-one-camera-out) and
in-sample reprojection errors; per joint MPJPE where there is ground truth, else each limb's
length variation; the title carries the identity figures where the ground truth has person ids.
"""

from __future__ import annotations

import io

import numpy as np

from harvest_tasks.products.evaluation.evaluation_result import EvaluationResult, format_figure


def evaluation_png(result: EvaluationResult) -> bytes:
    """Bars: per camera, the held-out (LOCO) and in-sample reprojection error; per joint, MPJPE
    all / selected when there is ground truth (else each limb's length variation)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2, width_ratios=[1, 2.2])
    cameras = list(result.reprojection_px_per_camera)
    x = np.arange(len(cameras))
    nan = float("nan")
    in_sample = [result.reprojection_px_per_camera[c] or nan for c in cameras]
    if result.loco is not None:
        held = {c.camera: c.median_px for c in result.loco.cameras}
        left.bar(x - 0.2, [held.get(c) or nan for c in cameras], 0.4, label="held out (LOCO)", color="#d62728")
        left.bar(x + 0.2, in_sample, 0.4, label="in sample", color="#1f77b4")
    else:
        left.bar(x, in_sample, 0.6, label="in sample", color="#1f77b4")
    left.set_xticks(x, cameras, rotation=45, ha="right")
    left.set_ylabel("median reprojection error (px)")
    left.set_title("per camera")
    left.legend(fontsize=8)
    g = result.groundtruth
    if g is not None:
        joints = list(g.mpjpe_per_joint)
        xj = np.arange(len(joints))
        right.bar(xj - 0.2, [g.mpjpe_per_joint[j] or nan for j in joints], 0.4, label="all", color="#7f7f7f")
        right.bar(xj + 0.2, [g.mpjpe_selected_per_joint[j] or nan for j in joints], 0.4, label="selected", color="#2ca02c")
        right.set_xticks(xj, joints, rotation=60, ha="right", fontsize=7)
        right.set_ylabel("MPJPE (world units)")
        right.set_title("per joint")
        right.legend(fontsize=8)
    else:
        limbs = list(result.limb_stability_pct)
        xl = np.arange(len(limbs))
        right.bar(xl, [result.limb_stability_pct[k] or nan for k in limbs], 0.6, color="#9467bd")
        right.set_xticks(xl, limbs, rotation=60, ha="right", fontsize=7)
        right.set_ylabel("limb length std / median (%)")
        right.set_title("limb-length stability")
    title = f"{result.session_id}, round {result.round_index}"
    i = result.identity
    if i is not None:
        title += (f"; identities: IDF1 {format_figure(i.idf1, 3)}, {i.id_switches} ID switches, "
                  f"{i.fragmentations} fragmentations, MOTA {format_figure(i.mota, 3)}")
    fig.suptitle(title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return buffer.getvalue()
