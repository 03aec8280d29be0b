"""The Prefect flows: caching across runs, Dask, scanning a root of sessions, the session lock."""

import json
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from flows.harvest_session import harvest_session
from flows.runners import task_runner
from flows.scan_sessions import scan_sessions
from harvest_tasks.session.sources import list_sessions
from harvest_tasks.store.lock import SessionLock, StoreLockedError
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

CONFIG = PipelineConfig(chunk_frames=4)


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    return make_synthetic_session(tmp_path_factory.mktemp("flows") / "walk", num_frames=8, seed=7).path


@pytest.mark.slow
def test_second_run_is_all_cache_hits_and_a_ps_change_recomputes_from_ps(session_dir, tmp_path, prefect_harness):
    store = str(tmp_path / "store")
    first = harvest_session(str(session_dir), store, CONFIG, report=False)
    assert [r.chunks_computed for r in first] == [2, 1, 1, 1, 2, 1]
    second = harvest_session(str(session_dir), store, CONFIG, report=False)
    assert all(r.cached for r in second), [(r.stage, r.cached) for r in second]
    changed = CONFIG.model_copy(update={"ps": CONFIG.ps.model_copy(update={"eps_voxels": 1.5})})
    third = {r.stage: r for r in harvest_session(str(session_dir), store, changed, report=False)}
    assert third["evidence"].cached
    assert third["cubes"].cached
    assert not third["ps"].cached
    assert third["ps"].chunks_computed == 2


@pytest.mark.slow
def test_dask_runner_gives_the_same_harvest(session_dir, tmp_path, prefect_harness):
    threads = harvest_session.with_options(task_runner=task_runner("threads", 2))
    dask = harvest_session.with_options(task_runner=task_runner("dask", 2))
    threads(str(session_dir), str(tmp_path / "threads"), CONFIG, report=False)
    results = dask(str(session_dir), str(tmp_path / "dask"), CONFIG, report=False)
    assert [r.chunks_computed for r in results] == [2, 1, 1, 1, 2, 1]
    import zarr

    a = zarr.open_group(str(tmp_path / "threads" / "walk.zarr" / "round-0"), mode="r")
    b = zarr.open_group(str(tmp_path / "dask" / "walk.zarr" / "round-0"), mode="r")
    for name in ("mean", "cov", "selected"):
        assert np.array_equal(a[name][:], b[name][:]), name


@pytest.mark.slow
def test_scan_harvests_new_sessions_reports_bad_ones_and_skips_unchanged(session_dir, tmp_path, prefect_harness):
    root = tmp_path / "sessions"
    root.mkdir()
    shutil.copytree(session_dir, root / "walk")
    broken = root / "broken"
    shutil.copytree(session_dir, broken)
    (broken / "calibration.toml").write_text("not toml [")
    (root / "notes").mkdir()  # not a session: ignored
    assert [e.session_id for e in list_sessions(str(root))] == ["broken", "walk"]
    store = str(tmp_path / "store")
    outcome = scan_sessions(str(root), store)
    assert outcome["walk"] == "harvested"
    assert outcome["broken"].startswith("failed:")
    assert "calibration" in outcome["broken"]
    again = scan_sessions(str(root), store)
    assert again["walk"] == "unchanged"
    (root / "walk" / "session.toml").write_text((root / "walk" / "session.toml").read_text() + "\n")
    assert scan_sessions(str(root), store)["walk"] == "harvested"


@pytest.mark.slow
def test_lock_refuses_a_second_live_writer_and_takes_over_from_a_killed_one(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from harvest_tasks.store.lock import SessionLock; "
         f"l = SessionLock({str(tmp_path)!r}, 's'); l.acquire(); print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StoreLockedError, match=f"pid {holder.pid}"):
            SessionLock(str(tmp_path), "s").acquire()
        holder.kill()  # SIGKILL: the lock file stays behind
        holder.wait()
        assert json.loads((tmp_path / "s.lock").read_text())["host"] == socket.gethostname()
        with SessionLock(str(tmp_path), "s"):
            pass
        assert not (tmp_path / "s.lock").exists()
    finally:
        holder.kill()
