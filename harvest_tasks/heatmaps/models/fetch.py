"""Fetch pinned model files / demo data from PyPI wheels into the local cache.

* :func:`pull_models` -- MediaPipe BlazePose ``.tflite`` files from the
  ``mediapipe==0.10.21`` wheel (never installed, only downloaded), converted
  to a torch state dict (``.pt``) plus a JSON graph spec (``.json``).
* :func:`pull_demo_video` -- Pose2Sim demo videos from the ``pose2sim==0.10.49``
  wheel (real multi-camera footage for tests).

With a warm cache (files present, digests matching) no pip / network call is
made.  Failures raise :class:`~harvest_tasks.heatmaps.models.cache.ModelError`.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from harvest_tasks.cache_dir import cache_root

from .cache import (
    IntegrityError,
    ModelError,
    WheelMember,
    atomic_write_bytes,
    cache_lock,
    ensure_wheel_members,
    sha256_file,
)
from .tflite_graph import parse_tflite
from .tflite_spec import graph_to_spec

__all__ = [
    "MEDIAPIPE_REQUIREMENT",
    "MODEL_MEMBERS",
    "DEMO_REQUIREMENT",
    "DEMO_VIDEOS",
    "CONVERTER_VERSION",
    "ModelFiles",
    "pull_models",
    "pull_demo_video",
    "load_state_dict",
    "load_spec",
]

MEDIAPIPE_REQUIREMENT = "mediapipe==0.10.21"
_MP_PLATFORM = "manylinux_2_28_x86_64"  # pinned wheel (cp311); the digests below are of its members
_MP_PYVER = "3.11"

MODEL_MEMBERS: dict[str, WheelMember] = {
    "pose_landmark_full": WheelMember(
        MEDIAPIPE_REQUIREMENT, "mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
        "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f", 6_440_512,
        _MP_PLATFORM, _MP_PYVER),
    "pose_detection": WheelMember(
        MEDIAPIPE_REQUIREMENT, "mediapipe/modules/pose_detection/pose_detection.tflite",
        "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c", 2_959_046,
        _MP_PLATFORM, _MP_PYVER),
}

DEMO_REQUIREMENT = "pose2sim==0.10.49"
DEMO_VIDEOS: dict[str, WheelMember] = {
    cam: WheelMember(DEMO_REQUIREMENT, f"Pose2Sim/Demo_SinglePerson/videos/{cam}.mp4", sha, size)
    for cam, sha, size in [
        ("cam01", "cf4f2816c86bea4bfbea255333d8626ff32a3ecabdab8b0fb147cea9167fde3a", 387_775),
        ("cam02", "94ff87cf978b8406e8aa36ab3c5362e72848994e87652f0dc7a33c315e8e0442", 540_548),
        ("cam03", "b8b329f832f178f27ecb78d024d5026b96c6adb36c387bfe2c0af85eab8a11ca", 1_709_101),
        ("cam04", "b5c0e7863fd70d008e7178d3c556b045b0ea5f78fcd61ca548a0b2e807e641f7", 1_772_999),
    ]
}

# bump when the spec / state-dict layout produced by graph_to_spec changes
CONVERTER_VERSION = 1


@dataclass(frozen=True)
class ModelFiles:
    tflite: Path  # original file, sha256-verified
    state_dict: Path  # torch state dict (load with weights_only=True)
    spec: Path  # JSON graph spec for TFLiteModule


def _models_dir(cache_dir) -> Path:
    return cache_root(cache_dir) / "models" / MEDIAPIPE_REQUIREMENT.replace("==", "-")


def load_spec(path: str | os.PathLike) -> dict:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def load_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)


def _converted_ok(files: ModelFiles, source_sha: str) -> bool:
    if not (files.spec.is_file() and files.state_dict.is_file()):
        return False
    try:
        meta = load_spec(files.spec).get("meta", {})
    except (OSError, ValueError):
        return False
    return (meta.get("source_sha256") == source_sha
            and meta.get("converter_version") == CONVERTER_VERSION
            and meta.get("state_dict_sha256") == sha256_file(files.state_dict))


def _convert(name: str, files: ModelFiles, member: WheelMember) -> None:
    try:
        spec, state = graph_to_spec(
            parse_tflite(files.tflite), model=name, source=f"{member.requirement}:{member.member}",
            source_sha256=member.sha256, converter_version=CONVERTER_VERSION)
    except (ValueError, NotImplementedError) as exc:
        raise ModelError(f"converting {files.tflite.name} failed: {exc}") from None
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(files.state_dict, buf.getvalue())
    spec["meta"]["state_dict_sha256"] = sha256_file(files.state_dict)
    atomic_write_bytes(files.spec, json.dumps(spec, indent=1).encode("utf-8"))


def pull_models(cache_dir: str | os.PathLike | None = None,
                names: tuple[str, ...] = ("pose_landmark_full", "pose_detection")) -> dict[str, ModelFiles]:
    """Ensure the pinned BlazePose models are in the cache, converted; return their paths.

    Returns ``{name: ModelFiles(tflite, state_dict, spec)}`` for ``names`` (keys of
    :data:`MODEL_MEMBERS`).  The cache lives in ``cache_dir`` / ``$HARVEST_CACHE``
    / ``~/.cache/harvest``, under ``models/mediapipe-0.10.21/``.
    """
    unknown = [n for n in names if n not in MODEL_MEMBERS]
    if unknown:
        raise ModelError(f"unknown model(s) {unknown}; known: {sorted(MODEL_MEMBERS)}")
    d = _models_dir(cache_dir)
    members = MODEL_MEMBERS
    tflites = ensure_wheel_members(members, d)  # all of them: one wheel download serves every model
    out: dict[str, ModelFiles] = {}
    for n in names:
        files = ModelFiles(tflites[n], d / f"{n}.pt", d / f"{n}.json")
        if not _converted_ok(files, members[n].sha256):
            with cache_lock(d, "convert"):
                if not _converted_ok(files, members[n].sha256):
                    _convert(n, files, members[n])
            if not _converted_ok(files, members[n].sha256):
                raise IntegrityError(f"converted files for {n} in {d} failed verification")
        out[n] = files
    return out


def pull_demo_video(cam: str = "cam01", cache_dir: str | os.PathLike | None = None) -> Path:
    """Path to a Pose2Sim ``Demo_SinglePerson`` video (1080x1920 portrait, 100 frames)."""
    if cam not in DEMO_VIDEOS:
        raise ModelError(f"unknown demo video {cam!r}; known: {sorted(DEMO_VIDEOS)}")
    d = cache_root(cache_dir) / "data" / DEMO_REQUIREMENT.replace("==", "-")
    return ensure_wheel_members(DEMO_VIDEOS, d)[cam]  # all cams: one wheel download
