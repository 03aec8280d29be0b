"""COCO-keypoints export of a finished round: one JSON per camera, the harvested 3D means
projected into that view.

    export_coco(store_uri, session, "out/coco")            # out/coco/<camera>.json
    export_coco(store_uri, session, "out/coco", images="full")   # + out/coco/images/<camera>/<frame:06d>.jpg

Each JSON is a standard COCO keypoints file (`info`, `licenses`, `images`, `annotations`,
`categories`) that `pycocotools.coco.COCO` loads:

* one image per frame: `id` = session frame + 1 (COCO ids start at 1), `file_name`
  `<camera>/<frame:06d>.jpg` relative to `images/`, `width`/`height` from the calibration (or the
  crop), plus `frame` (the session frame index);
* one annotation per frame where the subject is in view (`id` = image id, `category_id` 1,
  `iscrowd` 0): `keypoints` [x, y, v] * J in image pixels (OpenCV/COCO convention: pixel centres at
  integers), v = 2 for joints harvested as annotations (`selected`) that project inside the image,
  v = 0 with x = y = 0 for every other joint; `num_keypoints` the count of v = 2; `bbox` [x, y, w, h]
  around all projected joints in front of the camera with `margin` of the box's size added on
  every side, clipped to the image; `area` = w * h;
* `categories`: one, `person`, with the skeleton's joint names as `keypoints` and its tree edges
  as 1-based `skeleton` pairs.

`images`: None (JSON only), "full" (whole frames as JPEG) or "crops" (each annotation's bbox
cut out of the frame; keypoints and bbox are then in crop pixels and the image entry has
`crop_offset` [x0, y0], the crop's top-left pixel in the frame; frames where the subject is not in
the view have no image entry then). Images need a session recorded
as videos or image folders. The folder is written beside its target and swapped in whole.
"""

from __future__ import annotations

import datetime
import json
import os
from pathlib import Path

import cv2
import numpy as np

from harvest_tasks import __version__
from harvest_tasks.names import safe_file_name
from harvest_tasks.products.exports._common import (
    ExportError,
    atomic_dir,
    check_session,
    has_video,
    local_target,
    project_means,
)
from harvest_tasks.products.report.figures import RoundData
from harvest_tasks.session.loading import Session
from harvest_tasks.store.rounds import read_finished_round

MARKER = "harvest_export.json"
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


def coco_dataset(data: RoundData, rig, camera: str, margin: float = 0.1, crops: bool = False) -> dict:
    """The COCO-keypoints dict of one camera (see the module doc). `crops`: keypoints and bbox in
    the coordinates of each annotation's bbox crop (integer-aligned), as `export_coco` writes them."""
    c = rig.index(camera)
    cam = rig[camera]
    width, height = cam.size
    pixels, valid = project_means(data, rig)
    pixels, valid = pixels[c], valid[c]  # (F, J, 2), (F, J)
    inside = valid & (pixels[..., 0] >= -0.5) & (pixels[..., 0] <= width - 0.5) \
        & (pixels[..., 1] >= -0.5) & (pixels[..., 1] <= height - 0.5)
    labelled = inside & data.selected
    images, annotations = [], []
    for f in range(data.num_frames):
        frame = data.frame_start + f
        image = {"id": frame + 1, "file_name": f"{safe_file_name('camera', camera)}/{frame:06d}.jpg",
                 "width": int(width), "height": int(height),
                 "frame": frame}
        bbox = _bbox(pixels[f], valid[f], (width, height), margin)
        offset = np.zeros(2)
        if bbox is not None and crops:
            x0, y0 = int(np.floor(bbox[0])), int(np.floor(bbox[1]))
            x1, y1 = int(np.ceil(bbox[0] + bbox[2])), int(np.ceil(bbox[1] + bbox[3]))
            x1, y1 = min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)
            offset = np.array([x0, y0], dtype=np.float64)
            image.update({"width": x1 - x0, "height": y1 - y0, "crop_offset": [x0, y0]})
            bbox = [round(bbox[0] - x0, 2), round(bbox[1] - y0, 2), bbox[2], bbox[3]]
        if bbox is None:
            if not crops:  # a crop of a view the subject is not in would be empty
                images.append(image)
            continue
        images.append(image)
        keypoints = []
        for j in range(data.num_joints):
            if labelled[f, j]:
                x, y = pixels[f, j] - offset
                keypoints += [round(float(x), 2), round(float(y), 2), 2]
            else:
                keypoints += [0, 0, 0]
        annotations.append({
            "id": frame + 1, "image_id": frame + 1, "category_id": 1, "iscrowd": 0,
            "keypoints": keypoints, "num_keypoints": int(labelled[f].sum()),
            "bbox": bbox, "area": round(bbox[2] * bbox[3], 2),
        })
    names = list(data.joint_names)
    return {
        "info": {"description": f"Harvest annotations of session {data.session_id}, round {data.round_index}, "
                                f"camera {camera}", "version": __version__,
                 "date_created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "person", "supercategory": "person", "keypoints": names,
                        "skeleton": [[names.index(p) + 1, names.index(ch) + 1] for p, ch in data.skeleton.edges]}],
    }


