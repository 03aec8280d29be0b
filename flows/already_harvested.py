"""A run of a session that is already harvested, answered from the store before Prefect starts.

Starting the flow engine costs seconds (a temporary API server, then a task run per chunk that
its cache answers); a session whose every stage is done under the current keys needs none of it.
The check only reads the store (keys, done markers, and every done chunk read back, as a flow's
plan does), so it needs no lock; anything left to do, or an unreadable chunk, and the run goes
to the flow as before. Such a run makes no flow run in the dashboard: it computed nothing.
"""

from __future__ import annotations

from harvest_tasks.session.loading import Session
from harvest_tasks.stages import HarvestContext, StageResult
from storage_schemas.configs import PipelineConfig


def finished_run(session: Session, store_uri: str, config: PipelineConfig,
                 round_index: int = 0) -> list[StageResult] | None:
    """The stage results of a round the store holds whole under this session and config (its
    report rebuilt where it does not show this round), or None when a flow must run."""
    from harvest_tasks.products.report import build_report, report_is_current

    ctx = HarvestContext(session, store_uri, config, round_index)
    results = ctx.finished_results()
    if results is None:
        return None
    if not report_is_current(store_uri, session.session_id, ctx.keys, round_index):
        build_report(store_uri, session, round_index, stage_results=results)
    return results
