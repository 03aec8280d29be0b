"""Evaluation of a finished round, written beside the store, and side-by-side comparisons.

    result = evaluate_round(store_uri, session, round_index)     # EvaluationResult (pydantic)
    result.files["evaluation.json"], result.markdown()
    comparison = compare_rounds({"generic": r0, "personalised": r1}, out="cmp/")

Files: `<store>/<session_id>.report/round-<k>/evaluation.json`, `evaluation.md`,
`evaluation.png` (harvest_tasks.products.report.default_report_dir; `out` overrides, any fsspec URI works).
Every number is a plain float (None where it cannot be computed); 3D errors are in world units
(metres for Pose2Sim/Qualisys calibrations), 2D errors in image pixels. Ground-truth metrics
(harvest_tasks.products.evaluation.metrics) are there when the session has a groundtruth.npz; the same
metrics against a reference harvest (`reference_store`: e.g. the same recording harvested from more
cameras, for a round harvested from a `cameras` subset) when one is given; the
leave-one-camera-out check (harvest_tasks.products.evaluation.no_groundtruth) and the round's own
consistency figures always are. Nothing is published as a Prefect artifact here: `markdown()`
is the text to publish.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from storage_schemas.errors import HarvestError
from harvest_tasks.products.evaluation import metrics
from harvest_tasks.products.evaluation.no_groundtruth import DEFAULT_MAX_FRAMES, LocoResult, leave_one_camera_out
from harvest_tasks.products.report import default_report_dir
from harvest_tasks.products.report._io import join, write_bytes
from harvest_tasks.products.report.figures import (
    RoundData,
    align_groundtruth,
    load_groundtruth_persons,
    person_truths,
    round_figures,
)
from harvest_tasks.products.rounds import read_finished_persons, read_finished_round
from storage_schemas.configs import PipelineConfig

EVALUATION_JSON, EVALUATION_MD, EVALUATION_PNG = "evaluation.json", "evaluation.md", "evaluation.png"
COMPARISON_JSON, COMPARISON_MD, COMPARISON_PNG = "comparison.json", "comparison.md", "comparison.png"

Progress = Callable[[str, int, int], None]


def _f(value) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _fmt(value: float | None, digits: int = 4, scale: float = 1.0) -> str:
    return "–" if value is None else f"{scale * value:.{digits}g}"


class GroundTruthMetrics(BaseModel):
    mpjpe_all: float | None
    mpjpe_selected: float | None
    pa_mpjpe_all: float | None
    pa_mpjpe_selected: float | None  # aligned on, and averaged over, the selected joints of each frame
    pcp: float | None  # mean over `pcp_limbs` of the strict 3D PCP (alpha 0.5)
    pcp_selected: float | None  # limbs whose endpoints are both selected
    pcp_alpha: float
    pcp_per_limb: dict[str, float | None]  # "a-b" -> fraction correct, over every skeleton edge and pcp_limbs
    pcp_limbs: list[str]
    mpjpe_per_joint: dict[str, float | None]
    mpjpe_selected_per_joint: dict[str, float | None]


class PersonEvaluation(BaseModel):
    """One person's figures, over the frames it is present in."""

    person: int  # its track id (the round's persons table)
    frames_present: int
    reprojection_px: float | None
    reprojection_px_selected: float | None
    limb_stability_pct_median: float | None
    loco_median_px: float | None = None
    groundtruth: GroundTruthMetrics | None = None  # against the true person matched to it


