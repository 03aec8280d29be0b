"""The environment's errors and out-of-range settings through the command line: one
`harvest: error:` line naming the path, array or key, exit 2, no traceback; bugs keep theirs."""

import errno
import os
import shutil
import socket

import numpy as np
import pytest
import zarr
import zarr.storage

from flows.cli import main
from harvest_tasks import stages
from storage_schemas.errors import HarvestError, user_error
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import FusionConfig, PipelineConfig

NUM_FRAMES = 4


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    return make_synthetic_session(tmp_path_factory.mktemp("faults") / "walk", num_frames=NUM_FRAMES, seed=3).path


@pytest.fixture(scope="module")
def harvested(session_dir, tmp_path_factory):
    """A finished round in a local store (a coarse grid: the exports only read its results)."""
    store = tmp_path_factory.mktemp("faults-store") / "store"
    config = PipelineConfig(fusion=FusionConfig(grid_size=16))
    stages.run_all_stages(stages.HarvestContext(load_session(session_dir), str(store), config))
    return str(store)


def run_cli(capfd, *args):
    code = main([str(a) for a in args])
    captured = capfd.readouterr()
    return code, captured.err


def assert_one_line_error(code, err, *fragments):
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.startswith("harvest: error:")]
    assert len(lines) == 1, err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert "Traceback" not in err, err


def failing_store_writes(monkeypatch, error, only_chunks=False):
    """Every zarr write to a local store raises `error(key)` (chunk writes only if `only_chunks`)."""
    original = zarr.storage.LocalStore.set

    async def refuse(self, key, value):
        if only_chunks and "/c/" not in key:
            return await original(self, key, value)
        raise error(str(self.root / key))

    monkeypatch.setattr(zarr.storage.LocalStore, "set", refuse)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens once it is closed


@pytest.fixture
def unreachable_s3(monkeypatch):
    monkeypatch.setenv("HARVEST_S3_ENDPOINT", f"http://127.0.0.1:{closed_port()}")
    for name, value in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"),
                        ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("AWS_ENDPOINT_URL", raising=False)
    return os.environ["HARVEST_S3_ENDPOINT"]


# --------------------------------------------------------------------------- settings out of range

@pytest.mark.parametrize("section, key, value", [
    ("ps", "eps_voxels", "1e308"), ("cube", "min_side", "1e9"), ("cube", "smoothing_frames", "4"),
])
def test_config_out_of_range_names_the_key(session_dir, tmp_path, capfd, section, key, value):
    config = tmp_path / "c.toml"
    config.write_text(f"[{section}]\n{key} = {value}\n")
    code, err = run_cli(capfd, "run", session_dir, "--store", tmp_path / "store", "--config", config)
    assert_one_line_error(code, err, f"{section}.{key}", str(config))
    assert not (tmp_path / "store").exists()


def test_even_smoothing_window_says_odd(session_dir, tmp_path, capfd):
    config = tmp_path / "c.toml"
    config.write_text("[cube]\nsmoothing_frames = 4\n")
    code, err = run_cli(capfd, "run", session_dir, "--store", tmp_path / "store", "--config", config)
    assert_one_line_error(code, err, "must be odd")


# --------------------------------------------------------------------------- bad input arrays

def test_complex_heatmaps_name_the_array(session_dir, tmp_path, capfd):
    session = tmp_path / "session"
    shutil.copytree(session_dir, session)
    group = zarr.open_group(str(session / "heatmaps.zarr"), mode="a")
    real = group["heatmaps"][:]
    del group["heatmaps"]
    group.create_array("heatmaps", data=real.astype(np.complex64))
    code, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "heatmaps.zarr", "array heatmaps", "complex64")
    assert not (tmp_path / "store").exists()


# --------------------------------------------------------------------------- the store's disk

@pytest.mark.slow
def test_read_only_store(session_dir, tmp_path, capfd, monkeypatch, prefect_harness):
    store = tmp_path / "store"
    store.mkdir()
    if os.geteuid() == 0:  # chmod does not stop root: the store's writes fail as on a read-only mount
        failing_store_writes(monkeypatch, lambda path: OSError(errno.EROFS, "Read-only file system", path))
        expected = "read-only file system"
    else:
        store.chmod(0o555)
        expected = "permission denied"
    try:
        code, err = run_cli(capfd, "run", session_dir, "--store", store)
    finally:
        store.chmod(0o755)
    assert_one_line_error(code, err, str(store), expected)


