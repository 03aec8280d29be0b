"""`harvest bench multiperson`: every person of synthetic scenes of several people, harvested by the
stages in-process and scored against their ground truth, with and without the association's
completion of joints from one view (`persons.association.complete_from_one_view`), the default
that these scenes set.

Scenes (harvest_tasks/synthetic/multiperson.py): `num_people` walking in a ring of 5 cameras, two
of them passing 0.5 m apart, one entering late and leaving early, 15 % of the 2D joints dropped and
15 % of the people occluded in a view, false 2D people. Each true person is matched to the track
nearest to it; figures: tracks found, MPJPE and its 95th percentile, PCK at 10 cm, and the share of
a person's frames with a joint the association could not triangulate, and the share of its
joints estimated at all (MPJPE is over those). The same scenes are also
written as full-frame bottom-up heatmaps (one map holds every person's peaks), once clean and once
with a real detector's faults (`DETECTOR_FAULTS`), and harvested through the people found in 3D
(harvest_tasks/multiperson/bottom_up.py). Per person: its MPJPE. Of the identities (the persons
stage's, from the identity model harvest_tasks.identity.identify_people) against the true people:
motmetrics' IDF1, ID switches, fragmentations and MOTA, how many identities each true person was
given and the identities matching no one (harvest_tasks/products/evaluation/groundtruth_identities.py).

    harvest bench multiperson [--json]
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from harvest_tasks.products.evaluation.groundtruth_identities import tracks_identity_score
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.products.rounds import read_finished_persons
from harvest_tasks.synthetic.multiperson import ViewNoise, make_multiperson_session
from storage_schemas.configs import AssociationConfig, FusionConfig, PersonsConfig, PipelineConfig

NOISE = ViewNoise(drop=0.15, occlusion=0.15)
# A real bottom-up detector's faults on top (the heatmaps form only): duplicate and spurious peaks,
# low scores on true joints; merged peaks and close passes come with the scenes.
DETECTOR_FAULTS = replace(NOISE, low_score=0.15, duplicate=0.1, spurious=1.0)


def score_persons(truth: np.ndarray, poses: np.ndarray, triangulated: np.ndarray,
                  tracked: np.ndarray | None = None) -> dict:
    """truth (F, T, J, 3) and harvested poses and triangulated joints (F, P, J, 3), NaN where
    absent; tracked (F, P) the identities' frames (default: where a pose has a joint). `identity`:
    motmetrics' figures of the identities (the person axis) against the true people (0..T-1)."""
    tracked = np.isfinite(poses).all(-1).any(-1) if tracked is None else tracked
    identity = tracks_identity_score(truth, np.arange(truth.shape[1]), poses, tracked)
    errors, incomplete, per_person = [], [], []
    for person in range(truth.shape[1]):
        present = np.isfinite(truth[:, person]).all(-1).all(-1)
        distance = [np.nanmean(np.linalg.norm(poses[present, p] - truth[present, person], axis=-1))
                    for p in range(poses.shape[1])]
        track = int(np.nanargmin(distance))
        errors.append(np.linalg.norm(poses[present, track] - truth[present, person], axis=-1).ravel())
        incomplete.append(np.isnan(triangulated[present, track]).any(-1).any(-1).mean())
        per_person.append(round(float(np.nanmean(errors[-1])) * 1000, 1))
    error = np.concatenate(errors)
    # MPJPE is over the joints estimated only: read it beside joints_estimated (a harvest that
    # leaves its hardest joints empty scores a lower MPJPE); PCK counts an empty joint as missed.
    return {"tracks": int(poses.shape[1]), "joints_estimated": round(float(np.isfinite(error).mean()), 4),
            "mpjpe_mm": round(float(np.nanmean(error)) * 1000, 1),
            "p95_mm": round(float(np.nanpercentile(error, 95)) * 1000, 1),
            "pck_10cm": round(float(np.mean(np.nan_to_num(error, nan=1.0) < 0.1)), 4),
            "frames_with_untriangulated_joint": round(float(np.mean(incomplete)), 4),
            "person_mpjpe_mm": per_person, "identity": identity.as_dict()}


def bench_multiperson(num_frames: int = 40, num_people: int = 4, seeds: tuple[int, ...] = (0, 1)) -> dict:
    figures = {}
    with tempfile.TemporaryDirectory(prefix="harvest-multiperson-") as scratch:
        for seed in seeds:
            scene = make_multiperson_session(Path(scratch) / f"scene{seed}", num_frames=num_frames,
                                             num_people=num_people, seed=seed, noise=NOISE)
            bottom_up = make_multiperson_session(Path(scratch) / f"bottom-up{seed}", num_frames=num_frames,
                                                 num_people=num_people, seed=seed, noise=NOISE, form="heatmaps")
            faulty = make_multiperson_session(Path(scratch) / f"faulty{seed}", num_frames=num_frames,
                                              num_people=num_people, seed=seed, noise=DETECTOR_FAULTS, form="heatmaps")
            for name, path, complete in (("keypoints", scene.path, True), ("keypoints", scene.path, False),
                                         ("bottom-up heatmaps", bottom_up.path, True),
                                         ("bottom-up heatmaps with detector faults", faulty.path, True)):
                config = PipelineConfig(fusion=FusionConfig(grid_size=32), persons=PersonsConfig(
                    association=AssociationConfig(complete_from_one_view=complete)))
                store = Path(scratch) / f"store-{seed}-{name}-{complete}"
                ctx = HarvestContext(load_session(path), str(store), config)
                run_all_stages(ctx)
                persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
                poses = np.stack([person.mean for person in persons], axis=1)
                present = np.stack([person.present for person in persons], axis=1)
                figures[f"seed {seed}, {name}, complete_from_one_view={complete}"] = score_persons(
                    scene.truth, poses, ctx.round["person_joints"][:].astype(np.float64), present)
    return {"benchmark": "multiperson", "frames": num_frames, "people": num_people, "ps_grid": 32,
            "noise": {"drop": NOISE.drop, "occlusion": NOISE.occlusion, "pixel_noise": NOISE.pixel_noise},
            "detector_faults": {"low_score": DETECTOR_FAULTS.low_score, "duplicate": DETECTOR_FAULTS.duplicate,
                                "spurious_per_view_and_joint": DETECTOR_FAULTS.spurious},
            "figures": figures}
