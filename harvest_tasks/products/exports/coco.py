"""COCO-keypoints export of a finished round: one JSON per camera, the harvested 3D means
projected into that view.

    export_coco(store_uri, session, "out/coco")            # out/coco/<camera>.json
    export_coco(store_uri, session, "out/coco", images="full")   # + out/coco/images/<camera>/<frame:06d>.jpg

Each JSON is a standard COCO keypoints file (`info`, `licenses`, `images`, `annotations`,
`categories`) that `pycocotools.coco.COCO` loads:

* one image per frame: `id` = session frame + 1 (COCO ids start at 1), `file_name`
  `<camera>/<frame:06d>.jpg` relative to `images/`, `width`/`height` from the calibration (or the
  crop), plus `frame` (the session frame index); listed from the calibration alone, so a session
  without videos (keypoint files, heatmaps) gets its JSON too;
* one annotation per person and frame where the person is in view: present in the frame, with
  at least one joint of its mean projecting inside the image (`id` = frame * P + p + 1 for person
  p of the round's P, so the image id for one subject; `track_id` the person's id in the round's
  persons table, 0 for one subject; `category_id` 1, `iscrowd` 0): `keypoints` [x, y, v] * J in
  image pixels (OpenCV/COCO convention: pixel centres at integers), v = 2 for joints harvested as
  annotations (selection weight > 0) that project inside the image, v = 0 with x = y = 0 for every
  other joint; `keypoint_weights` [w] * J (not a COCO field; COCO tools pass it over) each v = 2
  joint's selection weight in (0, 1], 0 for v = 0, for a loss that weighs the joints by it;
  `num_keypoints` the count of v = 2; `bbox` [x, y, w, h] around all projected joints in
  front of the camera with `margin` of the box's size added on every side, clipped to the image;
  `area` = w * h;
* `categories`: one, `person`, with the skeleton's joint names as `keypoints` and its tree edges
  as 1-based `skeleton` pairs.

`images`: None (JSON only), "full" (whole frames as JPEG) or "crops" (each annotation's bbox
cut out of the frame; keypoints and bbox are then in crop pixels and the image entry has
`crop_offset` [x0, y0], the crop's top-left pixel in the frame; a view nobody is in has no image
entry then; with several people each annotation has its own crop, image `id` = annotation id,
`file_name` `<camera>/<frame:06d>_P<track_id>.jpg`). Images need a session recorded as videos or
image folders. The folder is written beside its target and swapped in whole; an existing target
must be empty or a previous COCO export holding only its own files (its `harvest_export.json`
lists its JSON files), anything else is refused: replacing deletes what the folder held.
"""

from __future__ import annotations

import datetime
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from harvest_tasks import __version__
from storage_schemas.file_names import safe_file_name
from harvest_tasks.products.exports._common import (
    ExportError,
    atomic_dir,
    check_replaceable,
    check_session,
    has_video,
    local_target,
    plain_dir,
    plain_file,
    project_means,
)
from harvest_tasks.session.loading import Session
from harvest_tasks.products.rounds import RoundData, as_persons, read_finished_persons

MARKER = "harvest_export.json"
IMAGE_NAME = re.compile(r"\d{6}(_P\d+)?\.jpg")  # <frame:06d>.jpg, a person's crop <frame:06d>_P<track_id>.jpg
IMAGE_MODES = (None, "full", "crops")


def _bbox(pixels: np.ndarray, valid: np.ndarray, size: tuple[int, int], margin: float) -> list[float] | None:
    if not valid.any():
        return None
    points = pixels[valid]
    lo, hi = points.min(0), points.max(0)
    pad = margin * (hi - lo)
    lo, hi = np.maximum(lo - pad, 0.0), np.minimum(hi + pad, np.array(size, dtype=np.float64))
    if (hi - lo <= 0).any():
        return None
    return [round(float(lo[0]), 2), round(float(lo[1]), 2), round(float(hi[0] - lo[0]), 2), round(float(hi[1] - lo[1]), 2)]


