"""Prefect artifacts of a harvest run: wiring only (the figures and files come from
harvest_tasks.products.report).

Inside a running flow (or task):

    progress = RunProgress.create(session_id)              # one progress artifact, updated per chunk
    ctx = HarvestContext(..., progress=progress)           # matches harvest_tasks.stages.Progress
    ...
    publish_report(build_report(store_uri, session, stage_results=results))

Keys are `harvest-<session>-round-<k>-<what>`, lowercase letters, digits and dashes only (Prefect's
rule). Outside a flow or task run every function here does nothing and returns None, so library
code can call them unconditionally without starting a Prefect server.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from uuid import UUID

from prefect import task
from prefect.artifacts import (
    create_link_artifact,
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.context import FlowRunContext, TaskRunContext

from harvest_tasks.products.report import Report, RoundFigures, build_report
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import STAGES, StageResult
from storage_schemas.manifest import FrameRange

MAX_SLUG = 60


def in_run() -> bool:
    """True inside a Prefect flow or task run (where artifacts attach to the run)."""
    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def session_slug(session_id: str) -> str:
    """The session id as lowercase letters, digits and dashes. Ids that are not already of that
    form (or are long) get 8 hex digits of their hash, so "Walk_1" and "walk-1" stay distinct."""
    slug = re.sub(r"[^a-z0-9]+", "-", session_id.lower()).strip("-")
    if slug == session_id and 0 < len(slug) <= MAX_SLUG:
        return slug
    digest = hashlib.sha256(session_id.encode()).hexdigest()[:8]
    return f"{slug[:MAX_SLUG].rstrip('-')}-{digest}" if slug else digest


def artifact_key(session_id: str, round_index: int, what: str) -> str:
    """`harvest-<session slug>-round-<k>-<what>`, valid as a Prefect artifact key."""
    what = re.sub(r"[^a-z0-9]+", "-", what.lower()).strip("-") or "artifact"
    return f"harvest-{session_slug(session_id)}-round-{int(round_index)}-{what}"


def _link(target: str) -> str:
    """A URL for a report file: fsspec URIs as they are, local paths as file:// URIs."""
    text = str(target)
    if "://" in text:
        return text
    return Path(text).resolve().as_uri()


class RunProgress:
    """A progress artifact for one session's round, called as a stages.Progress:
    progress(stage, done, total) after each chunk. The stages weigh equally; a stage's label may
    carry a suffix ("limbs (refine 1)"), which is matched by its first word."""

    def __init__(self, artifact_id: UUID | None, key: str, stages: Sequence[str] = STAGES):
        self.artifact_id = artifact_id
        self.key = key
        self.stages = tuple(stages)
        self.last = 0.0

    @classmethod
    def create(cls, session_id: str, round_index: int = 0, stages: Sequence[str] = STAGES) -> RunProgress:
        key = artifact_key(session_id, round_index, "progress")
        artifact_id = None
        if in_run():
            artifact_id = create_progress_artifact(progress=0.0, key=key, description=f"{session_id}: starting")
        return cls(artifact_id, key, stages)

    def percent(self, stage: str, done: int, total: int) -> float:
        name = stage.split()[0] if stage else stage
        index = self.stages.index(name) if name in self.stages else 0
        fraction = min(max(done / total, 0.0), 1.0) if total > 0 else 1.0
        return round(100.0 * (index + fraction) / len(self.stages), 2)

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.artifact_id is None or not in_run():
            return
        # Never move backwards: a stage that resumes reports its pending chunks only.
        self.last = max(self.last, self.percent(stage, done, total))
        update_progress_artifact(self.artifact_id, self.last, description=f"{stage}: {done}/{total} chunks")

    def finish(self, description: str = "done") -> None:
        if self.artifact_id is not None and in_run():
            self.last = 100.0
            update_progress_artifact(self.artifact_id, 100.0, description=description)


def _fmt(value: float | None, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}g}"


