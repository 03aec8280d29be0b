"""Prototype of `harvest bench shelf`: every person on the Shelf test range (301 frames, 5 cameras),
from OpenPose's own candidates, scored against the ground truth.

Per view and frame the BODY_25 candidates are grouped into 2D people by their part affinities and
mapped to coco17; the 2D people of all views are associated into 3D people from the geometry alone
(harvest_tasks/multiperson/association.py) and tracked (tracking.py). With --ps each person is
then refined by the exact PS: per view a heatmap of that person's own 2D joints only (Gaussians),
a cube around its triangulated joints, its track's own limb lengths (medians of its triangulated
limbs). Each result is scored as it is and smoothed over +-`half_window` frames of each track,
mapped to the Shelf joints, under both protocols of the data's README. Nothing here reads the
ground truth before the scoring. Prints one JSON object.

    python -m bench.shelf_prototype --data ../shared/data/shelf [--half-window 1] [--ps [--grid 32]]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from bench.bench_shelf import shelf_scores
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.multiperson.association import AssociationConfig, associate_frame
from harvest_tasks.multiperson.paf_grouping import BODY25_TO_COCO17, group_people
from harvest_tasks.multiperson.person_ps import person_limb_lengths, refine_person
from harvest_tasks.multiperson.tracking import TrackingConfig, person_poses, smooth_poses, track_people
from harvest_tasks.session.shelf import BODY25_PAF_PAIRS, OpenPoseFrame, read_shelf
from harvest_tasks.threads import use_threads
from storage_schemas.configs import FusionConfig, PSConfig
from storage_schemas.skeleton import load_skeleton


def coco17_people(frame: OpenPoseFrame) -> np.ndarray:
    """One view's 2D people in one frame, (P, 17, 3) pixel x, y, score in coco17 order."""
    people = group_people(frame.joints, frame.pafs, BODY25_PAF_PAIRS)
    return np.stack([person[BODY25_TO_COCO17] for person in people]) if people else np.zeros((0, 17, 3))


def bench_shelf_prototype(data: Path, half_window: int = 1, refine: bool = False, grid_size: int = 32,
                          association: AssociationConfig = AssociationConfig(),
                          tracking: TrackingConfig = TrackingConfig()) -> dict:
    shelf = read_shelf(data)
    cameras = shelf.cameras
    skeleton = load_skeleton("coco17")
    num_frames = len(shelf.groundtruth)
    seconds = {}

    started = time.perf_counter()
    views = [[coco17_people(shelf.candidates[camera.name][f]) for camera in cameras] for f in range(num_frames)]
    seconds["grouping"] = time.perf_counter() - started

    started = time.perf_counter()
    people = [associate_frame(frame_views, cameras, skeleton.edge_indices, association) for frame_views in views]
    seconds["association"] = time.perf_counter() - started

    started = time.perf_counter()
    detections = [np.stack([p.joints for p in found]) if found else np.zeros((0, 17, 3)) for found in people]
    tracks = track_people(detections, tracking)
    triangulated = person_poses(detections, tracks)  # (F, P, 17, 3)
    seconds["tracking"] = time.perf_counter() - started
    results = {"triangulated": triangulated}

    if refine:
        started = time.perf_counter()
        limb_lengths = person_limb_lengths(triangulated, skeleton.parents)
        fusion, ps = FusionConfig(grid_size=grid_size), PSConfig()
        fusion_rig = fusion_cameras(cameras, torch.device("cpu"))
        column = {person.id: index for index, person in enumerate(tracks.persons)}
        refined = triangulated.copy()
        for f, (found, ids) in enumerate(zip(people, tracks.ids)):
            for person, identity in zip(found, ids):
                track = column[int(identity)]
                marginals = refine_person(person, views[f], fusion_rig, limb_lengths[track], skeleton.parents,
                                          fusion, ps)
                refined[f, track] = np.where(np.isfinite(marginals.mean), marginals.mean, person.joints)
        seconds["ps"] = time.perf_counter() - started
        results["ps"] = refined

    figures = {}
    for name, poses in results.items():
        figures[name] = shelf_scores(poses, shelf.groundtruth)
        if half_window > 0:
            started = time.perf_counter()
            smoothed = smooth_poses(poses, half_window)
            seconds["smoothing"] = time.perf_counter() - started
            figures[f"{name}+smoothed"] = shelf_scores(smoothed, shelf.groundtruth)
    return {
        "benchmark": "shelf-prototype",
        "input": "OpenPose BODY_25 candidates, PAF-grouped per view; triangulated, and with --ps the exact PS on "
                 "each person's own 2D joints; smoothed over each track",
        "frames": num_frames,
        "half_window": half_window,
        "ps_grid": grid_size if refine else None,
        "pcp": figures,
        "people_per_frame": round(float(np.mean([len(found) for found in people])), 2),
        "tracks": len(tracks.persons),
        "seconds_per_frame": {name: round(value / num_frames, 4) for name, value in seconds.items()},
        "seconds_total": round(sum(seconds.values()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True,
                        help="the Shelf directory (calibration.json, detection/, gt.txt)")
    parser.add_argument("--half-window", type=int, default=1, help="frames each side of the track smoothing (0: none)")
    parser.add_argument("--ps", action="store_true", help="refine each person by the exact PS on its own 2D joints")
    parser.add_argument("--grid", type=int, default=32, help="PS grid side in voxels (the cube is 2.2 m)")
    # One small solve per person gains nothing from a second thread, and on a shared 2-core machine
    # OpenMP threads that wait for a busy core slow each solve tenfold.
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    use_threads(args.threads)
    print(json.dumps(bench_shelf_prototype(args.data, args.half_window, args.ps, args.grid)))


if __name__ == "__main__":
    main()
