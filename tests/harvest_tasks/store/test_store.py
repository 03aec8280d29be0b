import os
import uuid
from pathlib import Path

import numpy as np
import pytest

from harvest_tasks.chunk_plan import ChunkPlan
from harvest_tasks.store.done import done_flags, mark_done, pending_chunks, reset_stage
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.layout import STORE_FORMAT_VERSION, open_session, require_array, round_group
from harvest_tasks.store.reads import ChunkError, read_array
from harvest_tasks.store.uris import local_path

SESSION_ATTRS = {"joint_names": ["a", "b"], "camera_names": ["c1", "c2"], "skeleton": {"name": "two"}}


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
    assert plan.num_chunks == 3
    assert plan.chunk(2) == slice(8, 10)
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


def test_pending_chunks_among_some_answers_as_all_of_them_do(tmp_path):
    group = round_group(open_session(str(tmp_path / "s"), "sess"), 0)
    reset_stage(group, "ps", {"key": "k1"}, 5)
    for chunk in (0, 2, 3):
        mark_done(group, "ps", 5, chunk)
    assert pending_chunks(group, "ps", 5) == [1, 4]
    assert pending_chunks(group, "ps", 5, [4, 3, 1, 1, 7]) == [1, 4]  # in order, once, none past the end
    assert pending_chunks(group, "ps", 5, [2]) == []
    assert pending_chunks(group, "ps", 5, []) == []
    marker = tmp_path / "s" / "sess.zarr" / "round-0" / "done" / "ps" / "c" / "2"
    marker.write_bytes(os.urandom(len(marker.read_bytes())))
    # As when every marker is read: one that cannot be read back is not done.
    assert pending_chunks(group, "ps", 5, [2, 3]) == [2]
    assert pending_chunks(group, "ps", 5) == [1, 2, 4]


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


@pytest.mark.parametrize(("uri", "expected"), [
    ("rel/store", "rel/store"), ("/abs/store", "/abs/store"), ("file:///abs/store", "/abs/store"),
    ("local:///abs/store", "/abs/store"), ("s3://bucket/store", None), ("memory://store", None),
])
def test_local_path_of_paths_and_uris(uri, expected):
    path = local_path(uri)
    assert path == (None if expected is None else Path(expected))


def test_session_attributes_are_written_in_one_write(tmp_path, monkeypatch):
    import zarr.storage

    writes = []
    original = zarr.storage.LocalStore.set

    async def counting_set(self, key, value, *args, **kwargs):
        writes.append(key)
        return await original(self, key, value, *args, **kwargs)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", counting_set)
    open_session(str(tmp_path / "s"), "sess", **SESSION_ATTRS)
    assert writes == ["zarr.json", "zarr.json"]  # the empty group, then all its attributes at once


def test_partial_attributes_are_completed_when_nothing_is_finished(store_uri):
    cut = open_session(store_uri, "sess")  # as if killed before the session's own attributes
    first_instance = cut.attrs["instance"]
    group = open_session(store_uri, "sess", **SESSION_ATTRS)
    for name, value in SESSION_ATTRS.items():
        assert group.attrs[name] == value
    assert group.attrs["instance"] != first_instance


def test_partial_attributes_with_a_finished_chunk_are_refused(store_uri):
    mark_done(round_group(open_session(store_uri, "sess"), 0), "ps", 2, 1)
    with pytest.raises(StoreError, match="lacks the attributes"):
        open_session(store_uri, "sess", **SESSION_ATTRS)


def test_replace_recreates_an_array_of_another_shape(store_uri):
    group = round_group(open_session(store_uri, "sess"), 0)
    require_array(group, "mean", (10, 2, 3), np.float32, 4)[:] = 1
    array = require_array(group, "mean", (12, 2, 3), np.float32, 4, fill_value=np.nan, replace=True)
    assert array.shape == (12, 2, 3)
    assert np.isnan(array[:]).all()


def test_unreadable_chunk_is_named_and_its_done_marker_counts_as_not_done(tmp_path):
    group = round_group(open_session(str(tmp_path / "s"), "sess"), 0)
    require_array(group, "mean", (10, 2, 3), np.float32, 4)[:] = 1
    for chunk in range(3):
        mark_done(group, "ps", 3, chunk)
    (tmp_path / "s" / "sess.zarr" / "round-0" / "mean" / "c" / "1" / "0" / "0").write_bytes(b"not zstd")
    (tmp_path / "s" / "sess.zarr" / "round-0" / "done" / "ps" / "c" / "2").write_bytes(b"not zstd")
    assert np.array_equal(read_array(group["mean"], slice(0, 4)), np.ones((4, 2, 3)))
    with pytest.raises(ChunkError, match="array round-0/mean: chunk .*round-0/mean/c/1/0/0 cannot be read"):
        read_array(group["mean"], slice(2, 6))
    assert done_flags(group, "ps").tolist() == [True, True, False]
