"""The command line: a real run and export, and one-line errors on bad input with nothing written."""

import shutil
import subprocess
import sys

import numpy as np
import pytest
import zarr

from flows.cli import main
from harvest_tasks.synthetic.scenes import make_synthetic_session


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    return make_synthetic_session(tmp_path_factory.mktemp("cli") / "walk", num_frames=8, seed=5).path


def copy_session(session_dir, tmp_path):
    target = tmp_path / "session"
    shutil.copytree(session_dir, target)
    return target


def run_cli(capfd, *args):
    code = main([str(a) for a in args])
    captured = capfd.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    lines = [line for line in err.splitlines() if line.startswith("harvest: error:")]
    assert len(lines) == 1, err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.slow
def test_run_and_export_npz(session_dir, tmp_path, capfd, prefect_harness):
    store = tmp_path / "store"
    code, out, err = run_cli(capfd, "run", session_dir, "--store", store)
    assert code == 0, err
    assert "ps: 1/1" in err  # progress
    out_file = tmp_path / "out" / "walk.npz"
    code, out, err = run_cli(capfd, "export", session_dir, "--store", store, "--format", "npz", "--out", out_file)
    assert code == 0, err
    with np.load(out_file) as data:
        assert data["joints3d"].shape == (8, 1, 17, 3)  # one subject: a person axis of 1
        assert data["joints3d"].dtype == np.float32
        assert data["cov"].shape == (8, 1, 17, 3, 3)
        assert data["selected"].dtype == bool
        assert data["selected"].sum() == 17 * 6
        assert data["person_ids"].tolist() == [0]
        assert list(data["joint_names"])[:2] == ["nose", "left_eye"]
        assert data["frames"].tolist() == list(range(8))
        truth = np.load(session_dir / "groundtruth.npz")["joints3d"]
        assert np.linalg.norm(data["joints3d"][:, 0] - truth, axis=-1).mean() < 0.05


@pytest.mark.slow
def test_run_keypoint_session_of_several_people(tmp_path, capfd, prefect_harness):
    """A Pose2Sim-style keypoint session through the flow: everyone found, and a rerun answered
    from the store without a flow."""
    from harvest_tasks.synthetic.multiperson import make_multiperson_session

    synthetic = make_multiperson_session(tmp_path / "crowd", num_frames=8, num_people=2)
    config = tmp_path / "config.toml"
    config.write_text("chunk_frames = 4\n[fusion]\ngrid_size = 32\n")
    store = tmp_path / "store"
    code, out, err = run_cli(capfd, "run", synthetic.path, "--store", store, "--config", config)
    assert code == 0, err
    assert "persons=2" in out
    code, out, err = run_cli(capfd, "export", synthetic.path, "--store", store, "--format", "npz",
                             "--out", tmp_path / "crowd.npz")
    assert code == 0, err
    with np.load(tmp_path / "crowd.npz") as data:
        assert data["joints3d"].shape == (8, 2, 17, 3)
        error = np.linalg.norm(data["joints3d"][:, None] - synthetic.truth[:, :, None], axis=-1).mean(axis=(0, 3))
        assert sorted(error.argmin(axis=1).tolist()) == [0, 1] and error.min(axis=1).max() < 0.04
    code, _, err = run_cli(capfd, "run", synthetic.path, "--store", store, "--config", config)
    assert code == 0 and "nothing to compute" in err


@pytest.mark.slow
def test_nan_heatmaps_name_frame_camera_joint(session_dir, tmp_path, capfd, prefect_harness):
    session = copy_session(session_dir, tmp_path)
    heatmaps = zarr.open_group(str(session / "heatmaps.zarr"), mode="a")["heatmaps"]
    block = heatmaps[5]
    block[2, 9] = np.nan
    heatmaps[5] = block
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "frame 5", f"camera {zarr.open_group(str(session / 'heatmaps.zarr')).attrs['camera_names'][2]}",
                          "left_wrist", "NaN")
    assert not (tmp_path / "store" / "walk.zarr").exists()  # checked before anything is written


def test_missing_session(tmp_path, capfd):
    code, _, err = run_cli(capfd, "run", tmp_path / "nope", "--store", tmp_path / "store")
    assert_one_line_error(code, err, "does not exist")
    assert not (tmp_path / "store").exists()


