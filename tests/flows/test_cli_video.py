import pytest
"""`harvest run` on sessions with real video: a short camera limits the session with a warning,
an unreadable video is a one-line error."""


import numpy as np
import zarr
from tests.conftest import faststart

from flows.cli import main
from harvest_tasks.session.demo import build_demo_session


@pytest.mark.slow
@pytest.mark.model
def test_short_camera_limits_the_session_and_frames_run(tmp_path, capfd, prefect_harness):
    session = build_demo_session(tmp_path / "sessions")
    video = session / "videos" / "cam02.mp4"
    whole = video.read_bytes()
    try:
        whole = faststart(whole)  # keep the index at the front, as a recording cut short does
    except AssertionError:
        pass  # already there
    video.write_bytes(whole[: len(whole) // 2])
    code = main(["run", str(session), "--store", str(tmp_path / "store"), "--frames", "0:6"])
    out, err = capfd.readouterr()
    assert code == 0, err
    rounds = zarr.open_group(str(tmp_path / "store" / "demo-single-person.zarr" / "round-0"), mode="r")
    assert rounds["mean"].shape[0] == 6
    assert np.isfinite(rounds["mean"][:]).all()

    warning = [line for line in err.splitlines() if line.startswith("harvest: warning:")]
    assert any("cam02" in line and "shorter" in line for line in warning), err
    from harvest_tasks.session.loading import load_session

    assert 6 < load_session(session).frames.stop < 100  # the session ends where cam02 does


@pytest.mark.slow
@pytest.mark.model
def test_unreadable_video_is_a_one_line_error(tmp_path, capfd):
    session = build_demo_session(tmp_path / "sessions")
    (session / "videos" / "cam03.mp4").write_bytes(np.random.default_rng(0).bytes(4096))
    code = main(["run", str(session), "--store", str(tmp_path / "store")])
    _, err = capfd.readouterr()
    assert code == 2
    line = [l for l in err.splitlines() if l.startswith("harvest: error:")]
    assert len(line) == 1
    assert "cam03.mp4" in line[0]
    assert not (tmp_path / "store").exists()
