"""The cost of the chunked stages grows with the frames, not with frames times chunks: counted in
files opened, not timed. The flow runs the evidence stage as a plan task and one task per chunk,
each rebuilding its context from the request; those tasks once parsed the whole session's keypoint
JSON each, and read every chunk's done marker each (docs/measurements.md, Cost as a session grows)."""

from __future__ import annotations

import builtins
import io
from collections import Counter, OrderedDict
from pathlib import Path

import pytest

from flows import harvest_session
from flows.harvest_session import plan_session, run_stage
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import PipelineConfig

SHORT, LONG = 40, 400  # frames: 3 and 25 chunks of the default 16 frames
CONSTANT_OPENS = 50  # files the chunk tasks open whatever the session's length: manifest, calibration, zarr.json


@pytest.fixture(scope="module")
def keypoint_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("scaling")
    return {frames: make_multiperson_session(root / f"walk{frames}", num_frames=frames, num_people=2,
                                             form="keypoints", cameras=3, seed=0).path
            for frames in (SHORT, LONG)}


def opens_of_evidence_tasks(session: Path, store: Path, monkeypatch, planned_here: bool) -> Counter:
    """Files opened under the session folder and under the store by the evidence stage's chunk
    tasks, run as the flow runs them: the plan task, then one task per chunk. The plan's own reads
    are left out: it runs once. planned_here False: the chunk tasks run in a process that did not
    plan, as a Dask worker does."""
    opened: list[Path] = []
    real_open = io.open

    def counting_open(file, *args, **kwargs):
        if isinstance(file, (str, Path)):
            opened.append(Path(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(harvest_session, "_LOADED_SESSIONS", OrderedDict())
    request = plan_session.fn(str(session), str(store), PipelineConfig(), None, 0, 2)
    if not planned_here:
        monkeypatch.setattr(harvest_session, "_LOADED_SESSIONS", OrderedDict())
    monkeypatch.setattr(io, "open", counting_open)
    monkeypatch.setattr(builtins, "open", counting_open)
    for chunk in range(request.num_chunks):
        run_stage.fn(request.call("evidence", chunk), request)
    monkeypatch.setattr(io, "open", real_open)
    monkeypatch.setattr(builtins, "open", real_open)
    counts = Counter()
    for path in opened:
        if path.is_relative_to(session):
            counts["session"] += 1
        elif path.is_relative_to(store):
            counts["store"] += 1
            counts["done markers"] += "done" in path.relative_to(store).parts
    return counts


@pytest.mark.slow
@pytest.mark.parametrize("planned_here", [True, False], ids=["tasks-beside-the-plan", "tasks-in-another-process"])
def test_evidence_stage_opens_files_in_proportion_to_its_frames(keypoint_sessions, tmp_path, monkeypatch, planned_here):
    short, long = (opens_of_evidence_tasks(keypoint_sessions[frames], tmp_path / f"store{frames}", monkeypatch,
                                           planned_here) for frames in (SHORT, LONG))
    ratio = LONG // SHORT
    # The counts are of real work: the tasks write their chunks, and a process that did not plan
    # reads every keypoint file once.
    assert long["store"] > 2 * short["store"]
    if not planned_here:
        assert long["session"] >= sum(1 for _ in keypoint_sessions[LONG].rglob("*.json"))
    for what in ("session", "store", "done markers"):
        assert long[what] <= ratio * short[what] + CONSTANT_OPENS, (what, short[what], long[what])