def test_calibration_that_does_not_parse(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    (session / "calibration.toml").write_text("[cam01\nname = ")
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "calibration.toml")
    assert not (tmp_path / "store").exists()


def test_heatmap_cameras_that_do_not_match_calibration(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    group = zarr.open_group(str(session / "heatmaps.zarr"), mode="a")
    names = list(group.attrs["camera_names"])
    group.attrs["camera_names"] = names[:-1] + ["cam99"]
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "do not match", names[-1], "cam99")
    assert not (tmp_path / "store").exists()


def test_camera_without_video(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    shutil.rmtree(session / "heatmaps.zarr")
    (session / "session.toml").write_text('calibration = "calibration.toml"\n')
    (session / "videos").mkdir()
    (session / "videos" / "cam01.mp4").write_bytes(b"")
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "no video for calibrated cameras", "cam02")


def test_bad_config_field(session_dir, tmp_path, capfd):
    config = tmp_path / "c.toml"
    config.write_text("[fusion]\ngrid_size = 3\n")
    code, _, err = run_cli(capfd, "run", session_dir, "--store", tmp_path / "store", "--config", config)
    assert_one_line_error(code, err, "fusion.grid_size")


def test_export_before_run(session_dir, tmp_path, capfd):
    code, _, err = run_cli(capfd, "export", session_dir, "--store", tmp_path / "empty", "--format", "npz",
                           "--out", tmp_path / "x.npz")
    assert_one_line_error(code, err, "no session")
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.slow
def test_console_script_installed():
    harvest = shutil.which("harvest") or str(__import__("pathlib").Path(sys.executable).parent / "harvest")
    result = subprocess.run([harvest, "run", "/nonexistent/session"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("harvest: error: session directory")


# --------------------------------------------------------------------------- names that are paths

def files_under(root):
    return sorted(p.relative_to(root) for p in root.rglob("*"))


def test_camera_named_like_a_path_is_refused_and_nothing_is_written(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    calibration = session / "calibration.toml"
    calibration.write_text(calibration.read_text().replace('name = "cam01"', 'name = "../../x"'))
    group = zarr.open_group(str(session / "heatmaps.zarr"), mode="a")
    group.attrs["camera_names"] = ["../../x", *list(group.attrs["camera_names"])[1:]]
    before = files_under(tmp_path)
    store = tmp_path / "store"
    for args in (("run", session, "--store", store),
                 ("export", session, "--store", store, "--format", "coco", "--out", tmp_path / "out"),
                 ("export", session, "--store", store, "--format", "coco", "--crops", "--out", tmp_path / "out")):
        code, _, err = run_cli(capfd, *args)
        assert_one_line_error(code, err, "calibration.toml", "camera name '../../x'", "path separator")
    assert files_under(tmp_path) == before


@pytest.mark.parametrize("attr, kind", [("camera_names", "camera"), ("joint_names", "joint")])
def test_heatmap_names_that_are_paths_are_refused(session_dir, tmp_path, capfd, attr, kind):
    session = copy_session(session_dir, tmp_path)
    group = zarr.open_group(str(session / "heatmaps.zarr"), mode="a")
    group.attrs[attr] = [*list(group.attrs[attr])[:-1], "../up"]
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "heatmaps.zarr", f"attribute {attr}", f"{kind} name '../up'")
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize("extra, fragments", [
    ('session_id = ".."\n', ("field session_id", "session name '..'")),
    ('cameras = ["cam01", "cam02/../cam03"]\n', ("field cameras", "camera name 'cam02/../cam03'")),
    ('[videos]\n"../x" = "videos/a.mp4"\n', ("field videos", "camera name '../x'")),
])
def test_session_toml_names_that_are_paths_are_refused(session_dir, tmp_path, capfd, extra, fragments):
    session = copy_session(session_dir, tmp_path)
    (session / "session.toml").write_text('calibration = "calibration.toml"\nheatmaps = "heatmaps.zarr"\n' + extra)
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "session.toml", *fragments)
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize("persons, fragment", [
    ("0", "greater than or equal to 1"),
    ("-2", "greater than or equal to 1"),
    ('"two"', "valid integer"),
    ('"2"', "valid integer"),
    ("2.0", "valid integer"),
    ("true", "valid integer"),
])
def test_persons_that_is_no_count_of_people_is_refused_and_nothing_is_written(session_dir, tmp_path, capfd,
                                                                              persons, fragment):
    session = copy_session(session_dir, tmp_path)
    toml = session / "session.toml"
    toml.write_text(toml.read_text() + f"persons = {persons}\n")
    before = files_under(tmp_path)
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "session.toml", "field persons", fragment)
    assert files_under(tmp_path) == before


