"""`harvest bench association`: the cross-view association (harvest_tasks/multiperson/association.py)
of one frame, timed on crowded frames and on ordinary ones, and scored against the truth.

A frame holds two people standing at random places in the area, seen by a ring of `cameras`. On
an ordinary frame each view holds just their 2D people; on a crowded one each view also holds
`fakes` 2D people that are nobody (`fake_people`): a detector's garbage, joints grouped into
people where there is no one. Figures: seconds per frame (median and slowest, and the processor
time, which a busy machine inflates less), the pairs of 2D people the screen keeps for the DLT
and the pairs that fit their own two views, and whether the association found the right people:
exactly the two, each within 2 cm (MPJPE) of its truth.

    harvest bench association [--json]
    python -m bench.bench_association [--fakes 80] [--cameras 4] [--frames 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup, random_rig
from harvest_tasks.multiperson import association
from harvest_tasks.multiperson.observations import view_observations
from harvest_tasks.multiperson.pair_proposals import own_fits, pair_proposals, screened_pairs
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.configs import AssociationConfig
from storage_schemas.skeleton import Skeleton, load_skeleton

RIGHT_MPJPE = 0.02  # metres: a person found this close to its truth is found (pixel noise alone is ~5 mm)


def standing(skeleton: Skeleton, position: np.ndarray, yaw: float, phase: float) -> np.ndarray:
    """(J, 3) the walking body at `phase`, turned by `yaw` about z, pelvis above `position` (x, y)."""
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return body_frame_pose(phase, skeleton) @ rotation.T + np.array([position[0], position[1], 0.0])


def seen_people(rig: CameraGroup, people: np.ndarray, rng: np.random.Generator,
                noise_px: float = 1.0) -> list[np.ndarray]:
    """Each view's 2D people (P, J, 3) (pixel x, y, confidence) of world people (P, J, 3): pixel noise,
    confidence 0.5 to 1, a joint outside the image missing."""
    pixels = rig.project(people)  # (C, P, J, 2)
    views = []
    for c, camera in enumerate(rig):
        xy = pixels[c] + rng.normal(0, noise_px, pixels[c].shape)
        inside = (xy >= 0).all(-1) & (xy[..., 0] < camera.size[0]) & (xy[..., 1] < camera.size[1])
        confidence = np.where(inside, rng.uniform(0.5, 1.0, inside.shape), 0.0)
        views.append(np.concatenate([xy, confidence[..., None]], -1))
    return views


def fake_people(size: tuple[int, int], count: int, num_joints: int, rng: np.random.Generator) -> np.ndarray:
    """(count, J, 3) 2D people that are nobody: each joint anywhere in the image of `size` (width,
    height), confidence 0.1 to 0.6, a third of the joints missing."""
    xy = rng.uniform(0, 1, (count, num_joints, 2)) * np.asarray(size, dtype=float)
    confidence = np.where(rng.random((count, num_joints)) < 1 / 3, 0.0, rng.uniform(0.1, 0.6, (count, num_joints)))
    return np.concatenate([xy, confidence[..., None]], -1)


def crowded_views(rig: CameraGroup, people: np.ndarray, fakes: int, rng: np.random.Generator) -> list[np.ndarray]:
    """`seen_people` of people (P, J, 3) with `fakes` `fake_people` added to every view, rows shuffled."""
    views = []
    for camera, view in zip(rig, seen_people(rig, people, rng)):
        rows = np.concatenate([view, fake_people(camera.size, fakes, people.shape[1], rng)])
        views.append(rows[rng.permutation(len(rows))])
    return views


def right_people(found: list, people: np.ndarray) -> tuple[bool, list[float]]:
    """Whether `found` (association.Person3D) is exactly the people (P, J, 3), each the nearest of
    one within RIGHT_MPJPE; and each true person's MPJPE (mm) to its nearest found one."""
    if not found:
        return False, []
    errors = np.array([[np.nanmean(np.linalg.norm(f.joints - p, axis=-1)) for p in people] for f in found])
    nearest = errors.min(0)
    right = len(found) == len(people) and sorted(errors.argmin(1)) == list(range(len(people))) \
        and bool((nearest < RIGHT_MPJPE).all())
    return right, [round(float(e) * 1000, 1) for e in nearest]


def bench_association(fakes: int = 80, cameras: int = 4, frames: int = 5, seed: int = 0) -> dict:
    skeleton = load_skeleton("coco17")
    rig = random_rig(cameras, radius=4.5, height=1.6, size=(1280, 960), focal=1000.0, seed=5,
                     target=(0.0, 0.0, 0.9))
    rng = np.random.default_rng(seed)
    config = AssociationConfig()
    figures: dict[str, dict] = {}
    for name, count in (("ordinary", 0), ("crowded", fakes)):
        seconds, cpu_seconds, right, mpjpe, screened, fitting = [], [], [], [], [], []
        for _ in range(frames):
            centre = rng.uniform(-1.0, 1.0, 2)
            offset = rng.uniform(0.6, 1.5) * np.array([np.cos(angle := rng.uniform(0, 2 * np.pi)), np.sin(angle)])
            people = np.stack([standing(skeleton, centre, rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)),
                               standing(skeleton, centre + offset, rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi))])
            views = crowded_views(rig, people, count, rng)
            start, cpu_start = time.perf_counter(), time.process_time()
            found = association.associate_frame(views, rig, skeleton.edge_indices, config)
            seconds.append(time.perf_counter() - start)
            cpu_seconds.append(time.process_time() - cpu_start)
            ok, errors = right_people(found, people)
            right.append(ok)
            mpjpe += errors
            # Where the time goes: how many pairs of 2D people reach the DLT, and how many fit.
            observations = view_observations(views, rig, config.min_confidence)
            pairs = screened_pairs(observations, config.support_distance, config.min_common_joints)
            pairs, points = pair_proposals(observations, pairs)
            fits = own_fits(pairs, points, observations, config.min_common_joints)
            screened.append(len(pairs))
            fitting.append(int((fits < config.support_distance).sum()))
        people_per_view = 2 + count
        figures[name] = {
            "people_per_view": people_per_view,
            "pairs_per_frame": int(people_per_view ** 2 * cameras * (cameras - 1) // 2),
            "screened_pairs_per_frame": int(np.median(screened)),
            "pairs_fitting_own_views_per_frame": int(np.median(fitting)),
            "seconds_per_frame_median": round(float(np.median(seconds)), 3),
            "seconds_per_frame_max": round(float(np.max(seconds)), 3),
            "cpu_seconds_per_frame_median": round(float(np.median(cpu_seconds)), 3),
            "frames_right": f"{sum(right)}/{frames}",
            "mpjpe_mm_max": max(mpjpe) if mpjpe else None,
        }
    return {"benchmark": "association", "cameras": cameras, "frames": frames, "true_people": 2,
            "fakes_per_view": fakes, "right_means": f"exactly the true people, each within {RIGHT_MPJPE * 1000:.0f} mm",
            "figures": figures}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fakes", type=int, default=80, help="fake 2D people per view on a crowded frame")
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--frames", type=int, default=5, help="frames of each kind")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    json.dump(bench_association(args.fakes, args.cameras, args.frames, args.seed), sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
