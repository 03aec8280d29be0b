"""Model cache: offline warm path, one-line errors, hash checks, re-conversion."""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
import torch

from tests.conftest import skip_or_fail
from harvest_tasks.heatmaps.models import cache as cache_mod
from harvest_tasks.cache_dir import cache_root
from harvest_tasks.heatmaps.models.cache import FetchError, IntegrityError, ModelError
from harvest_tasks.heatmaps.models.fetch import MODEL_MEMBERS, pull_models


@pytest.fixture(scope="module")
def warm():
    try:
        return pull_models()
    except FetchError as exc:
        skip_or_fail(f"cannot download mediapipe wheel: {exc}")


@pytest.fixture
def no_network(monkeypatch):
    calls = []

    def boom(*a, **k):
        calls.append(a)
        raise AssertionError("pip / network must not be used with a warm cache")

    monkeypatch.setattr(cache_mod, "pip_download", boom)
    return calls


def _seed(tmp_path: Path, warm) -> Path:
    """A private cache holding only the two .tflite files from the warm cache."""
    d = tmp_path / "models" / "mediapipe-0.10.21"
    d.mkdir(parents=True)
    for files in warm.values():
        shutil.copy(files.tflite, d / files.tflite.name)
    return d


def test_cache_root_from_env(tmp_path, monkeypatch):
    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c"
    assert cache_root(tmp_path / "x") == tmp_path / "x"
    monkeypatch.delenv("HARVEST_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_root() == tmp_path / ".cache" / "harvest"


def test_warm_cache_needs_no_pip(warm, no_network):
    again = pull_models()
    assert again == warm
    assert not no_network
    for files in again.values():
        sd = torch.load(files.state_dict, weights_only=True)
        assert sd
        assert all(isinstance(v, torch.Tensor) for v in sd.values())


@pytest.mark.slow
def test_conversion_from_tflite_only_offline(warm, tmp_path, no_network):
    d = _seed(tmp_path, warm)
    files = pull_models(tmp_path, names=("pose_detection",))["pose_detection"]
    assert files.state_dict.parent == d
    assert files.spec.is_file()
    # a corrupted state dict is detected (digest recorded in the spec) and rebuilt offline
    files.state_dict.write_bytes(b"garbage")
    files2 = pull_models(tmp_path, names=("pose_detection",))["pose_detection"]
    sd = torch.load(files2.state_dict, weights_only=True)
    assert set(sd) == set(torch.load(warm["pose_detection"].state_dict, weights_only=True))
    assert not no_network


def _fake_wheel(members: dict[str, bytes]):
    def fake(requirement, dest, **kw):
        dest.mkdir(parents=True, exist_ok=True)
        p = dest / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl"
        with zipfile.ZipFile(p, "w") as z:
            for name, data in members.items():
                z.writestr(name, data)
        return p
    return fake


def test_hash_mismatch_is_an_integrity_error(tmp_path, monkeypatch):
    bad = {m.member: b"not the model" for m in MODEL_MEMBERS.values()}
    monkeypatch.setattr(cache_mod, "pip_download", _fake_wheel(bad))
    with pytest.raises(IntegrityError, match="sha256 mismatch") as ei:
        pull_models(tmp_path)
    assert "\n" not in str(ei.value)
    assert not list((tmp_path / "models" / "mediapipe-0.10.21").glob("*.tflite"))


def test_tampered_cached_file_is_refetched(warm, tmp_path, monkeypatch):
    d = _seed(tmp_path, warm)
    (d / "pose_detection.tflite").write_bytes(b"tampered")
    good = {MODEL_MEMBERS[k].member: Path(files.tflite).read_bytes() for k, files in warm.items()}
    calls = []
    fake = _fake_wheel(good)
    monkeypatch.setattr(cache_mod, "pip_download", lambda *a, **k: calls.append(a) or fake(*a, **k))
    files = pull_models(tmp_path, names=("pose_detection",))
    assert len(calls) == 1
    assert cache_mod.sha256_file(files["pose_detection"].tflite) == MODEL_MEMBERS["pose_detection"].sha256


def test_pip_failure_is_a_one_line_fetch_error(tmp_path, monkeypatch):
    def fake_run(cmd, **kw):
        assert cmd[1:4] == ["-m", "pip", "download"]
        return subprocess.CompletedProcess(cmd, 1, "", "Looking in indexes...\nERROR: Could not find a version "
                                           "that satisfies the requirement mediapipe==0.10.21\n")
    monkeypatch.setattr(cache_mod.subprocess, "run", fake_run)
    with pytest.raises(FetchError) as ei:
        pull_models(tmp_path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert "Could not find a version" in msg
    assert isinstance(ei.value, ModelError)


def test_unknown_model_name(tmp_path):
    with pytest.raises(ModelError, match="unknown model"):
        pull_models(tmp_path, names=("nope",))
