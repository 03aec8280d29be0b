"""Every person of a video frame, view by view: one 2D person per detection, its joints at the
model's heatmap peaks on the detection's crop, mapped back to image pixels."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from harvest_tasks.geometry.crops import Roi
from harvest_tasks.heatmaps.people import frame_people
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel


class _Brightness(nn.Module):
    """Heatmaps of every joint = the crop's brightness pooled to 64 x 64: the peak is the bright spot."""

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return nn.functional.avg_pool2d(crops.mean(1, keepdim=True), 4).repeat(1, 17, 1, 1)


class _Detection:
    def __init__(self, centre, side_px=None):
        self.centre, self.side_px, self.score = centre, side_px, 0.9

    def to_roi(self, width, height):
        if self.side_px is not None:  # a tile's person, in that tile's pixels
            return Roi(float(self.centre[0]), float(self.centre[1]), float(self.side_px), 0.0)
        return Roi(self.centre[0] + 10.0, self.centre[1] - 6.0, 128.0, 0.0)  # the spot off the crop's centre


class _Detector:
    """Detects the given centres per image (the images are told apart by their first pixel)."""

    def __init__(self, centres_per_view):
        self.centres_per_view = centres_per_view
        self.calls = []

    def detect_many(self, images_rgb, min_score=0.5, max_detections=None):
        views = [int(image[0, 0, 0]) for image in images_rgb]
        self.calls += [(view, max_detections) for view in views]
        return [[_Detection(c) for c in self.centres_per_view[view]][:max_detections] for view in views]


def _image(view, spots):
    image = np.zeros((480, 640, 3), np.uint8)
    image[0, 0] = view
    for x, y in spots:
        image[y - 1:y + 2, x - 1:x + 2] = 255
    return image


def test_each_detection_is_one_person_at_its_heatmap_peak():
    spots = [[(200, 150), (420, 300)], [(320, 240)], []]
    images = [_image(view, view_spots) for view, view_spots in enumerate(spots)]
    model = HeatmapModel("brightness", _Brightness(), outputs_logits=False, device="cpu")
    detector = _Detector(spots)
    found = frame_people(images, detector, model, joints=[5, 6], max_people=4)
    assert [len(view) for view in found.points] == [2, 1, 0]
    for view_people, maps, rois, view_spots in zip(found.points, found.heatmaps, found.rois, spots):
        assert view_people.shape[1:] == (2, 3)
        assert maps.shape == (len(view_spots), 2, 64, 64) and rois.shape == (len(view_spots), 2, 3)
        for person, person_maps, roi, spot in zip(view_people, maps, rois, view_spots):
            # 2 image px per heatmap px: the sub-pixel peak is within one heatmap pixel of the spot
            np.testing.assert_allclose(person[:, :2], np.tile(spot, (2, 1)), atol=2.0)
            assert (person[:, 2] > 0).all()
            # each crop's own heatmap and ROI: the spot maps onto the crop's brightest cell
            cell = roi @ np.array([*spot, 1.0])
            peak = np.unravel_index(np.argmax(person_maps[0]), person_maps[0].shape)[::-1]
            np.testing.assert_allclose(peak, cell, atol=1.0)
    assert detector.calls == [(0, 4), (1, 4), (2, 4)]


def test_max_people_keeps_the_best_detections():
    spots = [[(200, 150), (420, 300), (100, 400)]]
    model = HeatmapModel("brightness", _Brightness(), outputs_logits=False, device="cpu")
    (view,) = frame_people([_image(0, spots[0])], _Detector(spots), model, joints=[0], max_people=2).points
    assert len(view) == 2
    np.testing.assert_allclose(view[:, 0, :2], np.array(spots[0][:2], float), atol=2.0)


def test_a_person_the_detector_missed_gets_a_crop_from_its_projection():
    """The previous frame's person, projected, is cropped where no detection covers it; a person a
    detection covers is not cropped twice."""
    spots = [[(200, 150)]]
    model = HeatmapModel("brightness", _Brightness(), outputs_logits=False, device="cpu")
    image = _image(0, [(200, 150), (420, 300)])
    square = np.array([[-30, -40], [30, -40], [-30, 40], [30, 40], [0, 0], [0, 20]], float)
    expected = [np.stack([square + (200, 150), square + (420, 300)])]  # (P, J, 2): both people
    (view,) = frame_people([image], _Detector(spots), model, joints=[0], max_people=4, expected=expected).points
    assert len(view) == 2  # the detection, then one crop for the missed person
    np.testing.assert_allclose(view[:, 0, :2], [[200, 150], [420, 300]], atol=2.0)
    behind = [np.full((1, 6, 2), np.nan)]  # a person behind the camera projects nowhere
    (alone,) = frame_people([image], _Detector(spots), model, joints=[0], max_people=4, expected=behind).points
    assert len(alone) == 1