class EvaluationResult(BaseModel):
    session_id: str
    round_index: int
    frame_start: int
    num_frames: int
    num_cameras: int
    num_joints: int
    selected_fraction: float | None
    reprojection_px: float | None
    reprojection_px_selected: float | None
    reprojection_px_per_camera: dict[str, float | None]
    limb_stability_pct_median: float | None
    limb_stability_pct: dict[str, float | None]
    limb_lengths: dict[str, float | None]
    loco: LocoResult | None = None
    loco_skipped: str | None = None  # why there is no LOCO (fewer than 3 cameras)
    groundtruth: GroundTruthMetrics | None = None
    reference: GroundTruthMetrics | None = None  # the ground-truth metrics, against a reference harvest
    reference_source: str | None = None
    # Several people: each one's figures; the round's own (above) pool every person, the ground-truth
    # metrics every matched person's frames.
    persons: list[PersonEvaluation] = []
    groundtruth_people: int | None = None  # true people in the ground truth
    matched_people: int | None = None  # of those, matched to a harvested person
    units: str = "3D: world units (metres for Pose2Sim/Qualisys calibrations); 2D: image pixels"
    files: dict[str, str] = {}

    def summary_lines(self) -> list[str]:
        """A few lines for a terminal."""
        lines = [f"evaluation of {self.session_id} round {self.round_index}: {self.num_frames} frames, "
                 f"{self.num_cameras} cameras, {_fmt(100 * self.selected_fraction if self.selected_fraction is not None else None, 3)}% joints selected"]
        lines.append(f"  reprojection error (median): {_fmt(self.reprojection_px)} px, selected "
                     f"{_fmt(self.reprojection_px_selected)} px")
        lines.append(f"  limb-length variation (median over limbs): {_fmt(self.limb_stability_pct_median, 3)}%")
        if self.loco is not None:
            per = ", ".join(f"{c.camera} {_fmt(c.median_px, 3)}" for c in self.loco.cameras)
            lines.append(f"  leave-one-camera-out error (median): {_fmt(self.loco.median_px)} px ({per})")
        elif self.loco_skipped:
            lines.append(f"  leave-one-camera-out: skipped ({self.loco_skipped})")
        g = self.groundtruth
        if g is not None:
            lines.append(f"  MPJPE all / selected: {_fmt(g.mpjpe_all)} / {_fmt(g.mpjpe_selected)}; PA-MPJPE "
                         f"{_fmt(g.pa_mpjpe_all)} / {_fmt(g.pa_mpjpe_selected)}; 3D PCP {_fmt(g.pcp, 3, 100)}%")
        if self.matched_people is not None and len(self.persons) > 1:
            lines.append(f"  {self.matched_people} of {self.groundtruth_people} true people matched")
        for person in self.persons if len(self.persons) > 1 else []:
            truth = person.groundtruth
            lines.append(f"  person {person.person} ({person.frames_present} frames): reprojection "
                         f"{_fmt(person.reprojection_px)} px, leave-one-camera-out {_fmt(person.loco_median_px)} px"
                         + ("" if truth is None else f", MPJPE {_fmt(truth.mpjpe_all)}, PA-MPJPE "
                            f"{_fmt(truth.pa_mpjpe_all)}, 3D PCP {_fmt(truth.pcp, 3, 100)}%"))
        r = self.reference
        if r is not None:
            lines.append(f"  against {self.reference_source}: MPJPE all / selected {_fmt(r.mpjpe_all)} / "
                         f"{_fmt(r.mpjpe_selected)}; 3D PCP {_fmt(r.pcp, 3, 100)}%")
        return lines

    def markdown(self) -> str:
        """The evaluation as markdown (e.g. for a Prefect markdown artifact)."""
        rows = [
            ("frames", f"{self.num_frames} ({self.frame_start}–{self.frame_start + self.num_frames - 1})"),
            ("cameras × joints", f"{self.num_cameras} × {self.num_joints}"),
            ("selected joints", f"{_fmt(self.selected_fraction, 3, 100)} %"),
            ("median reprojection error, all / selected",
             f"{_fmt(self.reprojection_px)} / {_fmt(self.reprojection_px_selected)} px"),
            ("median limb-length variation (std / median)", f"{_fmt(self.limb_stability_pct_median, 3)} %"),
        ]
        if self.loco is not None:
            rows.append(("leave-one-camera-out error, all / selected",
                         f"{_fmt(self.loco.median_px)} / {_fmt(self.loco.median_px_selected)} px"))
        g = self.groundtruth
        if g is not None:
            rows += [("MPJPE all / selected", f"{_fmt(g.mpjpe_all)} / {_fmt(g.mpjpe_selected)}"),
                     ("PA-MPJPE all / selected", f"{_fmt(g.pa_mpjpe_all)} / {_fmt(g.pa_mpjpe_selected)}"),
                     (f"3D PCP (α = {g.pcp_alpha:g}) all / selected", f"{_fmt(g.pcp, 3, 100)} / {_fmt(g.pcp_selected, 3, 100)} %")]
        r = self.reference
        if r is not None:
            rows += [(f"against the reference ({self.reference_source}): MPJPE all / selected",
                      f"{_fmt(r.mpjpe_all)} / {_fmt(r.mpjpe_selected)}"),
                     ("against the reference: 3D PCP all / selected", f"{_fmt(r.pcp, 3, 100)} / {_fmt(r.pcp_selected, 3, 100)} %")]
        lines = [f"# Evaluation: {self.session_id}, round {self.round_index}", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in rows]
        if self.loco is not None:
            lines += ["", "Leave-one-camera-out: each camera predicted from the others, against its own heatmap peaks.", "",
                      "| camera | held out, all px | held out, selected px | in sample px |", "|---|---|---|---|"]
            lines += [f"| {c.camera} | {_fmt(c.median_px)} | {_fmt(c.median_px_selected)} | {_fmt(c.in_sample_px)} |"
                      for c in self.loco.cameras]
        if len(self.persons) > 1:
            lines += ["", "| person | frames | reprojection px | leave-one-camera-out px | MPJPE | PA-MPJPE | 3D PCP % |",
                      "|---|---|---|---|---|---|---|"]
            for person in self.persons:
                truth = person.groundtruth
                lines.append(f"| {person.person} | {person.frames_present} | {_fmt(person.reprojection_px)} | "
                             f"{_fmt(person.loco_median_px)} | {_fmt(truth.mpjpe_all if truth else None)} | "
                             f"{_fmt(truth.pa_mpjpe_all if truth else None)} | {_fmt(truth.pcp if truth else None, 3, 100)} |")
        if g is not None:
            lines += ["", "| joint | MPJPE all | MPJPE selected |", "|---|---|---|"]
            lines += [f"| {j} | {_fmt(v)} | {_fmt(g.mpjpe_selected_per_joint.get(j))} |" for j, v in g.mpjpe_per_joint.items()]
            lines += ["", "| limb | 3D PCP % |", "|---|---|"]
            lines += [f"| {k} | {_fmt(v, 3, 100)} |" for k, v in g.pcp_per_limb.items()]
        lines += ["", f"Units: {self.units}."]
        return "\n".join(lines) + "\n"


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
        mpjpe_all=_f(metrics.mpjpe(pred, gt)), mpjpe_selected=_f(metrics.mpjpe(pred, gt, selected)),
        pa_mpjpe_all=_f(metrics.pa_mpjpe(pred, gt)), pa_mpjpe_selected=_f(metrics.pa_mpjpe(pred, gt, selected)),
        pcp=_f(metrics.pcp(pred, gt, chosen, alpha)), pcp_selected=_f(metrics.pcp(pred, gt, chosen, alpha, selected)),
        pcp_alpha=float(alpha),
        pcp_per_limb={f"{a}-{b}": _f(v) for (a, b), v in zip(all_limbs, per_limb)},
        pcp_limbs=[f"{a}-{b}" for a, b in limbs],
        mpjpe_per_joint={n: _f(v) for n, v in zip(names, per_joint)},
        mpjpe_selected_per_joint={n: _f(v) for n, v in zip(names, per_joint_sel)},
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


