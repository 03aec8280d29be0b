"""The report's identity timeline: a row per person over the frames, in the person's colour where
it is present and the grey track where it is absent, read back from the PNG's pixels, with the
stored lineage's links across a gap; and the identity health the report's summary shows beside it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from harvest_tasks.products.report.pictures import (
    ABSENT_GREY,
    TimelineLink,
    identity_timeline_png,
    person_color,
    presence_spans,
)

NUM_FRAMES = 40
TRACK_RGB = (round(255 * ABSENT_GREY),) * 3


def _rgb(png: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a decodable PNG"
    return image[..., ::-1]


def _where(rgb: np.ndarray, colour) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) of the pixels of exactly this colour."""
    return np.nonzero(np.all(rgb == np.array(colour, np.uint8), axis=-1))


class _Layout:
    """Pixel columns of the frames and the pixel row of each person, found from the picture: the
    first person is present throughout, so its bar spans the whole frame axis."""

    def __init__(self, rgb: np.ndarray, first_colour):
        rows, columns = _where(rgb, first_colour)
        assert columns.size, "the first person's bar is missing"
        self.left, self.right = columns.min(), columns.max() + 1

    def column(self, frame: int) -> int:
        return int(self.left + (frame + 0.5) / NUM_FRAMES * (self.right - self.left))


def _row_of(rgb: np.ndarray, colour) -> int:
    rows, _ = _where(rgb, colour)
    assert rows.size, f"no bar of colour {colour}"
    return int(np.median(rows))


@pytest.fixture
def presence():
    present = np.ones((NUM_FRAMES, 3), bool)
    present[10:20, 1] = False  # leaves and comes back
    present[:25, 2] = False  # enters late
    return present


def test_presence_spans_are_the_runs_of_present_frames():
    assert presence_spans(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]
    assert presence_spans(np.ones(4, bool)) == [(0, 4)]
    assert presence_spans(np.zeros(4, bool)) == []


def test_a_single_subject_is_one_bar_without_gaps():
    rgb = _rgb(identity_timeline_png(np.ones((NUM_FRAMES, 1), bool)))
    colour = np.array(person_color(0), np.uint8)
    rows, columns = _where(rgb, colour)
    bar = rgb[rows.min():rows.max() + 1, columns.min():columns.max() + 1]
    assert bar.shape[0] > 10 and bar.shape[1] > 0.8 * rgb.shape[1]  # across the picture
    assert np.all(bar == colour)  # no frame without the subject


def test_absent_spans_are_gaps_and_present_spans_are_not(presence):
    ids = [0, 1, 3]
    rgb = _rgb(identity_timeline_png(presence, ids, frame_start=300))
    layout = _Layout(rgb, person_color(0))
    for column, person_id in enumerate(ids):
        colour, row = np.array(person_color(person_id), np.uint8), _row_of(rgb, person_color(person_id))
        for frame in range(NUM_FRAMES):
            pixel = rgb[row, layout.column(frame)]
            if presence[frame, column]:
                assert np.array_equal(pixel, colour), (person_id, frame)
            else:
                assert np.array_equal(pixel, TRACK_RGB), (person_id, frame)
    rows = [_row_of(rgb, person_color(i)) for i in ids]
    assert rows == sorted(rows)  # the persons' order, top to bottom


@pytest.mark.slow
def test_each_row_is_labelled_with_its_person_id(presence):
    # Ids 13 and 23 share a colour and the width of their labels: the pictures differ only by the
    # label, left of the bars, in that person's row.
    first = _rgb(identity_timeline_png(presence, [0, 1, 13]))
    second = _rgb(identity_timeline_png(presence, [0, 1, 23]))
    layout = _Layout(first, person_color(0))
    rows, columns = np.nonzero(np.any(first != second, axis=-1))
    assert rows.size > 0
    assert columns.max() < layout.left
    row_of_13, row_of_1 = _row_of(first, person_color(13)), _row_of(first, person_color(1))
    assert np.all(np.abs(rows - row_of_13) < np.abs(rows - row_of_1))


def test_links_are_drawn_across_the_gap(presence):
    without = _rgb(identity_timeline_png(presence, [0, 1, 3]))
    linked = _rgb(identity_timeline_png(presence, [0, 1, 3], links=[TimelineLink(1, 9, 2, 25)]))
    layout = _Layout(without, person_color(0))
    between = slice(layout.column(10), layout.column(24))
    dark = lambda rgb: int(np.sum(rgb[:, between].max(axis=-1) < 80))  # noqa: E731 - local to the test
    assert dark(linked) > dark(without)


