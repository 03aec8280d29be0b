"""What the evaluation of a round holds (`EvaluationResult`, pydantic, written as evaluation.json):
the round's own figures, its leave-one-camera-out check, its ground-truth metrics
(`GroundTruthMetrics`) and each person's (`PersonEvaluation`), the identity figures against a
ground truth with person ids (`IdentityMetrics`), with the text of it for a
terminal and as markdown. Every number is a plain float, None where it cannot be computed
(`finite_or_none`).
"""

from __future__ import annotations

import math
import os

from pydantic import BaseModel

from harvest_tasks.products.evaluation.no_groundtruth import LocoResult


def finite_or_none(value) -> float | None:
    """A figure as stored: a plain float, None where it is missing or not finite."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def format_figure(value: float | None, digits: int = 4, scale: float = 1.0) -> str:
    """A figure for a table: `digits` significant digits of scale x value, a dash where it is missing."""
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


class IdentityMetrics(BaseModel):
    """Who is who against a ground truth with person ids (motmetrics' figures,
    groundtruth_identities.py): the round's identities as tracks of the true people."""

    idf1: float | None
    id_switches: int
    fragmentations: int
    mota: float | None
    identities_per_person: dict[str, int]  # true person id -> how many of our identities it was matched to
    unmatched_identities: list[int]  # our identities matched to no true person in any frame

    def per_person_text(self) -> str:
        """"id: identities" for each true person, e.g. "0: 1, 1: 2"."""
        return ", ".join(f"{person}: {count}" for person, count in self.identities_per_person.items()) or "–"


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
    identity: IdentityMetrics | None = None  # where the ground truth has person ids (several people)
    units: str = "3D: world units (metres for Pose2Sim/Qualisys calibrations); 2D: image pixels"
    files: dict[str, str] = {}

    def summary_lines(self) -> list[str]:
        """A few lines for a terminal."""
        selected = None if self.selected_fraction is None else 100 * self.selected_fraction
        lines = [f"evaluation of {self.session_id} round {self.round_index}: {self.num_frames} frames, "
                 f"{self.num_cameras} cameras, {format_figure(selected, 3)}% joints selected"]
        lines.append(f"  reprojection error (median): {format_figure(self.reprojection_px)} px, selected "
                     f"{format_figure(self.reprojection_px_selected)} px")
        lines.append(f"  limb-length variation (median over limbs): {format_figure(self.limb_stability_pct_median, 3)}%")
        if self.loco is not None:
            per = ", ".join(f"{c.camera} {format_figure(c.median_px, 3)}" for c in self.loco.cameras)
            lines.append(f"  leave-one-camera-out error (median): {format_figure(self.loco.median_px)} px ({per})")
        elif self.loco_skipped:
            lines.append(f"  leave-one-camera-out: skipped ({self.loco_skipped})")
        g = self.groundtruth
        if g is not None:
            lines.append(f"  MPJPE all / selected: {format_figure(g.mpjpe_all)} / {format_figure(g.mpjpe_selected)}; "
                         f"PA-MPJPE {format_figure(g.pa_mpjpe_all)} / {format_figure(g.pa_mpjpe_selected)}; "
                         f"3D PCP {format_figure(g.pcp, 3, 100)}%")
        if self.matched_people is not None and len(self.persons) > 1:
            lines.append(f"  {self.matched_people} of {self.groundtruth_people} true people matched")
        i = self.identity
        if i is not None:
            lines.append(f"  identities against the ground truth's people: IDF1 {format_figure(i.idf1, 3)}, "
                         f"{i.id_switches} ID switches, {i.fragmentations} fragmentations, MOTA "
                         f"{format_figure(i.mota, 3)}; identities per true person {i.per_person_text()}"
                         + (f"; matching no one: {', '.join(map(str, i.unmatched_identities))}"
                            if i.unmatched_identities else ""))
        for person in self.persons if len(self.persons) > 1 else []:
            truth = person.groundtruth
            lines.append(f"  person {person.person} ({person.frames_present} frames): reprojection "
                         f"{format_figure(person.reprojection_px)} px, "
                         f"leave-one-camera-out {format_figure(person.loco_median_px)} px"
                         + ("" if truth is None else f", MPJPE {format_figure(truth.mpjpe_all)}, PA-MPJPE "
                            f"{format_figure(truth.pa_mpjpe_all)}, 3D PCP {format_figure(truth.pcp, 3, 100)}%"))
        r = self.reference
        if r is not None:
            lines.append(f"  against {self.reference_source}: MPJPE all / selected {format_figure(r.mpjpe_all)} / "
                         f"{format_figure(r.mpjpe_selected)}; 3D PCP {format_figure(r.pcp, 3, 100)}%")
        return lines

    def markdown(self) -> str:
        """The evaluation as markdown (e.g. for a Prefect markdown artifact)."""
        rows = [
            ("frames", f"{self.num_frames} ({self.frame_start}–{self.frame_start + self.num_frames - 1})"),
            ("cameras × joints", f"{self.num_cameras} × {self.num_joints}"),
            ("selected joints", f"{format_figure(self.selected_fraction, 3, 100)} %"),
            ("median reprojection error, all / selected",
             f"{format_figure(self.reprojection_px)} / {format_figure(self.reprojection_px_selected)} px"),
            ("median limb-length variation (std / median)", f"{format_figure(self.limb_stability_pct_median, 3)} %"),
        ]
        if self.loco is not None:
            rows.append(("leave-one-camera-out error, all / selected",
                         f"{format_figure(self.loco.median_px)} / {format_figure(self.loco.median_px_selected)} px"))
        g = self.groundtruth
        if g is not None:
            rows += [("MPJPE all / selected", f"{format_figure(g.mpjpe_all)} / {format_figure(g.mpjpe_selected)}"),
                     ("PA-MPJPE all / selected", f"{format_figure(g.pa_mpjpe_all)} / {format_figure(g.pa_mpjpe_selected)}"),
                     (f"3D PCP (α = {g.pcp_alpha:g}) all / selected",
                      f"{format_figure(g.pcp, 3, 100)} / {format_figure(g.pcp_selected, 3, 100)} %")]
        i = self.identity
        if i is not None:
            rows += [("identities: IDF1 / MOTA", f"{format_figure(i.idf1, 3)} / {format_figure(i.mota, 3)}"),
                     ("identities: ID switches / fragmentations", f"{i.id_switches} / {i.fragmentations}"),
                     ("identities per true person", i.per_person_text()),
                     ("identities matching no true person", ", ".join(map(str, i.unmatched_identities)) or "none")]
        r = self.reference
        if r is not None:
            rows += [(f"against the reference ({self.reference_source}): MPJPE all / selected",
                      f"{format_figure(r.mpjpe_all)} / {format_figure(r.mpjpe_selected)}"),
                     ("against the reference: 3D PCP all / selected",
                      f"{format_figure(r.pcp, 3, 100)} / {format_figure(r.pcp_selected, 3, 100)} %")]
        lines = [f"# Evaluation: {self.session_id}, round {self.round_index}", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in rows]
        if self.loco is not None:
            lines += ["", "Leave-one-camera-out: each camera predicted from the others, against its own heatmap peaks.", "",
                      "| camera | held out, all px | held out, selected px | in sample px |", "|---|---|---|---|"]
            lines += [f"| {c.camera} | {format_figure(c.median_px)} | {format_figure(c.median_px_selected)} | "
                      f"{format_figure(c.in_sample_px)} |" for c in self.loco.cameras]
        if len(self.persons) > 1:
            lines += ["", "| person | frames | reprojection px | leave-one-camera-out px | MPJPE | PA-MPJPE | 3D PCP % |",
                      "|---|---|---|---|---|---|---|"]
            for person in self.persons:
                truth = person.groundtruth
                lines.append(f"| {person.person} | {person.frames_present} | {format_figure(person.reprojection_px)} | "
                             f"{format_figure(person.loco_median_px)} | "
                             f"{format_figure(truth.mpjpe_all if truth else None)} | "
                             f"{format_figure(truth.pa_mpjpe_all if truth else None)} | "
                             f"{format_figure(truth.pcp if truth else None, 3, 100)} |")
        if g is not None:
            lines += ["", "| joint | MPJPE all | MPJPE selected |", "|---|---|---|"]
            lines += [f"| {j} | {format_figure(v)} | {format_figure(g.mpjpe_selected_per_joint.get(j))} |"
                      for j, v in g.mpjpe_per_joint.items()]
            lines += ["", "| limb | 3D PCP % |", "|---|---|"]
            lines += [f"| {k} | {format_figure(v, 3, 100)} |" for k, v in g.pcp_per_limb.items()]
        lines += ["", f"Units: {self.units}."]
        return "\n".join(lines) + "\n"


def load_evaluation(path: str | os.PathLike) -> EvaluationResult:
    from harvest_tasks.products.report._io import read_bytes

    return EvaluationResult.model_validate_json(read_bytes(path))
