"""Prefect artifacts of a harvest run: keys, and what a flow run publishes, read back from the server."""

from __future__ import annotations

import json
import re

import pytest
import torch

from flows.artifacts import (
    RunProgress,
    artifact_key,
    joint_table,
    publish_report,
    publish_summary,
    session_slug,
    summary_markdown,
)
from harvest_tasks import stages
from harvest_tasks.products.report import build_report
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

KEY = re.compile(r"^[a-z0-9-]+$")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("artifacts")
    session = load_session(make_synthetic_session(tmp / "Walk_01", num_frames=4, seed=1).path)
    ctx = stages.HarvestContext(session, str(tmp / "store"), PipelineConfig(chunk_frames=2))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # much faster than 2 on a shared, loaded 2-core machine
    try:
        results = [getattr(stages, f"{name}_stage")(ctx) for name in stages.STAGES]
    finally:
        torch.set_num_threads(threads)
    return build_report(str(tmp / "store"), session, stage_results=results)


@pytest.mark.parametrize("session_id", ["walk", "Walk_01", "S1/Walking 1.54138969", "ÄÖ", "---", "x" * 300])
def test_keys_follow_prefects_rule(session_id):
    key = artifact_key(session_id, 2, "Summary")
    assert KEY.match(key)
    assert len(key) < 100
    assert key.endswith("-round-2-summary")


def test_slugs_keep_clean_ids_and_separate_the_rest():
    assert session_slug("walk-01") == "walk-01"
    assert session_slug("Walk_01") != session_slug("walk-01") != session_slug("walk_01")
    assert session_slug("Walk_01").startswith("walk-01-")
    assert session_slug("S1/Walking 1") == session_slug("S1/Walking 1")


@pytest.mark.slow
def test_outside_a_run_nothing_is_published(report):
    progress = RunProgress.create("walk")
    assert progress.artifact_id is None
    progress("ps", 1, 2)  # no-op, no server started
    assert publish_summary(report.figures) is None
    assert publish_report(report) == {}
    assert progress.percent("limbs (refine 1)", 1, 2) == pytest.approx(100 * (stages.STAGES.index("limbs") + 0.5) / len(stages.STAGES), abs=0.01)


@pytest.mark.slow
def test_a_flow_run_publishes_progress_summary_table_and_link(prefect_harness, report):
    from prefect import flow
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId
    from prefect.context import get_run_context

    @flow(name="artifacts-test")
    def publish():
        progress = RunProgress.create(report.figures.session_id)
        for stage in stages.STAGES:
            progress(stage, 1, 2)
            progress(stage, 2, 2)
        ids = publish_report(report)
        return str(get_run_context().flow_run.id), progress.key, ids

    flow_run_id, progress_key, ids = publish()
    assert set(ids) == {"summary", "joints", "report"}
    with get_client(sync_client=True) as client:
        artifacts = client.read_artifacts(artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id])))
    by_key = {a.key: a for a in artifacts}
    slug = session_slug("Walk_01")
    base = f"harvest-{slug}-round-0"
    assert set(by_key) == {f"{base}-progress", f"{base}-summary", f"{base}-joints", f"{base}-report"}
    assert progress_key == f"{base}-progress"
    assert by_key[f"{base}-progress"].type == "progress"
    assert float(by_key[f"{base}-progress"].data) == 100.0

    summary = by_key[f"{base}-summary"]
    assert summary.type == "markdown"
    assert summary.data == summary_markdown(report.figures, {
        "HTML report": report.html, **report.pictures, "figures.json": report.figures_json})
    assert "MPJPE" in summary.data
    assert "report.html" in summary.data

    table = by_key[f"{base}-joints"]
    rows = json.loads(table.data) if isinstance(table.data, str) else table.data
    assert table.type == "table"
    assert rows == joint_table(report.figures)
    assert [r["joint"] for r in rows] == [j.joint for j in report.figures.joints]
    assert {"selected_pct", "reprojection_px", "mean_log_det_cov", "mpjpe_all", "mpjpe_selected"} <= set(rows[0])
    assert rows[0]["selected_pct"] == 100 * report.figures.joints[0].selected_fraction

    link = by_key[f"{base}-report"]
    assert link.type == "markdown"  # Prefect stores link artifacts as markdown "[text](link)"
    assert "file://" in str(link.data)
    assert "report.html" in str(link.data)
