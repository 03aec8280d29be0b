"""`harvest bench multiperson`: every person of synthetic scenes of several people, harvested by the
stages in-process and scored against their ground truth, with and without the association's
completion of joints from one view (`persons.association.complete_from_one_view`), the default
that these scenes set.

Scenes (harvest_tasks/synthetic/multiperson.py): `num_people` walking in a ring of 5 cameras, two
of them passing 0.5 m apart, one entering late and leaving early, 15 % of the 2D joints dropped and
15 % of the people occluded in a view, false 2D people. Each true person is matched to the track
nearest to it; figures: tracks found, MPJPE and its 95th percentile, PCK at 10 cm, and the share of
a person's frames with a joint the association could not triangulate. The same scenes are also
written as full-frame bottom-up heatmaps (one map holds every person's peaks) and harvested
through the bottom-up grouping (harvest_tasks/multiperson/bottom_up.py).

    harvest bench multiperson [--json]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.products.rounds import read_finished_persons
from harvest_tasks.synthetic.multiperson import ViewNoise, make_multiperson_session
from storage_schemas.configs import AssociationConfig, FusionConfig, PersonsConfig, PipelineConfig

NOISE = ViewNoise(drop=0.15, occlusion=0.15)


def score_persons(truth: np.ndarray, poses: np.ndarray, triangulated: np.ndarray) -> dict:
    """truth (F, T, J, 3) and harvested poses and triangulated joints (F, P, J, 3), NaN where absent."""
    errors, incomplete = [], []
    for person in range(truth.shape[1]):
        present = np.isfinite(truth[:, person]).all(-1).all(-1)
        distance = [np.nanmean(np.linalg.norm(poses[present, p] - truth[present, person], axis=-1))
                    for p in range(poses.shape[1])]
        track = int(np.nanargmin(distance))
        errors.append(np.linalg.norm(poses[present, track] - truth[present, person], axis=-1).ravel())
        incomplete.append(np.isnan(triangulated[present, track]).any(-1).any(-1).mean())
    error = np.concatenate(errors)
    return {"tracks": int(poses.shape[1]), "mpjpe_mm": round(float(np.nanmean(error)) * 1000, 1),
            "p95_mm": round(float(np.nanpercentile(error, 95)) * 1000, 1),
            "pck_10cm": round(float(np.mean(np.nan_to_num(error, nan=1.0) < 0.1)), 4),
            "frames_with_untriangulated_joint": round(float(np.mean(incomplete)), 4)}


def bench_multiperson(num_frames: int = 40, num_people: int = 4, seeds: tuple[int, ...] = (0, 1)) -> dict:
    figures = {}
    with tempfile.TemporaryDirectory(prefix="harvest-multiperson-") as scratch:
        for seed in seeds:
            scene = make_multiperson_session(Path(scratch) / f"scene{seed}", num_frames=num_frames,
                                             num_people=num_people, seed=seed, noise=NOISE)
            bottom_up = make_multiperson_session(Path(scratch) / f"bottom-up{seed}", num_frames=num_frames,
                                                 num_people=num_people, seed=seed, noise=NOISE, form="heatmaps")
            for name, path, complete in (("keypoints", scene.path, True), ("keypoints", scene.path, False),
                                         ("bottom-up heatmaps", bottom_up.path, True)):
                config = PipelineConfig(fusion=FusionConfig(grid_size=32), persons=PersonsConfig(
                    association=AssociationConfig(complete_from_one_view=complete)))
                store = Path(scratch) / f"store-{seed}-{name}-{complete}"
                ctx = HarvestContext(load_session(path), str(store), config)
                run_all_stages(ctx)
                persons = read_finished_persons(ctx.store_uri, ctx.session.session_id)
                poses = np.stack([person.mean for person in persons], axis=1)
                figures[f"seed {seed}, {name}, complete_from_one_view={complete}"] = score_persons(
                    scene.truth, poses, ctx.round["person_joints"][:].astype(np.float64))
    return {"benchmark": "multiperson", "frames": num_frames, "people": num_people, "ps_grid": 32,
            "noise": {"drop": NOISE.drop, "occlusion": NOISE.occlusion, "pixel_noise": NOISE.pixel_noise},
            "figures": figures}
