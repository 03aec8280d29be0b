"""The demo sessions built from the pose2sim wheel: layout, idempotence, loadable as a session."""

from __future__ import annotations

import pytest

from tests.conftest import skip_or_fail
from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.session.demo import DEMOS, build_demo_session
from harvest_tasks.session.loading import load_session


def _build(tmp_path, which):
    try:
        return build_demo_session(tmp_path, which)
    except FetchError as exc:
        skip_or_fail(f"cannot download the pose2sim wheel: {exc}")


@pytest.mark.slow
@pytest.mark.model
def test_single_person_session(tmp_path):
    root = _build(tmp_path, "Demo_SinglePerson")
    assert root == tmp_path / "demo-single-person"
    names = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert names == ["calibration/Calib.qca.txt", "session.toml"] + [f"videos/cam0{i}.mp4" for i in range(1, 5)]
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    assert build_demo_session(tmp_path) == root  # idempotent: nothing rewritten
    assert stamps == {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    (root / "videos" / "cam02.mp4").write_bytes(b"damaged")
    build_demo_session(tmp_path)  # repaired from the cache
    assert (root / "videos" / "cam02.mp4").stat().st_size == DEMOS["Demo_SinglePerson"].members["cam02"].size

    session = load_session(root)
    assert session.session_id == "demo-single-person"
    assert session.manifest.fps == 60
    assert session.camera_names == ["cam01", "cam02", "cam03", "cam04"]
    assert (session.frames.start, session.frames.stop) == (0, 100)


@pytest.mark.slow
def test_multi_person_session(tmp_path):
    root = _build(tmp_path, "Demo_MultiPerson")
    session = load_session(root)
    assert session.session_id == "demo-multi-person"
    assert session.frames.stop == 100


@pytest.mark.model
def test_unknown_demo(tmp_path):
    with pytest.raises(ValueError, match="unknown demo 'Demo_Nope'"):
        build_demo_session(tmp_path, "Demo_Nope")
