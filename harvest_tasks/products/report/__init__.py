"""Reports of a harvesting round: summary figures, pictures and a self-contained HTML page, of
every person of the round (one for a video or heatmap session, whose report shows it alone).

    report = build_report(store_uri, session, stage_results=results)
    report.figures.mpjpe_selected, report.figures.persons[0].joints, report.pictures["uncertainty.png"], report.html

Files go beside the store, in `<store>/<session_id>.report/round-<k>/` unless `out` says otherwise
(a local directory or any fsspec URI). Nothing here needs Prefect; flows/artifacts.py publishes a
report as Prefect artifacts.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from storage_schemas.file_names import safe_file_name
from harvest_tasks.products.report._io import exists, join, read_bytes, write_bytes
from harvest_tasks.products.report.figures import (
    JointFigures,
    PersonFigures,
    RoundData,
    RoundFigures,
    align_groundtruth,
    load_groundtruth,
    load_groundtruth_persons,
    match_groundtruth,
    person_truths,
    round_figures,
)
from harvest_tasks.products.report.html import report_html, viewer_data, write_report_html
from harvest_tasks.products.report.pictures import (
    PERSON_PALETTE,
    default_frame,
    joint_colors,
    person_color,
    render_pictures,
    reprojection_overlay,
    skeleton3d_png,
    uncertainty_png,
    video_backgrounds,
    write_pictures,
)
from harvest_tasks.products.rounds import read_finished_persons, round_lineage

__all__ = [
    "JointFigures", "PERSON_PALETTE", "PersonFigures", "Report", "RoundData", "RoundFigures", "align_groundtruth",
    "build_report", "default_frame", "default_report_dir", "joint_colors", "load_groundtruth",
    "load_groundtruth_persons", "match_groundtruth", "person_color", "person_truths", "render_pictures", "report_html",
    "report_is_current", "reprojection_overlay", "round_figures", "skeleton3d_png", "uncertainty_png",
    "video_backgrounds", "viewer_data", "write_bytes", "write_pictures", "write_report_html",
]

REPORT_NAME = "report.html"
FIGURES_NAME = "figures.json"
BLANK_OVERLAYS_NOTE = ("The overlays are drawn on a blank canvas of each camera's size: the session has no video "
                       "or heatmaps to draw on.")


@dataclass
class Report:
    figures: RoundFigures
    out_dir: str
    html: str  # path or URI of the HTML report
    figures_json: str  # path or URI of the figures as JSON
    pictures: dict[str, str] = field(default_factory=dict)  # file name -> path or URI


def default_report_dir(store_uri: str | os.PathLike, session_id: str, round_index: int = 0) -> str:
    """`<store>/<session_id>.report/round-<k>`: beside the session's zarr store, not inside it."""
    return join(store_uri, f"{safe_file_name('session', session_id, '.report')}/round-{round_index}")


def report_is_current(store_uri: str | os.PathLike, session_id: str, stage_keys: Mapping[str, str],
                      round_index: int = 0) -> bool:
    """True when the round's report in its default place shows the store round of these stage
    keys, with its HTML beside its figures."""
    out_dir = default_report_dir(store_uri, session_id, round_index)
    try:
        figures = RoundFigures.model_validate_json(read_bytes(join(out_dir, FIGURES_NAME)))
    except (OSError, ValueError):  # missing, unreadable, or figures of an older layout
        return False
    return figures.stage_keys == dict(stage_keys) and exists(join(out_dir, REPORT_NAME))


def build_report(
    store_uri: str | os.PathLike,
    session,
    round_index: int = 0,
    out: str | os.PathLike | None = None,
    stage_results: Iterable[Any] | Mapping[str, float] | None = None,
    frame: int | None = None,
) -> Report:
    """Figures, pictures and the HTML report of every person of a session's round (`session`: a
    loaded harvest_tasks.session.loading.Session, for the rig, ground truth, fps and videos). `frame`:
    the store frame of the overlays and the 3D plot (default: default_frame, the middle one when
    everyone is present throughout). Ground truth of several people is matched to the persons
    (match_groundtruth)."""
    persons = read_finished_persons(store_uri, session.session_id, round_index)
    first = persons[0]
    lineage = round_lineage(first.group)
    gt_path = session.root / session.manifest.groundtruth if session.manifest.groundtruth else None
    truths = [None] * len(persons)
    if gt_path is not None and gt_path.exists():
        people = load_groundtruth_persons(gt_path, first.joint_names)
        truths = person_truths(persons, align_groundtruth(people, first.frame_start, first.num_frames))
    frame = default_frame(persons) if frame is None else frame
    # The overlays' video frames are decoded (in FFmpeg, without the GIL) while the figures and
    # the plots are made.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="harvest-report-video") as pool:
        backgrounds = pool.submit(video_backgrounds, session, frame)
        figures = round_figures(persons, session.rig, truths, stage_results, lineage=lineage)
        pngs = render_pictures(persons, session.rig, frame, truths, backgrounds, lineage=lineage)
    notes = [] if backgrounds.result() or first.rois is not None else [BLANK_OVERLAYS_NOTE]
    out_dir = str(out) if out is not None else default_report_dir(store_uri, session.session_id, round_index)
    pictures = write_pictures(pngs, out_dir)
    figures_json = write_bytes(figures.model_dump_json(indent=1).encode(), join(out_dir, FIGURES_NAME))
    text = report_html(persons, figures, pngs, session.rig, fps=session.manifest.fps, frame=frame, notes=notes)
    html_path = write_report_html(text, join(out_dir, REPORT_NAME))
    return Report(figures=figures, out_dir=out_dir, html=html_path, figures_json=figures_json, pictures=pictures)
