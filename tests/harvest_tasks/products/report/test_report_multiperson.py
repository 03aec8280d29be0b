"""The report of a round of several people: every person in its own colour with its id, in the
figures, the pictures and the 3D viewer, on a 3-person synthetic keypoint session."""

from __future__ import annotations

import html
import json
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.products.report import (
    BLANK_OVERLAYS_NOTE,
    RoundFigures,
    build_report,
    default_frame,
    load_groundtruth,
    load_groundtruth_persons,
    match_groundtruth,
    person_color,
    report_is_current,
    reprojection_overlay,
    viewer_data,
)
from harvest_tasks.products.report.html import DATA_ELEMENT_ID, identity_health_line
from harvest_tasks.products.report.pictures import CANVAS_GREY, _scale
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.products.rounds import read_finished_persons, round_lineage
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import FusionConfig, PipelineConfig

NUM_FRAMES, NUM_PEOPLE = 16, 3


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report-multiperson")
    written = make_multiperson_session(tmp / "people", num_frames=NUM_FRAMES, num_people=NUM_PEOPLE, form="keypoints")
    session = load_session(written.path)
    store = str(tmp / "store")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # much faster than 2 on a shared, loaded 2-core machine
    try:
        results = run_all_stages(HarvestContext(session, store, PipelineConfig(fusion=FusionConfig(grid_size=32))))
        report = build_report(store, session, stage_results=results)
    finally:
        torch.set_num_threads(threads)
    persons = read_finished_persons(store, session.session_id)
    return session, store, persons, report


def _payload(text: str) -> dict:
    match = re.search(rf'<script type="application/json" id="{DATA_ELEMENT_ID}">(.*?)</script>', text, re.S)
    assert match is not None
    return json.loads(match.group(1))


@pytest.mark.slow
def test_the_round_has_several_people_some_absent(harvested):
    _, _, persons, _ = harvested
    assert len(persons) == NUM_PEOPLE
    assert not all(p.present.all() for p in persons)  # the last one enters late: absent frames are exercised


@pytest.mark.slow
def test_figures_per_person_match_the_persons_table(harvested):
    _, _, persons, report = harvested
    figures = report.figures
    table = np.asarray(persons[0].group["persons"][:])
    assert [(p.person_id, p.first_frame, p.last_frame, p.frames_present) for p in figures.persons] == [
        tuple(int(v) for v in row) for row in table]
    pooled_selected = 0
    for person, figured in zip(persons, figures.persons):
        assert len(figured.joints) == person.num_joints
        present = person.present
        assert figured.selected_fraction == pytest.approx(person.selected[present].mean())
        assert figured.joints[0].selected_fraction == pytest.approx(person.selected[present, 0].mean())
        for (_, child), (limb, length) in zip(person.edges, figured.limb_lengths.items()):
            if np.isfinite(person.limb_lengths[child]):
                assert length == pytest.approx(person.limb_lengths[child])
        # Keypoints of 1.5 px noise: the harvested people reproject close to them, and are close to
        # the ground truth they are matched with.
        assert 0 < figured.reprojection_px < 10
        assert figured.mpjpe_all is not None and figured.mpjpe_all < 0.1
        pooled_selected += person.selected[present].sum()
    frames_present = sum(p.frames_present for p in figures.persons)
    assert figures.selected_fraction == pytest.approx(pooled_selected / (frames_present * persons[0].num_joints))
    assert RoundFigures.model_validate_json(Path(report.figures_json).read_text()) == figures


@pytest.mark.slow
def test_html_names_every_person_and_says_what_overlays_are_drawn_on(harvested):
    _, _, persons, report = harvested
    text = Path(report.html).read_text()
    for person in persons:
        assert f'<h2 id="person-{person.person_id}">Person {person.person_id}</h2>' in text
        assert f"uncertainty-person-{person.person_id}.png" in report.pictures
    assert "uncertainty.png" not in report.pictures
    assert html.escape(BLANK_OVERLAYS_NOTE) in text
    assert "http://" not in text and "https://" not in text


@pytest.mark.slow
def test_the_summary_shows_the_identity_health_of_the_stored_lineage(harvested):
    _, _, persons, report = harvested
    lineage = round_lineage(persons[0].group)
    health = report.figures.identity
    assert health is not None and health.tracks == NUM_PEOPLE
    assert (health.links, health.doubles_merged, health.speed_vetoes) == (
        len(lineage.links), lineage.doubles_merged, lineage.speed_vetoes)
    assert f"<td>identities</td><td>{html.escape(identity_health_line(health))}</td>" in Path(report.html).read_text()


