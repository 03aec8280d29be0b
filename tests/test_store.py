import uuid

import numpy as np
import pytest

from harvest_tasks.store.layout import (
    STORE_FORMAT_VERSION,
    ChunkPlan,
    StoreError,
    mark_done,
    open_session,
    pending_chunks,
    require_array,
    reset_stage,
    round_group,
)


@pytest.fixture(params=["local", "file", "memory"])
def store_uri(request, tmp_path):
    return {"local": str(tmp_path / "s"), "file": f"file://{tmp_path}/s", "memory": f"memory://{uuid.uuid4().hex}"}[request.param]


def test_round_trip_and_done_markers(store_uri):
    session = open_session(store_uri, "sess", joint_names=["a", "b"])
    group = round_group(session, 0)
    array = require_array(group, "mean", (10, 2, 3), np.float32, chunk_frames=4, fill_value=np.nan)
    assert array.chunks == (4, 2, 3)
    values = np.arange(60, dtype=np.float32).reshape(10, 2, 3)
    array[:] = values
    plan = ChunkPlan(0, 10, 4)
    assert plan.num_chunks == 3 and plan.chunk(2) == slice(8, 10)
    reset_stage(group, "ps", {"key": "k1"}, plan.num_chunks)
    mark_done(group, "ps", plan.num_chunks, 1)
    reopened = round_group(open_session(store_uri, "sess", mode="r"), 0, create=False)
    assert np.array_equal(reopened["mean"][:], values)
    assert pending_chunks(reopened, "ps", 3) == [0, 2]
    assert reopened.attrs["stages"]["ps"] == {"key": "k1"}


def test_changed_key_clears_done_markers(store_uri):
    group = round_group(open_session(store_uri, "sess"), 0)
    assert reset_stage(group, "ps", {"key": "k1"}, 2) is False
    mark_done(group, "ps", 2, 0)
    assert reset_stage(group, "ps", {"key": "k1"}, 2) is False
    assert pending_chunks(group, "ps", 2) == [1]
    assert reset_stage(group, "ps", {"key": "k2"}, 2) is True
    assert pending_chunks(group, "ps", 2) == [0, 1]


def test_other_version_is_refused(store_uri):
    session = open_session(store_uri, "sess")
    session.attrs["harvest_store_version"] = STORE_FORMAT_VERSION + 1
    with pytest.raises(StoreError, match=f"format {STORE_FORMAT_VERSION + 1}"):
        open_session(store_uri, "sess")


def test_shape_mismatch_is_refused(store_uri):
    group = round_group(open_session(store_uri, "sess"), 0)
    require_array(group, "mean", (10, 2, 3), np.float32, 4)
    with pytest.raises(StoreError, match="shape"):
        require_array(group, "mean", (12, 2, 3), np.float32, 4)


def test_missing_session_read_only(tmp_path):
    with pytest.raises(StoreError, match="no session"):
        open_session(str(tmp_path / "nothing"), "sess", mode="r")
