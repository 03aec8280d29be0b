"""A run of a session the store already holds whole is answered from the store, before Prefect
starts: only when every stage is done under the current keys and reads back, and it writes nothing
except a report that does not show the round."""

import os
import shutil
import subprocess
import sys

import pytest

from flows.cli import main
from flows.already_harvested import finished_run
from harvest_tasks import stages
from harvest_tasks.products.report import default_report_dir, report_is_current
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig
from storage_schemas.manifest import FrameRange

CONFIG = PipelineConfig(chunk_frames=4, fusion={"grid_size": 32}, limbs={"refine_passes": 0})


def context(session_path, store, config=CONFIG):
    return stages.HarvestContext(load_session(session_path), str(store), config)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("finished-run")
    session = make_synthetic_session(root / "walk", num_frames=10, seed=3, heatmap_size=32).path
    stages.run_all_stages(context(session, root / "store"))
    return session, root / "store"


@pytest.fixture
def finished_copy(finished, tmp_path):
    session, store = finished
    shutil.copytree(store, tmp_path / "store")
    return session, tmp_path / "store"


def snapshot(directory):
    return {str(p): p.stat().st_mtime_ns for p in directory.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_finished_round_is_answered_without_computing(finished):
    session, store = finished
    results = context(session, store).finished_results()
    assert [r.stage for r in results] == list(stages.STAGES)
    assert all(r.cached and r.chunks_computed == 0 for r in results)
    assert [r.chunks_total for r in results] == [3, 1, 1, 1, 3, 1]


@pytest.mark.slow
def test_no_store_or_an_unfinished_round_is_not_finished(finished_copy, tmp_path):
    session, store = finished_copy
    assert context(session, tmp_path / "empty").finished_results() is None
    assert not (tmp_path / "empty").exists()  # the check creates nothing
    ctx = context(session, store)
    ctx.round["done/ps"][1] = False
    assert context(session, store).finished_results() is None


@pytest.mark.slow
@pytest.mark.parametrize("change", [{"selection": {"fraction": 0.5}}, {"ps": {"eps_voxels": 2.0}}])
def test_another_config_is_not_finished(finished, change):
    session, store = finished
    config = CONFIG.model_copy(update={k: getattr(CONFIG, k).model_copy(update=v) for k, v in change.items()})
    assert context(session, store, config).finished_results() is None


def test_other_frames_are_not_finished(finished):
    session, store = finished
    ctx = stages.HarvestContext(load_session(session, frames=None), str(store), CONFIG)
    assert ctx.finished_results() is not None
    fewer = stages.HarvestContext(load_session(session, FrameRange.parse("0:8")), str(store), CONFIG)
    assert fewer.finished_results() is None


def test_unreadable_done_chunk_is_not_finished_and_nothing_is_written(finished_copy):
    session, store = finished_copy
    chunk = store / "walk.zarr" / "round-0" / "mean" / "c" / "1" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    before = snapshot(store)
    assert context(session, store).finished_results() is None
    assert snapshot(store) == before


@pytest.mark.slow
def test_finished_run_writes_the_missing_report_once(finished_copy):
    session, store = finished_copy
    ctx = context(session, store)
    assert not report_is_current(store, "walk", ctx.keys)
    results = finished_run(ctx.session, str(store), CONFIG)
    assert results is not None
    assert report_is_current(store, "walk", ctx.keys)
    report_dir = default_report_dir(store, "walk")
    written = snapshot(store)
    assert any(name.startswith(report_dir) for name in written)
    assert finished_run(ctx.session, str(store), CONFIG) is not None
    assert snapshot(store) == written  # a current report is not rebuilt


@pytest.mark.slow
def test_report_of_other_keys_is_not_current(finished_copy):
    session, store = finished_copy
    ctx = context(session, store)
    finished_run(ctx.session, str(store), CONFIG)
    assert not report_is_current(store, "walk", {**ctx.keys, "ps": "0" * 16})
    os.unlink(os.path.join(default_report_dir(store, "walk"), "report.html"))
    assert not report_is_current(store, "walk", ctx.keys)


@pytest.mark.slow
def test_cli_rerun_of_a_finished_session_starts_no_flow(finished_copy, capfd, monkeypatch):
    session, store = finished_copy
    config = store.parent / "config.toml"
    config.write_text('chunk_frames = 4\n[fusion]\ngrid_size = 32\n[limbs]\nrefine_passes = 0\n')

    def no_server():
        raise AssertionError("a finished session started the flow engine")

    monkeypatch.setattr("flows.prefect_api.prefect_api", no_server)
    code = main(["run", str(session), "--store", str(store), "--config", str(config)])
    captured = capfd.readouterr()
    assert code == 0, captured.err
    assert "already harvested" in captured.err
    assert "ps         0/3 chunks computed" in captured.out
    assert (store / "walk.report" / "round-0" / "report.html").exists()


@pytest.mark.slow
def test_answering_a_finished_session_does_not_import_torch(finished_copy):
    """Importing torch costs seconds: the answer for a finished heatmap session with a current report
    must do without it (rebuilding a report projects through the cameras, which needs it)."""
    session, store = finished_copy
    finished_run(load_session(session), str(store), CONFIG)  # the report, once
    script = (
        "import sys\n"
        "from flows.already_harvested import finished_run\n"
        "from harvest_tasks.session.loading import load_session\n"
        "from storage_schemas.configs import PipelineConfig\n"
        f"config = PipelineConfig.model_validate_json({CONFIG.model_dump_json()!r})\n"
        f"results = finished_run(load_session({str(session)!r}), {str(store)!r}, config)\n"
        "assert results is not None, 'not finished'\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