def test_viewer_has_one_skeleton_per_present_person_per_frame(harvested):
    session, _, persons, report = harvested
    payload = _payload(Path(report.html).read_text())
    assert payload == viewer_data(persons, session.rig, session.manifest.fps,
                                  start_frame=frame_start(report, persons))
    assert [p["id"] for p in payload["persons"]] == [p.person_id for p in persons]
    colours = [p["colour"] for p in payload["persons"]]
    assert len(set(colours)) == NUM_PEOPLE
    assert colours[0] == "#{:02x}{:02x}{:02x}".format(*person_color(persons[0].person_id))
    assert len(payload["skeletons"]) == NUM_FRAMES
    for f, skeletons in enumerate(payload["skeletons"]):
        assert [s["person"] for s in skeletons] == [k for k, p in enumerate(persons) if p.present[f]]
        for s in skeletons:
            person = persons[s["person"]]
            assert s["selected"] == person.selected[f].astype(int).tolist()
            poses = np.array([np.nan * np.ones(3) if p is None else p for p in s["joints"]])
            np.testing.assert_allclose(poses, person.mean[f], atol=1e-4)


def frame_start(report, persons) -> int:
    """The viewer's start frame is the pictures' frame, whose tag names the overlays."""
    tag = next(name for name in report.pictures if name.startswith("skeleton3d-"))
    return int(tag.removeprefix("skeleton3d-f").removesuffix(".png")) - persons[0].frame_start


def test_overlay_draws_each_person_in_its_colour(harvested):
    session, _, persons, _ = harvested
    frame = default_frame(persons)
    assert all(p.present[frame] for p in persons)
    cam = session.rig[0]
    rgb = reprojection_overlay(persons, session.rig, frame, cam.name, peaks=False, label=False)
    width, height = cam.size
    assert rgb.shape == (height, width, 3)
    radius = _scale(cam.size) + 1
    projected = np.concatenate([cam.project(p.mean[frame]) for p in persons])
    owners = np.repeat(np.arange(len(persons)), persons[0].num_joints)
    checked = set()
    for index, (x, y) in enumerate(projected):
        person = persons[owners[index]]
        joint = index % person.num_joints
        others = np.delete(projected, index, axis=0)
        inside = 3 * radius <= x < width - 3 * radius and 3 * radius <= y < height - 3 * radius
        if not (inside and person.selected[frame, joint] and np.all(np.linalg.norm(others - (x, y), axis=-1) > 3 * radius)):
            continue
        assert tuple(rgb[int(round(y)), int(round(x))]) == person_color(person.person_id)
        checked.add(person.person_id)
    assert len(checked) >= 2


def test_default_frame_prefers_frames_with_everyone(harvested):
    _, _, persons, _ = harvested
    first = persons[0]
    late = np.zeros(NUM_FRAMES, bool)
    late[2:5] = True
    assert default_frame([first]) == NUM_FRAMES // 2
    assert default_frame([first, replace(first, present=late)]) == 4


def test_report_is_current_follows_the_stage_keys(harvested):
    session, store, _, report = harvested
    keys = report.figures.stage_keys
    assert set(keys) >= {"persons", "ps", "selection"}
    assert report_is_current(store, session.session_id, keys)
    assert not report_is_current(store, session.session_id, {**keys, "ps": "another"})


def test_groundtruth_of_several_people_is_matched_not_taken_in_order(harvested):
    session, _, persons, _ = harvested
    gt_path = session.root / session.manifest.groundtruth
    people = load_groundtruth_persons(gt_path, persons[0].joint_names)
    assert people.shape == (NUM_FRAMES, NUM_PEOPLE, persons[0].num_joints, 3)
    with pytest.raises(HarvestError, match="ground truth of 3 people"):
        load_groundtruth(gt_path, persons[0].joint_names)
    # Persons given their own truths, shuffled: the matching finds each one's back.
    truths = np.stack([np.where(p.present[:, None, None], p.mean, np.nan) for p in persons], axis=1)
    order = [2, 0, 1]
    matched = match_groundtruth(persons, truths[:, order])
    for person, truth in zip(persons, matched):
        np.testing.assert_array_equal(truth, np.where(person.present[:, None, None], person.mean, np.nan))
    # Fewer truths than people: the one left over has none.
    assert sum(t is None for t in match_groundtruth(persons, truths[:, :2])) == 1


def test_overlay_of_keypoints_is_drawn_on_a_blank_canvas(harvested):
    _, _, _, report = harvested
    overlays = [name for name in report.pictures if name.startswith("overlay-")]
    assert len(overlays) == 5
    image = cv2.imread(report.pictures[overlays[0]])
    assert np.median(image) == CANVAS_GREY  # where nothing is drawn