def summary_markdown(figures: RoundFigures, links: Mapping[str, str] | None = None) -> str:
    """The round's figures as markdown (and links to its files)."""
    f = figures
    rows = [
        ("frames", f"{f.num_frames} ({f.frame_start}–{f.frame_start + f.num_frames - 1})"),
        ("cameras × joints", f"{f.num_cameras} × {f.num_joints}"),
        ("selected joints", f"{100 * f.selected_fraction:.1f} %"),
        ("median reprojection error, all / selected", f"{_fmt(f.reprojection_px)} / {_fmt(f.reprojection_px_selected)} px"),
        ("median limb-length variation (std / median)", f"{_fmt(f.limb_stability_pct_median)} %"),
    ]
    if f.mpjpe_all is not None:
        rows.append(("MPJPE all / selected (world units)", f"{_fmt(f.mpjpe_all)} / {_fmt(f.mpjpe_selected)}"))
    if f.total_seconds is not None:
        rows.append(("time in stages", f"{_fmt(f.total_seconds)} s"))
    lines = [f"# Harvest: {f.session_id}, round {f.round_index}", "", "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    if f.stage_seconds:
        lines += ["", "| stage | seconds |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in f.stage_seconds.items()]
    lines += ["", "| limb | length | std / median % |", "|---|---|---|"]
    lines += [f"| {k} | {_fmt(v)} | {_fmt(f.limb_stability_pct.get(k), 3)} |" for k, v in f.limb_lengths.items()]
    if links:
        lines += ["", "Files:", ""] + [f"* [{name}]({_link(target)})" for name, target in links.items()]
    return "\n".join(lines) + "\n"


def joint_table(figures: RoundFigures) -> list[dict]:
    """One row per joint: joint, selected %, median reprojection px, mean log det cov (and MPJPE
    all / selected when there is ground truth); numbers rounded, missing values None."""
    def rounded(value: float | None, digits: int) -> float | None:
        return None if value is None or not math.isfinite(value) else round(float(value), digits)

    rows = []
    for j in figures.joints:
        row = {"joint": j.joint, "selected_pct": rounded(100 * j.selected_fraction, 2),
               "reprojection_px": rounded(j.reprojection_px, 3), "mean_log_det_cov": rounded(j.log_det_cov, 3)}
        if figures.mpjpe_all is not None:
            row["mpjpe_all"] = rounded(j.mpjpe_all, 5)
            row["mpjpe_selected"] = rounded(j.mpjpe_selected, 5)
        rows.append(row)
    return rows


def publish_summary(figures: RoundFigures, links: Mapping[str, str] | None = None) -> UUID | None:
    if not in_run():
        return None
    return create_markdown_artifact(
        markdown=summary_markdown(figures, links), key=artifact_key(figures.session_id, figures.round_index, "summary"),
        description=f"Harvest summary of {figures.session_id} round {figures.round_index}")


def publish_joint_table(figures: RoundFigures) -> UUID | None:
    if not in_run():
        return None
    return create_table_artifact(
        table=joint_table(figures), key=artifact_key(figures.session_id, figures.round_index, "joints"),
        description=f"Per-joint figures of {figures.session_id} round {figures.round_index}")


def publish_link(session_id: str, round_index: int, what: str, target: str, text: str | None = None) -> UUID | None:
    if not in_run():
        return None
    return create_link_artifact(link=_link(target), link_text=text or Path(str(target)).name,
                                key=artifact_key(session_id, round_index, what), description=f"{session_id}: {what}")


def publish_report(report: Report) -> dict[str, UUID]:
    """Summary (markdown, with links to every file), joint table and a link to the HTML report."""
    f = report.figures
    links = {"HTML report": report.html, **report.pictures, "figures.json": report.figures_json}
    ids = {
        "summary": publish_summary(f, links),
        "joints": publish_joint_table(f),
        "report": publish_link(f.session_id, f.round_index, "report", report.html, "HTML report"),
    }
    return {k: v for k, v in ids.items() if v is not None}


@task(name="report", task_run_name="report round {round_index}")
def report_task(session_path: str, store_uri: str, results: Sequence[StageResult] | None = None,
                frames: FrameRange | None = None, round_index: int = 0, out: str | None = None) -> dict[str, str]:
    """Build a round's report beside the store and publish it; returns {name: path or URI}."""
    report = build_report(store_uri, load_session(session_path, frames), round_index, out, results)
    publish_report(report)
    return {"html": report.html, "figures": report.figures_json, **report.pictures}