def _groundtruth_path(session) -> Path | None:
    if session.manifest.groundtruth is None:
        return None
    path = session.root / session.manifest.groundtruth
    return path if path.exists() else None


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
    fig.suptitle(f"{result.session_id}, round {result.round_index}")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return buffer.getvalue()


def reference_poses(reference_store: str | os.PathLike, reference_session, reference_round: int, data: RoundData) -> np.ndarray:
    """(F, J, 3) PS means of a reference harvest of the same recording over `data`'s frames, in its
    joint order; a reference that does not cover those frames or joints is a one-line ValueError."""
    from harvest_tasks.session.loading import Session, load_session

    if not isinstance(reference_session, Session):
        reference_session = load_session(Path(reference_session))
    ref = read_finished_round(str(reference_store), reference_session.session_id, reference_round)
    missing = [j for j in data.joint_names if j not in ref.joint_names]
    first, last = data.frame_start - ref.frame_start, data.frame_start - ref.frame_start + data.num_frames
    if missing or first < 0 or last > ref.num_frames:
        raise HarvestError(f"reference {reference_store} round {reference_round} covers frames {ref.frame_start}-"
                         f"{ref.frame_start + ref.num_frames - 1} and joints {list(ref.joint_names)}; the round needs frames "
                         f"{data.frame_start}-{data.frame_start + data.num_frames - 1}" + (f" and {missing}" if missing else ""))
    index = [list(ref.joint_names).index(j) for j in data.joint_names]
    return np.asarray(ref.mean, np.float64)[first:last][:, index]


