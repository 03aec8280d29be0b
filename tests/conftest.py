import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")

import pytest  # noqa: E402
from prefect.logging.configuration import setup_logging  # noqa: E402

# Prefect's console handler keeps the stream it first sees; configure it now, on the session's
# stream, not on the per-test capture stream of whichever test first runs a flow (closed after it).
setup_logging()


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
    """A demo session with its frame sources and the generic model; skips when they cannot be fetched."""
    from harvest_tasks.heatmaps.models.cache import FetchError
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video import open_frames
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session

    try:
        root = build_demo_session(tmp_path_factory.mktemp("sessions"), which)
        model = load_heatmap_model("blazepose-full", device="cpu")
    except FetchError as exc:
        pytest.skip(f"cannot download the demo or the model: {exc}")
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