def test_presence_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="frames, persons"):
        identity_timeline_png(np.ones(NUM_FRAMES, bool))
    with pytest.raises(ValueError, match="2 person ids"):
        identity_timeline_png(np.ones((NUM_FRAMES, 3), bool), [0, 1])


def gap_scene_identities(short_visit: bool = False, double: range = range(0)):
    """Three people over NUM_FRAMES frames (multiperson_walks: the third there in frames 10-29
    only), the first out of every view in frames 12-26: its two tracklets are linked across the gap.
    short_visit: a fourth person, far from the others, seen in frames 32-38 only; double: frames the
    second is seen twice in."""
    from harvest_tasks.identity import identify_people
    from harvest_tasks.synthetic.identity_scenes import scene_detections, straight_walk, with_double
    from harvest_tasks.synthetic.multiperson import multiperson_walks
    from storage_schemas.skeleton import load_skeleton

    skeleton = load_skeleton("coco17")
    truth = multiperson_walks(NUM_FRAMES, 3, 30.0, skeleton, seed=0)
    truth[12:27, 0] = np.nan
    if short_visit:
        visitor = np.full_like(truth[:, 0], np.nan)
        visitor[32:39] = straight_walk(7, (4.0, 4.0, 0.0), (0.8, 0.0, 0.0), 30.0, skeleton=skeleton)
        truth = np.concatenate([truth, visitor[:, None]], axis=1)
    frames, who = scene_detections(truth, seed=0)
    frames, who = with_double(frames, who, person=1, during=double)
    identities = identify_people(frames, skeleton.edge_indices, 30.0)
    present = np.zeros((NUM_FRAMES, len(identities.persons)), bool)
    for f, ids in enumerate(identities.ids):
        present[f, ids[ids >= 0]] = True
    return identities, present


@pytest.mark.slow
def test_the_links_of_a_stored_lineage_are_drawn_across_the_gap():
    from harvest_tasks.products.report.pictures import lineage_links
    from harvest_tasks.store.lineage import lineage_attribute, parse_lineage

    identities, present = gap_scene_identities()
    frame_start = 500
    stored = parse_lineage(json.loads(json.dumps(lineage_attribute(identities.lineage, frame_start))),
                           present.shape[1], "the lineage")
    ids = list(range(present.shape[1]))
    (gap_row,) = [row for row in ids if present[11, row] and not present[12:27, row].any() and present[27, row]]
    links = lineage_links(stored, ids, frame_start)
    assert links == [TimelineLink(gap_row, 11, gap_row, 27)]  # store frames: last before, first after
    without = _rgb(identity_timeline_png(present, ids, frame_start))
    linked = _rgb(identity_timeline_png(present, ids, frame_start, links))
    whole = next(row for row in ids if present[:, row].all())
    layout = _Layout(without, person_color(whole))
    row = _row_of(without, person_color(gap_row))
    gap = slice(layout.column(13), layout.column(25))
    dark = lambda rgb: int(np.sum(rgb[row - 3:row + 4, gap].max(axis=-1) < 80))  # noqa: E731 - local to the test
    assert dark(without) == 0 and dark(linked) > 0  # the dashes across the gap, in its own row


@pytest.mark.slow
def test_the_identity_health_of_a_scene_with_a_gap_a_double_and_a_short_visit():
    from harvest_tasks.products.report.figures import identity_health
    from harvest_tasks.products.report.html import identity_health_line
    from harvest_tasks.store.lineage import lineage_attribute, parse_lineage

    identities, present = gap_scene_identities(short_visit=True, double=range(30, 35))
    assert present.sum(axis=0).tolist() == [25, 40, 20, 7]
    stored = parse_lineage(lineage_attribute(identities.lineage, 0), present.shape[1], "the lineage")
    health = identity_health(present, stored)
    assert (health.tracks, health.short_tracks, health.gaps) == (4, 1, 1)  # the visit is short, one gap
    assert (health.links, health.bridged_gaps, health.doubles_merged) == (1, 1, 5)
    assert health.speed_vetoes == identities.lineage.speed_vetoes
    line = identity_health_line(health)
    assert line.startswith("4 tracks, 1 short (< 10 frames), 1 gaps, 1 links made (1 across gaps), 5 doubles merged")
    no_lineage = identity_health(present)
    assert (no_lineage.tracks, no_lineage.gaps, no_lineage.links) == (4, 1, None)
    assert "links" not in identity_health_line(no_lineage)