class _TileDetector:
    """Sees a person centred at each given image point in every tile that holds it (the detections
    are in the tile's normalised coordinates, as BlazePoseDetector's), one image after another."""

    def __init__(self, image_size, people):
        self.image_size, self.people, self.tiles = image_size, people, []

    def detect_many(self, tiles, min_score=0.5, iou_threshold=0.3, max_detections=None):
        from harvest_tasks.heatmaps.people import SEARCH_TILE

        width, height = self.image_size
        side = int(round(SEARCH_TILE * min(width, height)))
        found = []
        for tile in tiles:
            x0, y0 = int(tile[0, 0, 0]), int(tile[0, 0, 1])  # the test writes each tile's corner into it
            self.tiles.append((x0, y0))
            found.append([_Detection((x - x0, y - y0), side_px=size) for x, y, size in self.people
                          if x0 <= x < x0 + side and y0 <= y < y0 + side])
        return found


def test_tiles_find_a_person_too_small_for_the_whole_image_once():
    from harvest_tasks.heatmaps.people import tile_detections

    width, height = 600, 1000
    image = np.zeros((height, width, 3), np.float64)
    ys, xs = np.mgrid[0:height, 0:width]
    image[..., 0], image[..., 1] = xs, ys  # each tile's first pixel tells its corner
    main = Roi(300.0, 600.0, 800.0, 0.0)
    # the small person far off, and a tile's view of part of the main person about its centre
    detector = _TileDetector((width, height), [(80, 150, 200), (310, 580, 700)])
    found = tile_detections(image, detector, 0.5, [main])
    assert len(detector.tiles) > 1 and len(found) == 1
    np.testing.assert_allclose([found[0].x_center, found[0].y_center], [80, 150], atol=1e-6)


def _person_at(centre, spread=(30, 40)):
    """(6, 2) joints of a person about `centre` in image pixels."""
    square = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1], [0, 0], [0, 0.5]], float) * spread
    return square + centre


def test_detection_runs_only_where_the_projected_crops_cannot_serve():
    from harvest_tasks.heatmaps.people import views_to_detect

    size = (640, 480)
    person, outside = _person_at((200, 150)), _person_at((900, 150))
    expected = [np.stack([person]),  # projects into the view and was seen there: its crop serves
                np.stack([person]),  # projects into the view, but the view lost it last frame
                np.stack([outside]),  # projects outside the image: no crop to make
                np.zeros((0, 6, 2)),  # nobody yet
                np.stack([person, outside])]  # one seen inside, one outside: the crop serves
    seen = [np.array([True]), np.array([False]), np.array([True]), np.zeros(0, bool), np.array([True, False])]
    np.testing.assert_array_equal(views_to_detect(expected, seen, [size] * 5), [False, True, True, True, False])


def test_a_view_that_skips_detection_finds_its_people_from_their_projections():
    """The detector sees only the views of `detect`; a view without it finds the same person from
    the projected crop as a detecting view does from its detection."""
    spots = [[(200, 150)], [(200, 150)]]
    model = HeatmapModel("brightness", _Brightness(), outputs_logits=False, device="cpu")
    images = [_image(view, [(200, 150)]) for view in range(2)]
    expected = [np.stack([_person_at((200, 150))])] * 2
    detector = _Detector(spots)
    found = frame_people(images, detector, model, joints=[0], max_people=4, expected=expected,
                         detect=[False, True])
    assert detector.calls == [(1, 4)]
    assert [len(view) for view in found.points] == [1, 1]
    np.testing.assert_allclose(found.points[0][:, 0, :2], found.points[1][:, 0, :2], atol=2.0)
    np.testing.assert_allclose(found.points[0][0, 0, :2], [200, 150], atol=2.0)
    detector.calls.clear()
    (alone, _) = frame_people(images, detector, model, joints=[0], max_people=4, detect=[False, False]).points
    assert detector.calls == [] and len(alone) == 0  # nothing expected and no detection: nobody


def test_two_overlapping_expected_people_get_a_crop_each_without_detection():
    """A projected crop stands aside only for a detection: two people whose projections overlap
    (one behind the other in this view) are both cropped when the detector does not run there."""
    model = HeatmapModel("brightness", _Brightness(), outputs_logits=False, device="cpu")
    image = _image(0, [(200, 150), (215, 160)])
    expected = [np.stack([_person_at((200, 150)), _person_at((215, 160))])]
    detector = _Detector([[]])
    (view,) = frame_people([image], detector, model, joints=[0], max_people=4, expected=expected,
                           detect=[False]).points
    assert detector.calls == [] and len(view) == 2


def test_tiles_are_searched_once_a_second_and_every_view_detected_every_25th_frame():
    from harvest_tasks.evidence.video_people import DETECT_EVERY, search_every

    assert [f for f in range(100) if f % search_every(60.0) == 0] == [0, 60]
    assert [f for f in range(100) if f % search_every(25.0) == 0] == [0, 25, 50, 75]
    assert search_every(None) == DETECT_EVERY == 25  # no frame rate: as often as the detection
    assert search_every(0.5) == 1  # slower than a frame a second: every frame
