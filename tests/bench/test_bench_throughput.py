"""bench_throughput's every-person run: the same session with no `persons` set, and the PS
stage's person-frames counted from the round's `present` flags."""

from __future__ import annotations

import numpy as np
import zarr

from bench.bench_throughput import every_person_session, person_frames


def test_the_every_person_copy_sets_no_persons_and_keeps_the_rest(tmp_path):
    session = tmp_path / "one" / "demo"
    (session / "videos").mkdir(parents=True)
    (session / "videos" / "cam01.mp4").write_bytes(b"video")
    (session / "session.toml").write_text('session_id = "demo"\nfps = 60\npersons = 1\n\n[videos]\n'
                                          'cam01 = "videos/cam01.mp4"\n')
    copy = every_person_session(session, tmp_path / "every" / "demo")
    assert copy.joinpath("session.toml").read_text() == ('session_id = "demo"\nfps = 60\n\n[videos]\n'
                                                         'cam01 = "videos/cam01.mp4"\n')
    assert copy.joinpath("videos", "cam01.mp4").read_bytes() == b"video"
    assert "persons = 1" in session.joinpath("session.toml").read_text()  # the original untouched


def test_person_frames_count_the_present_flags(tmp_path):
    group = zarr.open_group(str(tmp_path / "demo.zarr" / "round-0"), mode="w")
    present = np.array([[True, True], [True, False], [True, True]])
    group.create_array("present", shape=present.shape, dtype=bool)[:] = present
    assert person_frames(tmp_path, "demo") == 5
