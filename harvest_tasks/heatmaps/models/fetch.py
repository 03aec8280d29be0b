"""Fetch pinned model files / demo data from package registries into the local cache.

* :func:`pull_models` -- MediaPipe BlazePose ``.tflite`` files, converted to a
  torch state dict (``.pt``) plus a JSON graph spec (``.json``): the detector and
  the *full* landmark model from the ``mediapipe==0.10.21`` wheel (never
  installed, only downloaded), the *lite* and *heavy* landmark models from the
  npm package ``@mediapipe/pose@0.5.1675469404`` (Apache-2.0; its *full* model is
  byte-identical to the wheel's).
* :func:`pull_demo_video` -- Pose2Sim demo videos from the ``pose2sim==0.10.49``
  wheel (real multi-camera footage for tests).

With a warm cache (files present, digests matching) no pip / network call is
made.  Failures raise :class:`~harvest_tasks.heatmaps.models.cache.ModelError`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import torch

from harvest_tasks.cache_dir import cache_root

from .cache import (
    ArchiveMember,
    IntegrityError,
    ModelError,
    NpmMember,
    WheelMember,
    atomic_write_bytes,
    cache_lock,
    ensure_members,
    sha256_file,
)
from .tflite_graph import parse_tflite
from .tflite_spec import graph_to_spec

__all__ = [
    "MEDIAPIPE_REQUIREMENT",
    "MEDIAPIPE_POSE_NPM",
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

# The npm package of MediaPipe's Pose solution for the web; it ships the lite, full and heavy
# landmark models of the same family (one tarball, 41 MB, serves both of the models taken from it).
MEDIAPIPE_POSE_NPM = ("@mediapipe/pose", "0.5.1675469404")

MODEL_MEMBERS: dict[str, ArchiveMember] = {
    "pose_landmark_lite": NpmMember(
        *MEDIAPIPE_POSE_NPM, "package/pose_landmark_lite.tflite",
        "f17bfbecadb61c3be1baa8b8d851cc6619c870a87167b32848ad20db306b9d61", 2_819_824),
    "pose_landmark_heavy": NpmMember(
        *MEDIAPIPE_POSE_NPM, "package/pose_landmark_heavy.tflite",
        "59e42d71bcd44cbdbabc419f0ff76686595fd265419566bd4009ef703ea8e1fe", 27_709_200),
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


def _models_dir(cache_dir, member: ArchiveMember) -> Path:
    return cache_root(cache_dir) / "models" / member.cache_folder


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


def _convert(name: str, files: ModelFiles, member: ArchiveMember) -> None:
    # The bytes converted are the bytes verified: a file changed since its check is refused, not parsed.
    data = files.tflite.read_bytes()
    if hashlib.sha256(data).hexdigest() != member.sha256:
        raise IntegrityError(f"{files.tflite} changed after its sha256 check; run again to fetch it afresh")
    try:
        spec, state = graph_to_spec(
            parse_tflite(data), model=name, source=f"{member.requirement}:{member.member}",
            source_sha256=member.sha256, converter_version=CONVERTER_VERSION)
    except (ValueError, NotImplementedError, struct.error) as exc:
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
    / ``~/.cache/harvest``, under ``models/<source>/`` (``mediapipe-0.10.21/``,
    ``mediapipe-pose-0.5.1675469404/``).  Only the archives of ``names`` are fetched,
    but every model in one of them: one download serves all the models it holds.
    """
    unknown = [n for n in names if n not in MODEL_MEMBERS]
    if unknown:
        raise ModelError(f"unknown model(s) {unknown}; known: {sorted(MODEL_MEMBERS)}")
    archives = dict.fromkeys(MODEL_MEMBERS[n].archive for n in names)  # in the order asked
    tflites: dict[str, Path] = {}
    for archive in archives:
        members = {k: m for k, m in MODEL_MEMBERS.items() if m.archive == archive}
        tflites |= ensure_members(members, _models_dir(cache_dir, next(iter(members.values()))))
    out: dict[str, ModelFiles] = {}
    for n in names:
        member, d = MODEL_MEMBERS[n], tflites[n].parent
        files = ModelFiles(tflites[n], d / f"{n}.pt", d / f"{n}.json")
        if not _converted_ok(files, member.sha256):
            with cache_lock(d, "convert"):
                if not _converted_ok(files, member.sha256):
                    _convert(n, files, member)
            if not _converted_ok(files, member.sha256):
                raise IntegrityError(f"converted files for {n} in {d} failed verification")
        out[n] = files
    return out


def pull_demo_video(cam: str = "cam01", cache_dir: str | os.PathLike | None = None) -> Path:
    """Path to a Pose2Sim ``Demo_SinglePerson`` video (1080x1920 portrait, 100 frames)."""
    if cam not in DEMO_VIDEOS:
        raise ModelError(f"unknown demo video {cam!r}; known: {sorted(DEMO_VIDEOS)}")
    d = cache_root(cache_dir) / "data" / DEMO_REQUIREMENT.replace("==", "-")
    return ensure_members(DEMO_VIDEOS, d)[cam]  # all cams: one wheel download
