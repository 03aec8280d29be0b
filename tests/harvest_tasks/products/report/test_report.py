"""Reports of a round: figures, pictures and the self-contained HTML, on a small synthetic store."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from html.parser import HTMLParser
from pathlib import Path

import cv2
import fsspec
import numpy as np
import pytest
import torch

from harvest_tasks import stages
from harvest_tasks.products.report import (
    build_report,
    joint_colors,
    load_groundtruth,
    render_pictures,
    reprojection_overlay,
    round_figures,
    viewer_data,
    write_bytes,
    write_pictures,
)
from harvest_tasks.products.report.html import DATA_ELEMENT_ID
from harvest_tasks.products.report.pictures import PEAK_RGB, TIMELINE_NAME, _scale, identity_timeline_png
from harvest_tasks.session.loading import load_session
from harvest_tasks.products.rounds import read_finished_round
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

NUM_FRAMES = 8


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    synthetic = make_synthetic_session(tmp / "walk", num_frames=NUM_FRAMES, seed=0)
    session = load_session(synthetic.path)
    ctx = stages.HarvestContext(session, str(tmp / "store"), PipelineConfig(chunk_frames=NUM_FRAMES))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # much faster than 2 on a shared, loaded 2-core machine
    try:
        results = [getattr(stages, f"{name}_stage")(ctx) for name in stages.STAGES]
    finally:
        torch.set_num_threads(threads)
    return session, str(tmp / "store"), results


@pytest.fixture(scope="module")
def data(harvested):
    session, store, _ = harvested
    return read_finished_round(store, session.session_id)


def _png(blob: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a decodable PNG"
    assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    return image


@pytest.mark.slow
def test_figures_on_the_synthetic_store(harvested, data):
    session, _, results = harvested
    figures = round_figures(data, session.rig, session.root / "groundtruth.npz", results)
    expected_rate = math.ceil(0.7 * NUM_FRAMES) / NUM_FRAMES
    assert [j.selected_fraction for j in figures.joints] == [expected_rate] * data.num_joints
    assert figures.selected_fraction == expected_rate
    # Reprojection against the heatmap peaks: within two heatmap pixels (in image pixels).
    image_px_per_heatmap_px = 1 / np.median(np.sqrt(np.abs(np.linalg.det(data.rois[..., :2]))))
    assert 0 < figures.reprojection_px < 2 * image_px_per_heatmap_px
    assert all(0 < v < 3 * image_px_per_heatmap_px for v in figures.reprojection_px_per_camera.values())
    # Rigid synthetic limbs: the body's limb lengths hardly move over time.
    body = {k: v for k, v in figures.limb_stability_pct.items() if "eye" not in k and "ear" not in k}
    assert max(body.values()) < 5
    assert figures.limb_stability_pct_median < 5
    assert abs(figures.limb_lengths["left_hip-left_knee"] - 0.45) < 0.03
    assert figures.mpjpe_selected < figures.mpjpe_all < 0.06
    assert set(figures.stage_seconds) == set(stages.STAGES)
    assert figures.total_seconds == pytest.approx(sum(r.seconds for r in results))
    dumped = figures.model_dump()
    assert dumped.pop("stage_keys") == {stage: r.key for stage, r in zip(stages.STAGES, results)}
    assert dumped.pop("identity") is None  # one subject: no identities to judge
    numbers = [v for v in dumped.values() if not isinstance(v, (str, dict, list))]
    numbers += [v for d in dumped.values() if isinstance(d, dict) for v in d.values()]
    numbers += [v for j in dumped["joints"] for v in j.values() if not isinstance(v, str)]
    assert all(type(v) in (float, int) for v in numbers)


@pytest.mark.slow
def test_figures_without_groundtruth_or_timings(harvested, data):
    session, _, _ = harvested
    figures = round_figures(data, session.rig)
    assert figures.mpjpe_all is None
    assert figures.joints[0].mpjpe_selected is None
    assert figures.stage_seconds == {}
    assert figures.total_seconds is None
    gt = load_groundtruth(session.root / "groundtruth.npz", data.joint_names)
    assert gt.shape == (NUM_FRAMES, data.num_joints, 3)


def _isolated(points: np.ndarray, index: int, distance: float) -> bool:
    others = np.delete(points, index, axis=0)
    return bool(np.all(np.linalg.norm(others - points[index], axis=-1) > distance))


@pytest.mark.slow
def test_overlay_draws_where_the_projection_says(harvested, data):
    session, _, _ = harvested
    frame, cam = 3, session.rig[1]
    image = _png(cv2.imencode(".png", reprojection_overlay(data, session.rig, frame, cam.name)[..., ::-1])[1].tobytes())
    width, height = cam.size
    assert image.shape == (height, width, 3)
    rgb = image[..., ::-1]
    colours = joint_colors(data.joint_names)
    projected = cam.project(data.mean[frame])
    radius = _scale(cam.size) + 1
    checked_filled = checked_hollow = 0
    for j, (x, y) in enumerate(projected):
        if not _isolated(projected, j, 2 * radius + 3):
            continue
        xi, yi = int(round(x)), int(round(y))
        if data.selected[frame, j]:
            assert tuple(rgb[yi, xi]) == tuple(colours[j]), data.joint_names[j]
            checked_filled += 1
        else:  # hollow: the ring at the radius is coloured
            ring = [rgb[yi, xi + radius], rgb[yi, xi - radius], rgb[yi + radius, xi], rgb[yi - radius, xi]]
            assert sum(tuple(p) == tuple(colours[j]) for p in ring) >= 3, data.joint_names[j]
            checked_hollow += 1
    assert checked_filled >= 3
    peaks_checked = 0
    for x, y, _ in data.peaks[frame, 1]:
        if np.all(np.linalg.norm(projected - (x, y), axis=-1) > 3 * radius):
            assert tuple(rgb[int(round(y)), int(round(x))]) == PEAK_RGB
            peaks_checked += 1
    assert peaks_checked >= 1


@pytest.mark.slow
def test_pictures_are_pngs_of_the_right_size(harvested, data, tmp_path):
    session, _, _ = harvested
    pictures = render_pictures(data, session.rig, frame=2)
    assert len([n for n in pictures if n.startswith("overlay-")]) == len(session.rig)
    written = write_pictures(pictures, tmp_path / "pics")
    for name, path in written.items():
        image = _png(Path(path).read_bytes())
        if name.startswith("overlay-"):
            cam = session.rig[name.split("-")[1]]
            assert image.shape[:2] == (cam.size[1], cam.size[0])
    assert _png(pictures["skeleton3d-f000002.png"]).shape[:2] == (600, 600)
    assert _png(pictures["uncertainty.png"]).shape[1] == 900
    assert not list((tmp_path / "pics").glob(".*"))  # no temp files left by the atomic writes
    uri = write_bytes(pictures["uncertainty.png"], "memory://harvest-report-test/uncertainty.png")
    with fsspec.open(uri, "rb") as f:
        assert f.read() == pictures["uncertainty.png"]


@pytest.mark.slow
def test_pictures_have_the_identity_timeline_of_the_round(harvested, data):
    """One subject: one row, present throughout; several people: a row per person, of its
    presence (tests/harvest_tasks/products/report/test_identity_timeline.py reads the picture's pixels)."""
    session, _, _ = harvested
    assert data.present.all()
    alone = render_pictures(data, session.rig, frame=2)
    assert alone[TIMELINE_NAME] == identity_timeline_png(np.ones((NUM_FRAMES, 1), bool), [data.person_id],
                                                         data.frame_start)
    late = np.arange(NUM_FRAMES) >= 3
    together = render_pictures([data, replace(data, person_id=4, present=late)], session.rig, frame=5)
    assert together[TIMELINE_NAME] == identity_timeline_png(np.stack([data.present, late], axis=1),
                                                            [data.person_id, 4], data.frame_start)
    assert together[TIMELINE_NAME] != alone[TIMELINE_NAME]


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.images, self.data, self._in_data, self.canvases = [], [], "", False, 0

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for attr in ("src", "href"):
            if attr in attrs:
                self.refs.append((tag, attrs[attr]))
        if tag == "img":
            self.images.append(attrs["src"])
        if tag == "canvas":
            self.canvases += 1
        self._in_data = tag == "script" and attrs.get("id") == DATA_ELEMENT_ID

    def handle_endtag(self, tag):
        self._in_data = False

    def handle_data(self, text):
        if self._in_data:
            self.data += text


@pytest.mark.slow
def test_html_report_is_self_contained(harvested, tmp_path):
    session, store, results = harvested
    report = build_report(store, session, stage_results=results, out=tmp_path / "report")
    text = Path(report.html).read_text()
    parser = _Collector()
    parser.feed(text)
    parser.close()
    assert parser.canvases == 1
    payload = json.loads(parser.data)
    assert len(payload["joints"]) == NUM_FRAMES
    assert payload["frames"] == list(range(NUM_FRAMES))
    assert all(len(pose) == 17 for pose in payload["joints"])
    assert all(len(p) == 3 for pose in payload["joints"] for p in pose)
    assert len(payload["joint_names"]) == 17
    assert len(payload["edges"]) == 16
    assert np.array(payload["selected"]).shape == (NUM_FRAMES, 17)
    assert len(payload["cameras"]) == len(session.rig)
    assert "http://" not in text
    assert "https://" not in text
    assert all(not ref.startswith(("http:", "https:", "//")) for _, ref in parser.refs)
    assert len(parser.images) == len(report.pictures)
    assert all(s.startswith("data:image/png;base64,") for s in parser.images)
    assert set(Path(p).name for p in report.pictures.values()) <= {p.name for p in (tmp_path / "report").iterdir()}
    assert json.loads(Path(report.figures_json).read_text())["num_frames"] == NUM_FRAMES
    assert not list((tmp_path / "report").glob(".*"))


def test_viewer_data_subsamples_long_rounds(harvested, data):
    session, _, _ = harvested
    payload = viewer_data(data, session.rig, fps=30, max_frames=3)
    assert payload["frames"] == [0, 3, 6]
    assert payload["fps"] == 10
    assert len(payload["joints"]) == len(payload["selected"]) == 3
