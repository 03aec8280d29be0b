"""BlazePose GHUM heavy (and lite) from the npm package @mediapipe/pose: the conversion against
OpenCV running the original .tflite, the model spec, and the fetch's failures.

The real models come through the harvest cache (`pull_models`, which fetches the npm tarball
once); the tests that need them skip when it cannot be fetched, and fail instead under CI. The
failure tests run on a private cache and never reach the network.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import io
import shutil
import tarfile
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import skip_or_fail
from storage_schemas.errors import user_error
from harvest_tasks.heatmaps.models import cache as cache_mod
from harvest_tasks.heatmaps.models.blazepose import BLAZEPOSE_VARIANTS, COCO17_NAMES, to_input_tensor
from harvest_tasks.heatmaps.models.cache import FetchError, IntegrityError, ModelError
from harvest_tasks.heatmaps.models.fetch import MEDIAPIPE_POSE_NPM, MODEL_MEMBERS, pull_models
from harvest_tasks.heatmaps.registry import load_heatmap_model, parse_model_spec
from storage_schemas.configs import HeatmapConfig
from tests.harvest_tasks.heatmaps.models.test_models_blazepose import assert_heatmap_logits_match, opencv_outputs
from tests.harvest_tasks.heatmaps.models.test_models_blazepose import crops  # noqa: F401 - the fixture: four person crops of the demo

HEAVY = MODEL_MEMBERS["pose_landmark_heavy"]
NPM_FOLDER = HEAVY.cache_folder
assert NPM_FOLDER == "mediapipe-pose-0.5.1675469404"


@functools.cache
def _real_files(cached_name: str):
    try:
        return pull_models(names=(cached_name,))[cached_name]
    except FetchError as exc:
        skip_or_fail(f"cannot download {'@'.join(MEDIAPIPE_POSE_NPM)}: {exc}")


@pytest.fixture(scope="module")
def heavy_files():
    return _real_files("pose_landmark_heavy")


@pytest.mark.slow
@pytest.mark.parametrize("channels_last", [False, True], ids=["contiguous", "channels_last"])
@pytest.mark.parametrize("variant", ["blazepose-heavy", "blazepose-lite"])
def test_conversion_matches_the_original_tflite(variant, channels_last, crops):  # noqa: F811 - the imported fixture
    from harvest_tasks.heatmaps.models.blazepose import BlazePoseLandmark

    files = _real_files(BLAZEPOSE_VARIANTS[variant])
    model = BlazePoseLandmark.from_files(files.spec, files.state_dict).eval()
    if channels_last:  # as the shared inference models run on a CPU
        model.channels_last()
    with torch.inference_mode():
        ours = {k: v.numpy() for k, v in model(to_input_tensor(crops)).items()}
    reference = opencv_outputs(files.tflite, crops)
    assert_heatmap_logits_match(ours["heatmap_logits"], reference["Identity_3"], variant)
    np.testing.assert_allclose(ours["landmarks"].reshape(4, -1), reference["Identity"], atol=5e-3, rtol=1e-4)
    np.testing.assert_allclose(ours["world_landmarks"].reshape(4, -1), reference["Identity_4"], atol=1e-4)
    np.testing.assert_allclose(ours["pose_presence"], reference["Identity_1"][:, 0], atol=1e-5)
    assert (ours["pose_presence"] > 0.5).all()  # the demo's subject is found in every crop


def test_spec_parsing_and_config():
    assert parse_model_spec("blazepose-heavy").name == "blazepose-heavy"
    spec = parse_model_spec("blazepose-heavy@/a/finetuned.pt")
    assert (spec.name, str(spec.checkpoint)) == ("blazepose-heavy", "/a/finetuned.pt")
    assert HeatmapConfig(model="blazepose-heavy@/a/finetuned.pt").model == "blazepose-heavy@/a/finetuned.pt"
    with pytest.raises(ModelError, match="blazepose-heavy") as info:  # the known ones are listed
        parse_model_spec("blazepose-heavyy")
    assert "\n" not in str(info.value)


@pytest.mark.slow
@pytest.mark.model
def test_heavy_through_the_registry_and_its_checkpoints(heavy_files, crops, tmp_path):  # noqa: F811
    model = load_heatmap_model("blazepose-heavy", device="cpu")
    assert model.model_id == "blazepose-heavy"
    assert (model.input_size, model.heatmap_size, model.heatmap_offset) == (256, 64, 0.0)
    assert model.joint_names == COCO17_NAMES
    x = to_input_tensor(crops[:1])
    assert model.heatmaps(x).shape == (1, 17, 64, 64)

    # fine-tuned weights of the heavy architecture load by `blazepose-heavy@<checkpoint>`
    state = {k: v.clone() for k, v in model.module.state_dict().items()}
    first = next(iter(state))
    state[first] += 0.01
    torch.save(state, tmp_path / "finetuned.pt")
    tuned = load_heatmap_model(f"blazepose-heavy@{tmp_path / 'finetuned.pt'}", device="cpu")
    assert tuned.model_id == f"blazepose-heavy@{tmp_path / 'finetuned.pt'}"
    assert torch.equal(tuned.module.state_dict()[first], state[first])
    assert tuned.weights_sha256 != model.weights_sha256

    # the full model's weights do not fit the heavy architecture: one line, naming it
    full = load_heatmap_model("blazepose-full", device="cpu")
    torch.save(full.module.state_dict(), tmp_path / "full.pt")
    with pytest.raises(ValueError, match="does not fit blazepose-heavy") as info:
        load_heatmap_model(f"blazepose-heavy@{tmp_path / 'full.pt'}", device="cpu")
    assert "\n" not in str(info.value)


# --- the fetch's failures: a private cache, no network --------------------------------------


def _npm_folder(cache: Path) -> Path:
    return cache / "models" / NPM_FOLDER


def _written(cache: Path) -> list[str]:
    """Everything under the cache but its (empty) lock files."""
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if p.is_file() and not p.name.endswith(".lock"))


def _tarball(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tf:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _fake_npm_pack(tarball: bytes, calls: list | None = None):
    def fake(package, version, dest):
        if calls is not None:
            calls.append((package, version))
        out = dest / "mediapipe-pose-0.5.1675469404.tgz"
        out.write_bytes(tarball)
        return out
    return fake


def _offline(*args):
    raise FetchError("no network")


def _assert_one_line_user_error(err: BaseException) -> None:
    assert "\n" not in str(err)
    assert user_error(err) is err  # a HarvestError: the CLI prints its one line and exits 2


@pytest.fixture
def unreachable_registry(monkeypatch):
    """npm and the plain download both aimed at a closed local port, npm without its retries."""
    monkeypatch.setattr(cache_mod, "NPM_REGISTRY", "http://127.0.0.1:9")
    monkeypatch.setenv("npm_config_fetch_retries", "0")


@pytest.mark.slow
@pytest.mark.parametrize("with_npm", [True, False], ids=["npm", "plain-download"])
def test_no_network_is_one_line_naming_the_model_and_how_to_get_it(with_npm, unreachable_registry, tmp_path,
                                                                   monkeypatch):
    if with_npm and shutil.which("npm") is None:
        pytest.skip("npm is not installed here")
    if not with_npm:
        monkeypatch.setattr(cache_mod.shutil, "which", lambda name: None)
    with pytest.raises(FetchError) as info:
        pull_models(tmp_path, names=("pose_landmark_heavy",))
    message = str(info.value)
    _assert_one_line_user_error(info.value)
    assert "pose_landmark_heavy.tflite" in message
    assert "npm pack @mediapipe/pose@0.5.1675469404" in message
    assert "https://registry.npmjs.org/@mediapipe/pose/-/pose-0.5.1675469404.tgz" in message
    assert ("ECONNREFUSED" in message) if with_npm else ("127.0.0.1:9" in message)
    assert _written(tmp_path) == []


@pytest.mark.model
def test_the_registry_names_the_spec(unreachable_registry, tmp_path, monkeypatch):
    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path))
    monkeypatch.setattr(cache_mod, "npm_pack", _offline)
    with pytest.raises(FetchError, match=r"^heatmap model blazepose-heavy: cannot fetch .*no network") as info:
        load_heatmap_model("blazepose-heavy", device="cpu")
    _assert_one_line_user_error(info.value)
    assert _written(tmp_path) == []


def test_a_wrong_sha256_writes_nothing(tmp_path, monkeypatch):
    altered = b"\0" * HEAVY.size  # the right size, not the pinned bytes
    monkeypatch.setattr(cache_mod, "npm_pack", _fake_npm_pack(_tarball({HEAVY.member: altered})))
    with pytest.raises(IntegrityError, match="sha256 mismatch for package/pose_landmark_heavy.tflite") as info:
        cache_mod.ensure_members({"pose_landmark_heavy": HEAVY}, tmp_path)
    _assert_one_line_user_error(info.value)
    assert _written(tmp_path) == []

    # through pull_models, which takes both models of the tarball: neither is written
    lite = MODEL_MEMBERS["pose_landmark_lite"]
    monkeypatch.setattr(cache_mod, "npm_pack", _fake_npm_pack(_tarball({HEAVY.member: altered, lite.member: b"lite"})))
    with pytest.raises(IntegrityError, match="sha256 mismatch for package/pose_landmark_") as info:
        pull_models(tmp_path, names=("pose_landmark_heavy",))
    _assert_one_line_user_error(info.value)
    assert _written(tmp_path) == []


@pytest.mark.parametrize("damage", ["truncated", "not-gzip", "no-member"])
def test_a_bad_tarball_writes_nothing(damage, tmp_path, monkeypatch):
    whole = _tarball({HEAVY.member: b"x" * 4096, "package/README.md": b"readme"})
    tarball = {"truncated": whole[: len(whole) // 2], "not-gzip": b"<html>proxy error</html>",
               "no-member": _tarball({"package/README.md": b"readme"})}[damage]
    monkeypatch.setattr(cache_mod, "npm_pack", _fake_npm_pack(tarball))
    with pytest.raises(IntegrityError) as info:
        pull_models(tmp_path, names=("pose_landmark_heavy",))
    _assert_one_line_user_error(info.value)
    assert _written(tmp_path) == []


def _damaged_cache(cache: Path, good: bytes, damage: str) -> bytes:
    """A private cache holding a truncated or a one-bit-altered heavy .tflite; its bytes."""
    bad = good[: len(good) // 3] if damage == "truncated" else good[:1000] + bytes([good[1000] ^ 1]) + good[1001:]
    folder = _npm_folder(cache)
    folder.mkdir(parents=True)
    (folder / "pose_landmark_heavy.tflite").write_bytes(bad)
    return bad


@pytest.mark.parametrize("damage", ["truncated", "altered"])
def test_a_bad_cached_tflite_offline_is_one_line_and_never_converted(damage, heavy_files, tmp_path, monkeypatch):
    bad = _damaged_cache(tmp_path, heavy_files.tflite.read_bytes(), damage)
    monkeypatch.setattr(cache_mod, "npm_pack", _offline)
    with pytest.raises(FetchError) as info:
        pull_models(tmp_path, names=("pose_landmark_heavy",))
    _assert_one_line_user_error(info.value)
    assert _written(tmp_path) == [f"models/{NPM_FOLDER}/pose_landmark_heavy.tflite"]  # the test's own file
    assert (_npm_folder(tmp_path) / "pose_landmark_heavy.tflite").read_bytes() == bad


@pytest.mark.slow
def test_a_bad_cached_tflite_is_fetched_afresh(heavy_files, tmp_path, monkeypatch):
    good = heavy_files.tflite.read_bytes()
    _damaged_cache(tmp_path, good, "truncated")
    calls = []
    tarball = _tarball({HEAVY.member: good, MODEL_MEMBERS["pose_landmark_lite"].member: _real_files(
        "pose_landmark_lite").tflite.read_bytes()})
    monkeypatch.setattr(cache_mod, "npm_pack", _fake_npm_pack(tarball, calls))
    files = pull_models(tmp_path, names=("pose_landmark_heavy",))["pose_landmark_heavy"]
    assert calls == [MEDIAPIPE_POSE_NPM]
    assert hashlib.sha256(files.tflite.read_bytes()).hexdigest() == HEAVY.sha256
    assert files.state_dict.is_file() and files.spec.is_file()


def test_an_interrupted_write_leaves_no_half_file(tmp_path, monkeypatch):
    """Members are written to a temporary file and renamed: interrupted before the rename (the
    stand-in for a kill), nothing is under the model's name; what a killed run left behind (its
    download folder, a temporary file) goes at the next fetch."""
    import harvest_tasks.store.atomic as atomic_mod

    data = b"heavy model bytes"
    pinned = {"pose_landmark_heavy": cache_mod.NpmMember(
        *MEDIAPIPE_POSE_NPM, HEAVY.member, hashlib.sha256(data).hexdigest(), len(data))}
    monkeypatch.setattr(cache_mod, "npm_pack", _fake_npm_pack(_tarball({HEAVY.member: data})))

    def killed(*args):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(atomic_mod.os, "replace", killed)
        with pytest.raises(KeyboardInterrupt):
            cache_mod.ensure_members(pinned, tmp_path)
    assert _written(tmp_path) == []

    (tmp_path / ".download-killed").mkdir()
    (tmp_path / ".download-killed" / "pose.tgz").write_bytes(b"half a tarball")
    (tmp_path / ".pose_landmark_heavy.tflite.abc123.tmp").write_bytes(b"half a model")
    out = cache_mod.ensure_members(pinned, tmp_path)
    assert out["pose_landmark_heavy"].read_bytes() == data
    assert _written(tmp_path) == ["pose_landmark_heavy.tflite"]


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.mark.slow
def test_plain_download_uses_the_registry_tarball_address(tmp_path, monkeypatch):
    """Without npm the tarball comes from <registry>/@mediapipe/pose/-/pose-<version>.tgz."""
    served = tmp_path / "registry" / "@mediapipe" / "pose" / "-"
    served.mkdir(parents=True)
    (served / "pose-0.5.1675469404.tgz").write_bytes(b"the tarball")
    handler = functools.partial(_QuietHandler, directory=str(tmp_path / "registry"))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        monkeypatch.setattr(cache_mod, "NPM_REGISTRY", f"http://127.0.0.1:{server.server_address[1]}/")
        monkeypatch.setattr(cache_mod.shutil, "which", lambda name: None)
        out = cache_mod.npm_pack(*MEDIAPIPE_POSE_NPM, tmp_path / "download")
    finally:
        server.shutdown()
        server.server_close()
    assert out.read_bytes() == b"the tarball"
