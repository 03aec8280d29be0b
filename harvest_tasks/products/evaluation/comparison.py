"""Several evaluated rounds or arms side by side (`compare_rounds`): a markdown table with the best
value of each figure in bold and a bar plot, written as comparison.md, comparison.png and
comparison.json.

    comparison = compare_rounds({"generic": r0, "personalised": r1}, out="cmp/")
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from harvest_tasks.products.evaluation.evaluation_result import EvaluationResult, format_figure
from harvest_tasks.products.report._io import join, write_bytes

COMPARISON_JSON, COMPARISON_MD, COMPARISON_PNG = "comparison.json", "comparison.md", "comparison.png"

# (label, how to read it from an EvaluationResult, scale for display, lower is better)
COMPARED: tuple[tuple[str, Callable[[EvaluationResult], float | None], float, bool], ...] = (
    ("MPJPE selected", lambda r: r.groundtruth.mpjpe_selected if r.groundtruth else None, 1.0, True),
    ("MPJPE all", lambda r: r.groundtruth.mpjpe_all if r.groundtruth else None, 1.0, True),
    ("PA-MPJPE all", lambda r: r.groundtruth.pa_mpjpe_all if r.groundtruth else None, 1.0, True),
    ("3D PCP %", lambda r: r.groundtruth.pcp if r.groundtruth else None, 100.0, False),
    ("reference MPJPE selected", lambda r: r.reference.mpjpe_selected if r.reference else None, 1.0, True),
    ("reference MPJPE all", lambda r: r.reference.mpjpe_all if r.reference else None, 1.0, True),
    ("reference 3D PCP %", lambda r: r.reference.pcp if r.reference else None, 100.0, False),
    ("LOCO px", lambda r: r.loco.median_px if r.loco else None, 1.0, True),
    ("reprojection px", lambda r: r.reprojection_px, 1.0, True),
    ("limb variation %", lambda r: r.limb_stability_pct_median, 1.0, True),
    ("selected %", lambda r: r.selected_fraction, 100.0, False),
)


@dataclass
class Comparison:
    labels: list[str]
    table: dict[str, dict[str, float | None]]  # figure -> {label: value} (display units)
    markdown: str
    png: bytes
    files: dict[str, str] = field(default_factory=dict)


def compare_rounds(results: Mapping[str, EvaluationResult] | Sequence[EvaluationResult],
                   out: str | os.PathLike | None = None) -> Comparison:
    """Several rounds or arms side by side: a markdown table (best value in bold) and a bar plot
    PNG of the figures they have (ground-truth ones only when some arm has ground truth).
    `results`: {label: result} or a list (labelled "<session> r<k>"). Written under `out`
    (comparison.md, comparison.png, comparison.json) when given."""
    if not isinstance(results, Mapping):
        results = {f"{r.session_id} r{r.round_index}": r for r in results}
    if not results:
        raise ValueError("compare_rounds needs at least one evaluation")
    labels = list(results)
    table: dict[str, dict[str, float | None]] = {}
    lower: dict[str, bool] = {}
    for name, read, scale, lower_better in COMPARED:
        values = {label: (None if read(r) is None else scale * read(r)) for label, r in results.items()}
        if any(v is not None for v in values.values()):
            table[name], lower[name] = values, lower_better
    lines = ["# Comparison", "", "| figure | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for name, values in table.items():
        present = [v for v in values.values() if v is not None]
        best = (min(present) if lower[name] else max(present)) if present else None
        ties = sum(v == best for v in present)
        cells = [("**" + format_figure(v) + "**")
                 if (v is not None and v == best and ties < len(present) and name != "selected %")
                 else format_figure(v) for v in values.values()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "3D figures in world units (metres for Pose2Sim/Qualisys rigs), 2D in image pixels; bold: best."]
    markdown = "\n".join(lines) + "\n"
    png = _comparison_png(labels, table)
    comparison = Comparison(labels=labels, table=table, markdown=markdown, png=png)
    if out is not None:
        import json

        comparison.files = {name: join(out, name) for name in (COMPARISON_MD, COMPARISON_PNG, COMPARISON_JSON)}
        write_bytes(png, comparison.files[COMPARISON_PNG])
        write_bytes(markdown.encode(), comparison.files[COMPARISON_MD])
        payload = {"labels": labels, "table": table,
                   "evaluations": {label: r.model_dump(mode="json") for label, r in results.items()}}
        write_bytes(json.dumps(payload, indent=1).encode(), comparison.files[COMPARISON_JSON])
    return comparison


def _comparison_png(labels: list[str], table: dict[str, dict[str, float | None]]) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(table))
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(3.2 * cols, 2.8 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    colors = [f"C{i % 10}" for i in range(len(labels))]
    for ax, (name, values) in zip(axes, table.items()):
        heights = [float("nan") if values[l] is None else values[l] for l in labels]
        ax.bar(np.arange(len(labels)), heights, color=colors)
        ax.set_xticks(np.arange(len(labels)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(name, fontsize=10)
    for ax in axes[len(table):]:
        ax.set_visible(False)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return buffer.getvalue()