def _view_projection(data: RoundData, rig, camera: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One person's means in view `camera`: (F, J, 2) pixels, (F, J) valid (finite, in front of the
    camera) and (F, J) inside the image."""
    width, height = rig[camera].size
    pixels, valid = project_means(data, rig)
    pixels, valid = pixels[camera], valid[camera]
    inside = valid & (pixels[..., 0] >= -0.5) & (pixels[..., 0] <= width - 0.5) \
        & (pixels[..., 1] >= -0.5) & (pixels[..., 1] <= height - 0.5)
    return pixels, valid, inside


def _crop_of(image: dict, bbox: list[float], size: tuple[int, int]) -> tuple[dict, list[float], np.ndarray]:
    """The image entry, bbox and (2,) offset of the integer-aligned crop around `bbox`."""
    width, height = size
    x0, y0 = int(np.floor(bbox[0])), int(np.floor(bbox[1]))
    x1, y1 = int(np.ceil(bbox[0] + bbox[2])), int(np.ceil(bbox[1] + bbox[3]))
    x1, y1 = min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)
    crop = {**image, "width": x1 - x0, "height": y1 - y0, "crop_offset": [x0, y0]}
    return crop, [round(bbox[0] - x0, 2), round(bbox[1] - y0, 2), bbox[2], bbox[3]], np.array([x0, y0], dtype=np.float64)


def coco_dataset(persons: RoundData | Sequence[RoundData], rig, camera: str, margin: float = 0.1,
                 crops: bool = False) -> dict:
    """The COCO-keypoints dict of one camera (see the module doc) for one person's RoundData or every
    person's (read_finished_persons). `crops`: keypoints and bbox in the coordinates of each
    annotation's bbox crop (integer-aligned), as `export_coco` writes them."""
    persons = as_persons(persons)
    first = persons[0]
    c = rig.index(camera)
    width, height = rig[camera].size
    camera_folder = safe_file_name("camera", camera)
    projections = [_view_projection(data, rig, c) for data in persons]
    images, annotations = [], []
    for f in range(first.num_frames):
        frame = first.frame_start + f
        image = {"id": frame + 1, "file_name": f"{camera_folder}/{frame:06d}.jpg", "width": int(width),
                 "height": int(height), "frame": frame}
        if not crops:  # a crop of a view nobody is in would be empty
            images.append(image)
        for index, (data, (pixels, valid, inside)) in enumerate(zip(persons, projections)):
            bbox = _bbox(pixels[f], valid[f], (width, height), margin)
            if not data.present[f] or not inside[f].any() or bbox is None:
                continue
            # ids unique over (frame, person), and the image's id for one subject
            annotation_id = frame * len(persons) + index + 1
            offset = np.zeros(2)
            image_id = frame + 1
            if crops:
                crop, bbox, offset = _crop_of(image, bbox, (width, height))
                if len(persons) > 1:
                    crop.update({"id": annotation_id,
                                 "file_name": f"{camera_folder}/{frame:06d}_P{data.person_id}.jpg"})
                images.append(crop)
                image_id = crop["id"]
            # rounded first, so that a weight written as 0 is never a v = 2 joint's
            weights = np.round(np.where(inside[f], data.selection_weight[f], 0.0), 6)
            labelled = weights > 0
            keypoints = []
            for j in range(data.num_joints):
                if labelled[j]:
                    x, y = pixels[f, j] - offset
                    keypoints += [round(float(x), 2), round(float(y), 2), 2]
                else:
                    keypoints += [0, 0, 0]
            annotations.append({
                "id": annotation_id, "image_id": image_id, "category_id": 1, "track_id": data.person_id,
                "iscrowd": 0, "keypoints": keypoints, "num_keypoints": int(labelled.sum()),
                "keypoint_weights": [float(w) for w in weights],
                "bbox": bbox, "area": round(bbox[2] * bbox[3], 2),
            })
    names = list(first.joint_names)
    return {
        "info": {"description": f"Harvest annotations of session {first.session_id}, round {first.round_index}, "
                                f"camera {camera}", "version": __version__,
                 "date_created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "person", "supercategory": "person", "keypoints": names,
                        "skeleton": [[names.index(p) + 1, names.index(ch) + 1] for p, ch in first.skeleton.edges]}],
    }