# --------------------------------------------------------------------------- other bad input

@pytest.mark.parametrize("roi, fragment", [
    ("nan,150,200", "X must be a finite number, got nan"),
    ("100,inf,200", "Y must be a finite number, got inf"),
    ("100,150,1e999", "SIDE must be a finite number, got inf"),
    ("100,150,200,nan", "ROTATION must be a finite number"),
    ("100,150,0", "SIDE must be positive"),
    ("100,150", "expected X,Y,SIDE[,ROTATION]"),
])
def test_predict3d_refuses_a_roi_that_is_not_finite_or_has_no_size(tmp_path, capfd, roi, fragment):
    code, out, err = run_cli(capfd, "predict3d", tmp_path / "image.png", "--model", tmp_path / "model.pt",
                             "--roi", roi)
    assert_one_line_error(code, err, f"--roi {roi}: {fragment}")
    assert out == ""


@pytest.mark.parametrize("frames, fragment", [
    ("8:2", "stop must be after start"),
    ("4:4", "stop must be after start"),
    ("a:4", "A and B must be whole numbers"),
    ("6", "must look like A:B"),
])
def test_frames_that_are_not_a_range_say_what_is_wrong(session_dir, tmp_path, capfd, frames, fragment):
    code, _, err = run_cli(capfd, "run", session_dir, "--store", tmp_path / "store", "--frames", frames)
    assert_one_line_error(code, err, f"--frames {frames}: {fragment}")
    assert "validation error" not in err
    assert not (tmp_path / "store").exists()


def test_binary_config_is_a_one_line_error_naming_the_file(session_dir, tmp_path, capfd):
    config = tmp_path / "weights.bin"
    config.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    code, _, err = run_cli(capfd, "run", session_dir, "--store", tmp_path / "store", "--config", config)
    assert_one_line_error(code, err, f"config {config} is not valid TOML", "not UTF-8")
    assert not (tmp_path / "store").exists()


def test_video_of_a_camera_the_calibration_does_not_have(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    shutil.rmtree(session / "heatmaps.zarr")
    (session / "session.toml").write_text('calibration = "calibration.toml"\n')
    (session / "videos").mkdir()
    for camera in ("cam01", "cam02", "cam03", "cam04", "cam05"):
        (session / "videos" / f"{camera}.mp4").write_bytes(b"")
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "has videos for cameras ['cam05'] the calibration does not have",
                          "session.toml's `cameras`")
    assert not (tmp_path / "store").exists()
    # cameras listed in session.toml leave the others out on purpose: now the empty videos fail
    (session / "session.toml").write_text('calibration = "calibration.toml"\ncameras = ["cam01", "cam02"]\n')
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "cam01.mp4")
    assert "cam05" not in err


def test_heatmaps_of_a_camera_the_calibration_does_not_have(session_dir, tmp_path, capfd):
    session = copy_session(session_dir, tmp_path)
    calibration = session / "calibration.toml"
    text = calibration.read_text()
    calibration.write_text(text[:text.index("[cam04]")] + text[text.index("[metadata]"):])
    code, _, err = run_cli(capfd, "run", session, "--store", tmp_path / "store")
    assert_one_line_error(code, err, "heatmaps.zarr has heatmaps for cameras ['cam04'] the calibration does not have")
    assert not (tmp_path / "store").exists()