@pytest.mark.slow
def test_full_disk_while_writing_chunks(session_dir, tmp_path, capfd, monkeypatch, prefect_harness):
    # As a real full disk does: the chunk's write fails with ENOSPC and no file name.
    failing_store_writes(monkeypatch, lambda path: OSError(errno.ENOSPC, "No space left on device"), only_chunks=True)
    store = tmp_path / "store"
    code, err = run_cli(capfd, "run", session_dir, "--store", store)
    assert_one_line_error(code, err, f"{store}: no space left on device")
    monkeypatch.undo()
    done = zarr.open_group(str(store / "walk.zarr" / "round-0"), mode="r")
    assert "done/evidence" not in done or not done["done/evidence"][:].any()  # no chunk claims to be written


# --------------------------------------------------------------------------- --out

@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["npz", "trc"])
def test_export_out_that_is_a_directory(session_dir, harvested, tmp_path, capfd, fmt):
    out = tmp_path / "out"
    out.mkdir()
    code, err = run_cli(capfd, "export", session_dir, "--store", harvested, "--format", fmt, "--out", out)
    assert_one_line_error(code, err, f"{out}: is a directory")
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left beside it
    assert list(out.iterdir()) == []


@pytest.mark.slow
def test_export_out_read_only(session_dir, harvested, tmp_path, capfd, monkeypatch):
    folder = tmp_path / "ro"
    folder.mkdir()
    if os.geteuid() == 0:
        import tempfile

        def refuse(*args, dir=None, **kwargs):
            raise OSError(errno.EROFS, "Read-only file system", str(dir))

        monkeypatch.setattr(tempfile, "mkstemp", refuse)
        expected = "read-only file system"
    else:
        folder.chmod(0o555)
        expected = "permission denied"
    try:
        code, err = run_cli(capfd, "export", session_dir, "--store", harvested, "--format", "npz",
                            "--out", folder / "walk.npz")
    finally:
        folder.chmod(0o755)
    assert_one_line_error(code, err, str(folder), expected)
    assert list(folder.iterdir()) == []


def test_train3d_out_that_is_a_directory_is_refused_before_training(session_dir, tmp_path, capfd):
    code, err = run_cli(capfd, "train3d", session_dir, "--store", tmp_path / "store", "--out", tmp_path)
    assert_one_line_error(code, err, f"--out {tmp_path} is a directory")


def test_evaluate_out_that_is_a_file_is_refused_before_evaluating(session_dir, tmp_path, capfd):
    out = tmp_path / "report.txt"
    out.write_text("mine")
    code, err = run_cli(capfd, "evaluate", session_dir, "--store", tmp_path / "store", "--out", out)
    assert_one_line_error(code, err, f"--out {out} is a file")
    assert out.read_text() == "mine"


# --------------------------------------------------------------------------- S3

@pytest.mark.slow
def test_unreachable_s3_endpoint_on_export(unreachable_s3, tmp_path, capfd):
    code, err = run_cli(capfd, "export", "walk", "--store", "s3://harvest/store", "--format", "npz",
                        "--out", tmp_path / "walk.npz")
    assert_one_line_error(code, err, unreachable_s3, "HARVEST_S3_ENDPOINT")
    assert not (tmp_path / "walk.npz").exists()


@pytest.mark.slow
def test_unreachable_s3_endpoint_on_run(unreachable_s3, session_dir, capfd, prefect_harness):
    code, err = run_cli(capfd, "run", session_dir, "--store", "s3://harvest/store")
    assert_one_line_error(code, err, unreachable_s3)


# --------------------------------------------------------------------------- bugs stay bugs

@pytest.mark.parametrize("bug", [KeyError("joint_names"), ValueError("a bare ValueError"),
                                 FileNotFoundError(errno.ENOENT, "No such file", "x"), OSError(errno.EIO, "I/O error")])
def test_builtin_errors_are_bugs(bug):
    assert user_error(bug) is None


def test_a_bug_keeps_its_traceback(session_dir, tmp_path, monkeypatch):
    import flows.cli_parser

    def broken(args):
        raise KeyError("joint_names")

    monkeypatch.setattr(flows.cli_parser, "cmd_run", broken)  # where build_parser finds the handler
    with pytest.raises(KeyError):  # main re-raises it: exit 1 with its traceback
        main(["run", str(session_dir), "--store", str(tmp_path / "store")])


def test_environment_errors_name_the_rename_target():
    error = user_error(OSError(errno.EISDIR, "Is a directory", "/out/.x.npz.tmp", None, "/out/x.npz"))
    assert isinstance(error, HarvestError)
    assert str(error) == "/out/x.npz: is a directory (give a file path)"
