"""Evaluation of a finished round, written beside the store (side-by-side comparisons of
evaluations are `comparison.py`'s).

    result = evaluate_round(store_uri, session, round_index)     # EvaluationResult (pydantic)
    result.files["evaluation.json"], result.markdown()

Files: `<store>/<session_id>.report/round-<k>/evaluation.json`, `evaluation.md`,
`evaluation.png` (harvest_tasks.products.report.default_report_dir; `out` overrides, any fsspec URI works).
Every number is a plain float (None where it cannot be computed); 3D errors are in world units
(metres for Pose2Sim/Qualisys calibrations), 2D errors in image pixels. Ground-truth metrics
(harvest_tasks.products.evaluation.groundtruth_scoring) are there when the session has a
groundtruth.npz, and its identity figures (IDF1, ID switches, fragmentations, MOTA, identities per
true person; groundtruth_identities.py) when that ground truth has person ids (several people);
the same metrics against a reference harvest (`reference_store`: e.g. the same recording harvested from more
cameras, for a round harvested from a `cameras` subset) when one is given; the
leave-one-camera-out check (harvest_tasks.products.evaluation.no_groundtruth) and the round's own
consistency figures always are. Nothing is published as a Prefect artifact here: `markdown()`
is the text to publish.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.products.evaluation.evaluation_plot import evaluation_png
from harvest_tasks.products.evaluation.evaluation_result import (
    EvaluationResult,
    IdentityMetrics,
    PersonEvaluation,
    finite_or_none,
)
from harvest_tasks.products.evaluation.groundtruth_identities import groundtruth_person_ids, round_identity_score
from harvest_tasks.products.evaluation.groundtruth_scoring import groundtruth_metrics, pooled_groundtruth_metrics
from harvest_tasks.products.evaluation.identity_metrics import IdentityScore
from harvest_tasks.products.evaluation.no_groundtruth import DEFAULT_MAX_FRAMES, leave_one_camera_out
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

Progress = Callable[[str, int, int], None]


def _groundtruth_path(session) -> Path | None:
    if session.manifest.groundtruth is None:
        return None
    path = session.root / session.manifest.groundtruth
    return path if path.exists() else None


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


def identity_metrics(score: IdentityScore) -> IdentityMetrics:
    """motmetrics' identity figures as evaluation.json holds them (None where not finite)."""
    figures = score.as_dict()
    return IdentityMetrics(**{**figures, "idf1": finite_or_none(figures["idf1"]), "mota": finite_or_none(figures["mota"])})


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
    true_ids = None if truth_path is None else groundtruth_person_ids(truth_path)
    identity = None if true_ids is None else identity_metrics(round_identity_score(persons, true_people, true_ids))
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
        person=person.person_id, frames_present=own.frames_present, reprojection_px=finite_or_none(own.reprojection_px),
        reprojection_px_selected=finite_or_none(own.reprojection_px_selected),
        limb_stability_pct_median=finite_or_none(own.limb_stability_pct_median),
        loco_median_px=None if loco_result is None else loco_result.persons.get(str(person.person_id)),
        groundtruth=None if truth is None else groundtruth_metrics(person, truth),
    ) for person, own, truth in zip(persons, figures.persons, truths)]
    result = EvaluationResult(
        session_id=data.session_id or session.session_id, round_index=round_index, frame_start=data.frame_start,
        num_frames=data.num_frames, num_cameras=len(data.camera_names), num_joints=data.num_joints,
        selected_fraction=finite_or_none(figures.selected_fraction),
        reprojection_px=finite_or_none(figures.reprojection_px),
        reprojection_px_selected=finite_or_none(figures.reprojection_px_selected),
        reprojection_px_per_camera={k: finite_or_none(v) for k, v in figures.reprojection_px_per_camera.items()},
        limb_stability_pct_median=finite_or_none(figures.limb_stability_pct_median),
        limb_stability_pct={k: finite_or_none(v) for k, v in figures.limb_stability_pct.items()},
        limb_lengths={k: finite_or_none(v) for k, v in figures.limb_lengths.items()},
        loco=loco_result, loco_skipped=skipped,
        groundtruth=pooled_groundtruth_metrics(persons, truths),
        reference=None if reference is None else groundtruth_metrics(data, reference),
        reference_source=None if reference is None else f"{reference_store} round {reference_round}",
        persons=person_results,
        groundtruth_people=None if true_people is None else int(np.isfinite(true_people).all(-1).any(axis=(0, 2)).sum()),
        matched_people=None if true_people is None else sum(truth is not None for truth in truths),
        identity=identity,
    )
    if write:
        out_dir = str(out) if out is not None else default_report_dir(store_uri, session.session_id, round_index)
        result.files = {name: join(out_dir, name) for name in (EVALUATION_JSON, EVALUATION_MD, EVALUATION_PNG)}
        write_bytes(evaluation_png(result), result.files[EVALUATION_PNG])
        write_bytes(result.markdown().encode(), result.files[EVALUATION_MD])
        write_bytes(result.model_dump_json(indent=1).encode(), result.files[EVALUATION_JSON])
    return result