def evaluate_round(store_uri: str | os.PathLike, session, round_index: int = 0, out: str | os.PathLike | None = None,
                   config: PipelineConfig | None = None, loco: bool = True,
                   max_loco_frames: int | None = DEFAULT_MAX_FRAMES, min_score: float = 0.0, write: bool = True,
                   progress: Progress | None = None, reference_store: str | os.PathLike | None = None,
                   reference_session=None, reference_round: int = 0) -> EvaluationResult:
    """Evaluate a finished round (see the module doc). `session`: a loaded Session or its
    directory. `config`: the fusion and PS settings of the LOCO re-harvest (PipelineConfig()
    defaults). `reference_store`: also score the round against that store's `reference_round` of
    `reference_session` (default: `session`). Refuses an unfinished round or reference (one-line
    error) before anything is written."""
    from harvest_tasks.session.loading import Session, load_session

    if not isinstance(session, Session):
        session = load_session(Path(session))
    persons = read_finished_persons(str(store_uri), session.session_id, round_index)
    data = persons[0]
    if list(session.camera_names) != list(data.camera_names):
        raise HarvestError(f"session cameras {session.camera_names} do not match the store's {data.camera_names}")
    truth_path = _groundtruth_path(session)
    # (F, T, J, 3) every true person on the round's frames, read once for the matching and the count
    true_people = None if truth_path is None else align_groundtruth(
        load_groundtruth_persons(truth_path, data.joint_names), data.frame_start, data.num_frames)
    truths = [None] * len(persons) if true_people is None else person_truths(persons, true_people)
    reference = None if reference_store is None else reference_poses(
        reference_store, session if reference_session is None else reference_session, reference_round, data)
    figures = round_figures(persons, session.rig, truths, min_score=min_score)
    loco_result, skipped = None, None
    if loco and len(data.camera_names) >= 3:
        loco_result = leave_one_camera_out(persons, session.rig, config, max_loco_frames, min_score, figures=figures,
                                           progress=progress)
    elif loco:
        skipped = f"{len(data.camera_names)} cameras; it needs at least 3"
    person_results = [PersonEvaluation(
        person=person.person_id, frames_present=own.frames_present, reprojection_px=_f(own.reprojection_px),
        reprojection_px_selected=_f(own.reprojection_px_selected),
        limb_stability_pct_median=_f(own.limb_stability_pct_median),
        loco_median_px=None if loco_result is None else loco_result.persons.get(str(person.person_id)),
        groundtruth=None if truth is None else groundtruth_metrics(person, truth),
    ) for person, own, truth in zip(persons, figures.persons, truths)]
    result = EvaluationResult(
        session_id=data.session_id or session.session_id, round_index=round_index, frame_start=data.frame_start,
        num_frames=data.num_frames, num_cameras=len(data.camera_names), num_joints=data.num_joints,
        selected_fraction=_f(figures.selected_fraction),
        reprojection_px=_f(figures.reprojection_px), reprojection_px_selected=_f(figures.reprojection_px_selected),
        reprojection_px_per_camera={k: _f(v) for k, v in figures.reprojection_px_per_camera.items()},
        limb_stability_pct_median=_f(figures.limb_stability_pct_median),
        limb_stability_pct={k: _f(v) for k, v in figures.limb_stability_pct.items()},
        limb_lengths={k: _f(v) for k, v in figures.limb_lengths.items()},
        loco=loco_result, loco_skipped=skipped,
        groundtruth=pooled_groundtruth_metrics(persons, truths),
        reference=None if reference is None else groundtruth_metrics(data, reference),
        reference_source=None if reference is None else f"{reference_store} round {reference_round}",
        persons=person_results,
        groundtruth_people=None if true_people is None else int(np.isfinite(true_people).all(-1).any(axis=(0, 2)).sum()),
        matched_people=None if true_people is None else sum(truth is not None for truth in truths),
    )
    if write:
        out_dir = str(out) if out is not None else default_report_dir(store_uri, session.session_id, round_index)
        result.files = {name: join(out_dir, name) for name in (EVALUATION_JSON, EVALUATION_MD, EVALUATION_PNG)}
        write_bytes(evaluation_png(result), result.files[EVALUATION_PNG])
        write_bytes(result.markdown().encode(), result.files[EVALUATION_MD])
        write_bytes(result.model_dump_json(indent=1).encode(), result.files[EVALUATION_JSON])
    return result


def load_evaluation(path: str | os.PathLike) -> EvaluationResult:
    from harvest_tasks.products.report._io import read_bytes

    return EvaluationResult.model_validate_json(read_bytes(path))


# --------------------------------------------------------------------------- comparisons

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
        cells = [("**" + _fmt(v) + "**") if (v is not None and v == best and ties < len(present) and name != "selected %")
                 else _fmt(v) for v in values.values()]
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