def _previous_export(out: Path) -> bool:
    """Whether `out` holds a COCO export's files and nothing else: its marker, the JSON files the
    marker lists, and under images/ a folder per camera of those JPEG names only."""
    try:
        marker = json.loads((out / MARKER).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(marker, dict) or marker.get("format") != "coco" or not isinstance(marker.get("files"), list):
        return False  # an export from before the marker listed its files: its layout is not known exactly
    jsons = {name for name in marker["files"] if isinstance(name, str) and name.endswith(".json")}
    cameras = {name.removesuffix(".json") for name in jsons}
    for entry in out.iterdir():
        if entry.name == "images" and marker.get("images") is not None and plain_dir(entry):
            for folder in entry.iterdir():
                if not (folder.name in cameras and plain_dir(folder)
                        and all(plain_file(f) and IMAGE_NAME.fullmatch(f.name) for f in folder.iterdir())):
                    return False
        elif not (entry.name in jsons | {MARKER} and plain_file(entry)):
            return False
    return True


def _check_target(out: Path) -> None:
    check_replaceable(out, "COCO", _previous_export)


def _write_images(session: Session, datasets: dict[str, dict], root: Path, crops: bool, quality: int,
                  block: int = 32) -> None:
    from harvest_tasks.heatmaps.video.opening import open_frames

    for camera, dataset in datasets.items():
        folder = root / "images" / safe_file_name("camera", camera)
        folder.mkdir(parents=True, exist_ok=True)
        by_frame: dict[int, list[dict]] = {}
        for image in dataset["images"]:  # a crop per person: several images of one frame
            by_frame.setdefault(image["frame"], []).append(image)
        frames = sorted(by_frame)
        with open_frames(session.root / session.manifest.videos[camera]) as source:
            for start in range(0, len(frames), block):
                chunk = frames[start:start + block]
                for frame, bgr in zip(chunk, source.read(chunk, channels="bgr")):
                    for image in by_frame[frame]:
                        pixels = bgr
                        if crops:
                            x0, y0 = image["crop_offset"]
                            pixels = bgr[y0:y0 + image["height"], x0:x0 + image["width"]]
                        ok, encoded = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, quality])
                        if not ok:
                            raise ExportError(f"camera {camera} frame {frame}: JPEG encoding failed")
                        (root / "images" / image["file_name"]).write_bytes(encoded.tobytes())


def export_coco(store_uri: str | os.PathLike, session: Session, out: str | os.PathLike, round_index: int = 0,
                images: str | None = None, margin: float = 0.1, jpeg_quality: int = 92) -> dict[str, Path]:
    """Write `out/<camera>.json` per camera, every person of the round (and images, see the module
    doc); returns {camera: json path}. Refuses an unfinished round, a session without videos
    (keypoints or heatmaps) when images are asked for, and an existing non-export folder, before
    anything is written."""
    if images not in IMAGE_MODES:
        raise ExportError(f"COCO images must be one of {IMAGE_MODES}, got {images!r}")
    out = local_target(out, "COCO")
    persons = read_finished_persons(str(store_uri), session.session_id, round_index)
    check_session(session, persons[0])
    if images is not None and not has_video(session):
        raise ExportError(f"session {session.session_id} has no video: COCO {images} images need the recordings "
                          "(export the JSON alone without images)")
    _check_target(out)
    datasets = {camera: coco_dataset(persons, session.rig, camera, margin, crops=images == "crops")
                for camera in persons[0].camera_names}
    files = {camera: safe_file_name("camera", camera, ".json") for camera in datasets}  # before anything is written
    with atomic_dir(out, _check_target) as root:
        for camera, dataset in datasets.items():
            (root / files[camera]).write_text(json.dumps(dataset))
        if images is not None:
            _write_images(session, datasets, root, images == "crops", jpeg_quality)
        # The files it lists are what a later export may replace (_previous_export).
        (root / MARKER).write_text(json.dumps({"format": "coco", "session_id": session.session_id,
                                               "round": round_index, "images": images,
                                               "files": sorted(files.values())}))
    return {camera: out / files[camera] for camera in datasets}