@pytest.mark.slow
@pytest.mark.parametrize("body, code, stderr", [
    ("return 3", 3, ""),
    ("raise RuntimeError('a bug')", 1, "RuntimeError: a bug"),
    ("raise SystemExit('usage: wrong')", 1, "usage: wrong"),
])
def test_the_command_s_fast_exit_keeps_its_code_its_traceback_and_the_exit_handlers(tmp_path, body, code, stderr):
    """`harvest` (flows.cli.entry) ends the process without the interpreter's teardown, after
    joining threads and running the atexit handlers; a bug's traceback is still printed."""
    marker = tmp_path / "handler-ran"
    script = (f"import atexit, threading, time, flows.cli as cli\n"
              f"atexit.register(lambda: open({str(marker)!r}, 'w').write('ran'))\n"
              f"worker = threading.Thread(target=lambda: (time.sleep(0.3), open({str(marker)!r} + '.thread', 'w')))\n"
              f"def main():\n    worker.start()\n    {body}\n"
              f"cli.main = main\ncli.entry()\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == code
    assert stderr in done.stderr
    assert marker.read_text() == "ran"
    assert (tmp_path / "handler-ran.thread").exists()  # a non-daemon thread was joined first


def test_models_pull_takes_a_model_spec(capfd, monkeypatch):
    from flows.cli_parser import build_parser
    from harvest_tasks.heatmaps import models

    assert build_parser().parse_args(["models", "pull"]).model is None  # the default model
    assert build_parser().parse_args(["models", "pull", "--model", "blazepose-heavy"]).model == "blazepose-heavy"
    pulled = []

    def pull_models(names):
        pulled.append(names)
        return {n: models.ModelFiles(f"/c/{n}.tflite", f"/c/{n}.pt", f"/c/{n}.json") for n in names}

    monkeypatch.setattr(models, "pull_models", pull_models)  # no network: only what would be fetched
    for spec, landmark in [(None, "pose_landmark_full"), ("blazepose-heavy", "pose_landmark_heavy"),
                           ("blazepose-lite@/a/ckpt.pt", "pose_landmark_lite")]:
        code, out, _ = run_cli(capfd, "models", "pull", *(["--model", spec] if spec else []))
        assert code == 0 and pulled[-1] == (landmark, "pose_detection")
        assert out.splitlines() == [f"{n}: /c/{n}.pt" for n in pulled[-1]]
    assert run_cli(capfd, "models", "pull", "--model", "hourglass")[0] == 0
    assert pulled[-1] == ("pose_detection",)  # built here: only the detector to fetch
    code, _, err = run_cli(capfd, "models", "pull", "--model", "blazepose-heavyy")
    assert_one_line_error(code, err, "blazepose-heavyy")
    assert len(pulled) == 4


def test_personalize_prints_each_rounds_heldout_medians_and_each_joints_change():
    from flows.commands.learning import heldout_lines

    def figures(round_index, loco, missing_agreement=False):
        out = {"round": round_index, "reprojection_median_px": 10.0 + round_index, "loco_median_px": loco,
               "limb_stability_pct_median": 1.25, "loco_median_px_per_joint": {"nose": loco, "left_wrist": None}}
        if not missing_agreement:
            out["camera_agreement_median_px"] = 4.5
        return out

    round0 = {**figures(0, 20.0), "persons": [{"person": 3, "frames": 7, **figures(0, 21.0)},
                                              {"person": 5, "frames": 7, **figures(0, 19.0, True)}]}
    lines = heldout_lines("demo", [round0, figures(1, 15.0)])
    assert lines[0] == ("demo round 0 held-out frames: reprojection 10.00 px, leave-one-camera-out 20.00 px, "
                        "camera agreement 4.50 px, limb-length variation 1.25 % (medians)")
    assert lines[1].startswith("  person 3 (7 frames): reprojection 10.00 px, leave-one-camera-out 21.00 px")
    assert "camera agreement n/a" in lines[2]  # a figure the round lacks says so
    assert lines[3].startswith("demo round 1 held-out frames: reprojection 11.00 px, leave-one-camera-out 15.00 px")
    assert lines[4] == ("demo leave-one-camera-out per joint, round 0 -> 1 (px, medians): nose 20.0 -> 15.0, "
                        "left_wrist n/a -> n/a")
    assert len(heldout_lines("demo", [figures(0, 20.0)])) == 1  # one round: nothing to compare
