import flows  # noqa: F401, I001 - first: it turns Prefect's analytics off (flows/__init__.py) before Prefect loads
import os
from pathlib import Path
from typing import NoReturn

import pytest
from prefect.logging.configuration import setup_logging

# Prefect's console handler keeps the stream it first sees; configure it now, on the session's
# stream, not on the per-test capture stream of whichever test first runs a flow (closed after it).
setup_logging()


REPO_ROOT = Path(__file__).resolve().parents[1]
TEST_DATA = Path(__file__).resolve().parent / "data"

# The lanes (pyproject's markers): a test that takes one of these fixtures needs what they start
# or fetch, whether or not it says so itself.
FIXTURE_MARKERS = {
    "prefect_harness": ("server", "slow"),
    "multiperson_demo_round": ("model", "slow"),
    "shelf_dir": ("slow",),
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        for fixture, markers in FIXTURE_MARKERS.items():
            if fixture in getattr(item, "fixturenames", ()):
                for marker in markers:
                    item.add_marker(marker)


def under_ci() -> bool:
    """Whether the tests run in CI (`CI` set, as CI services set it, to anything but 0 or false)."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false")


def skip_or_fail(reason: str) -> NoReturn:
    """Skip a test whose input is missing on this machine (the real 2D model or the demo data that
    cannot be downloaded, the Shelf data), but fail it in CI, which has them all: there a skip would
    let a test pass without running."""
    if under_ci():
        pytest.fail(f"{reason} (CI has it: a test that needs it fails there rather than skips)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """Tests run flows whose tasks run in threads of their own: torch's own thread pool on top of
    them oversubscribes the two cores and makes everything many times slower."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def prefect_harness():
    """One Prefect test server for the whole session: the first flow run in a process is slow."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


def demo_inputs(tmp_path_factory, which: str):
    """A demo session with its frame sources and the generic model; skips (fails in CI) when they
    cannot be fetched."""
    from harvest_tasks.heatmaps.models.cache import FetchError
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video.opening import open_frames
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session

    try:
        root = build_demo_session(tmp_path_factory.mktemp("sessions"), which)
        model = load_heatmap_model("blazepose-full", device="cpu")
    except FetchError as exc:
        skip_or_fail(f"cannot download the demo or the model: {exc}")
    session = load_session(root)
    sources = [open_frames(root / session.manifest.videos[c]) for c in session.camera_names]
    return session, sources, model


def write_noise_video_session(root, rig, num_frames, rng):
    """A session directory with the rig's calibration and one blurred-noise mp4 per camera."""
    import cv2
    import numpy as np

    from harvest_tasks.session.calibration import save_calibration_toml

    (root / "videos").mkdir(parents=True)
    save_calibration_toml(rig, root / "calibration.toml")
    for camera in rig.names:
        writer = cv2.VideoWriter(str(root / "videos" / f"{camera}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (320, 240))
        for _ in range(num_frames):
            writer.write(cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (9, 9), 3))
        writer.release()
    return root


@pytest.fixture
def rig():
    """The 4-camera 320x240 rig of the tiny video sessions; a module that needs another rig defines its own."""
    from harvest_tasks.geometry.camera import random_rig

    return random_rig(4, radius=4.5, height=1.6, size=(320, 240), focal=180.0, seed=1, target=(0.0, 0.0, 0.9))


def tiny_video_session(tmp_path, rig, num_frames=24):
    """A noise-video session of the rig in tmp_path/tiny."""
    import numpy as np

    return write_noise_video_session(tmp_path / "tiny", rig, num_frames, np.random.default_rng(0))


def fake_round(group, rig, num_frames=24, seed=0, heatmap_size=64):
    """A finished round 0 in a store of COCO-17 joints: walking-body means, 70% selected, ROIs, noisy peaks."""
    import numpy as np

    from harvest_tasks.store.layout import round_group
    from harvest_tasks.synthetic.scenes import person_roi, walking_sequence
    from storage_schemas.skeleton import load_skeleton

    skeleton = load_skeleton("coco17")
    rng = np.random.default_rng(seed)
    mean = walking_sequence(num_frames, 30.0, skeleton, seed=seed)
    pixels = np.moveaxis(rig.project(mean), 0, 1)  # (F, C, J, 2)
    rois = np.stack([[person_roi(pixels[f, c], heatmap_size) for c in range(len(rig))] for f in range(num_frames)])
    peaks = np.concatenate([pixels + rng.normal(0, 2.0, pixels.shape), rng.uniform(0.2, 1.0, pixels.shape[:3] + (1,))], -1)
    selected = rng.random((num_frames, skeleton.num_joints)) < 0.7
    r = round_group(group, 0)
    r.attrs["evidence"] = "subject"
    r.create_array("mean", data=mean.astype(np.float32)[:, None])  # one subject: a person axis of 1
    r.create_array("selected", data=selected[:, None])
    r.create_array("selection_weight", data=selected.astype(np.float32)[:, None])  # soft_band 0's weights
    r.create_array("cov", data=np.broadcast_to(np.float32(1e-4) * np.eye(3, dtype=np.float32),
                                               (num_frames, 1, skeleton.num_joints, 3, 3)).copy())
    r.create_array("rois", data=rois)
    r.create_array("peaks", data=peaks.astype(np.float32)[:, None])
    for stage in ("ps", "selection"):
        r.create_array(f"done/{stage}", data=np.ones(1, bool))
    return r, mean, selected, rois, peaks


@pytest.fixture
def tiny_round(tmp_path, rig):
    """A tiny noise-video session with a finished fake round 0 "harvested" by the hourglass
    model in tmp_path/store: (session, store URI, session group)."""
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.store.layout import open_session
    from storage_schemas.skeleton import load_skeleton

    skeleton = load_skeleton("coco17")
    session = load_session(tiny_video_session(tmp_path, rig))
    store = str(tmp_path / "store")
    group = open_session(store, session.session_id, joint_names=list(skeleton.joint_names), camera_names=rig.names,
                         skeleton=skeleton.model_dump(mode="json"))
    r, *_ = fake_round(group, session.rig)
    r.attrs.update({"heatmap_model": "hourglass", "frame_start": 0, "frame_stop": 24,
                    "heatmap_weights_sha256": load_heatmap_model("hourglass", device="cpu").weights_sha256})
    return session, store, group


# A personalisation round small enough for a test: one epoch over two frames.
FAST_PERSONALIZE = {"epochs": 1, "block_frames": 6, "min_annotations": 10, "batch_size": 4, "max_train_frames": 2}


def _mp4_atoms(data, start, end):
    """(kind, offset, size, header size) of each MP4 box in data[start:end]."""
    import struct

    i = start
    while i < end:
        size, kind = struct.unpack(">I4s", data[i:i + 8])
        header = 8
        if size == 1:
            size, header = struct.unpack(">Q", data[i + 8:i + 16])[0], 16
        elif size == 0:
            size = end - i
        yield kind, i, size, header
        i += size


def faststart(data: bytes) -> bytes:
    """The same MP4 with its index (moov) moved before the media data, as `ffmpeg -movflags
    +faststart` writes it: a recording cut short then keeps its header."""
    import struct

    top = list(_mp4_atoms(data, 0, len(data)))
    moov = next(a for a in top if a[0] == b"moov")
    mdat = next(a for a in top if a[0] == b"mdat")
    assert moov[1] > mdat[1], "already faststart"
    index = bytearray(data[moov[1]:moov[1] + moov[2]])
    shift = len(index)

    def fix(start, end):
        for kind, i, size, header in _mp4_atoms(index, start, end):
            if kind in (b"trak", b"mdia", b"minf", b"stbl"):
                fix(i + header, i + size)
            elif kind in (b"stco", b"co64"):
                width, fmt = (4, ">I") if kind == b"stco" else (8, ">Q")
                count = struct.unpack(">I", index[i + 12:i + 16])[0]
                for k in range(count):
                    o = i + 16 + width * k
                    index[o:o + width] = struct.pack(fmt, struct.unpack(fmt, index[o:o + width])[0] + shift)

    fix(8, len(index))
    out = bytearray()
    for kind, i, size, _ in top:
        if kind == b"moov":
            continue
        if kind == b"mdat":
            out += index
        out += data[i:i + size]
    return bytes(out)


@pytest.fixture(scope="session")
def shelf_dir():
    """The Shelf test range (frames 300-600; see its README): HARVEST_SHELF_DATA, else the
    workplace's shared data beside the repository; skips (fails in CI) where it is absent."""
    directory = Path(os.environ.get("HARVEST_SHELF_DATA", Path(__file__).parents[2] / "shared/data/shelf"))
    if not (directory / "gt.txt").is_file():
        skip_or_fail(f"Shelf data not found at {directory} (set HARVEST_SHELF_DATA to its folder)")
    return directory


# Frames of Demo_MultiPerson the multi-person video tests harvest (the tile search runs at frame 0).
MULTIPERSON_DEMO_FRAMES = 12


@pytest.fixture(scope="session")
def multiperson_demo_round(tmp_path_factory):
    """Round 0 of Pose2Sim's Demo_MultiPerson, frames 0-11, harvested with the generic model (PS at
    grid 32, chunks of 6 frames): its HarvestContext. Skips (fails in CI) when the demo or the
    model cannot be fetched."""
    from harvest_tasks.heatmaps.models.cache import FetchError
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from storage_schemas.configs import FusionConfig, PipelineConfig
    from storage_schemas.manifest import FrameRange

    try:
        root = build_demo_session(tmp_path_factory.mktemp("sessions"), "Demo_MultiPerson")
        ctx = HarvestContext(load_session(root, frames=FrameRange(start=0, stop=MULTIPERSON_DEMO_FRAMES)),
                             str(tmp_path_factory.mktemp("store")),
                             PipelineConfig(chunk_frames=6, fusion=FusionConfig(grid_size=32)))
        run_all_stages(ctx)
    except FetchError as exc:
        skip_or_fail(f"cannot download the demo or the model: {exc}")
    return ctx