def _check_target(out: Path) -> None:
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MARKER).exists())):
        raise ExportError(f"{out} exists and is not a Harvest COCO export: choose a new folder")


def _write_images(session: Session, data: RoundData, datasets: dict[str, dict], root: Path, crops: bool,
                  quality: int, block: int = 32) -> None:
    from harvest_tasks.heatmaps.video import open_frames

    for camera, dataset in datasets.items():
        folder = root / "images" / safe_file_name("camera", camera)
        folder.mkdir(parents=True, exist_ok=True)
        by_frame = {image["frame"]: image for image in dataset["images"]}
        frames = sorted(by_frame)
        with open_frames(session.root / session.manifest.videos[camera]) as source:
            for start in range(0, len(frames), block):
                chunk = frames[start:start + block]
                for frame, bgr in zip(chunk, source.read(chunk, channels="bgr")):
                    image = by_frame[frame]
                    if crops:
                        x0, y0 = image["crop_offset"]
                        bgr = bgr[y0:y0 + image["height"], x0:x0 + image["width"]]
                    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
                    if not ok:
                        raise ExportError(f"camera {camera} frame {frame}: JPEG encoding failed")
                    (root / "images" / image["file_name"]).write_bytes(encoded.tobytes())


def export_coco(store_uri: str | os.PathLike, session: Session, out: str | os.PathLike, round_index: int = 0,
                images: str | None = None, margin: float = 0.1, jpeg_quality: int = 92) -> dict[str, Path]:
    """Write `out/<camera>.json` per camera (and images, see the module doc); returns
    {camera: json path}. Refuses an unfinished round, a heatmap-only session when images are asked
    for, and an existing non-export folder, before anything is written."""
    if images not in IMAGE_MODES:
        raise ExportError(f"COCO images must be one of {IMAGE_MODES}, got {images!r}")
    out = local_target(out, "COCO")
    data = read_finished_round(str(store_uri), session.session_id, round_index)
    check_session(session, data)
    if images is not None and not has_video(session):
        raise ExportError(f"session {session.session_id} has no video: COCO {images} images need the recordings "
                          "(export the JSON alone without images)")
    _check_target(out)
    datasets = {camera: coco_dataset(data, session.rig, camera, margin, crops=images == "crops")
                for camera in data.camera_names}
    files = {camera: safe_file_name("camera", camera, ".json") for camera in datasets}  # before anything is written
    with atomic_dir(out) as root:
        for camera, dataset in datasets.items():
            (root / files[camera]).write_text(json.dumps(dataset))
        if images is not None:
            _write_images(session, data, datasets, root, images == "crops", jpeg_quality)
        (root / MARKER).write_text(json.dumps({"format": "coco", "session_id": session.session_id,
                                               "round": round_index, "images": images}))
    return {camera: out / files[camera] for camera in datasets}
