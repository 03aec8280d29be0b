"""`harvest bench shelf --data DIR [--evidence keypoints|heatmaps]`: every person on the Shelf test
range (301 frames, 5 cameras), harvested by `harvest run` as a user runs it, scored against the
ground truth.

The session is built from the distribution's OpenPose BODY_25 candidates in one of two forms:

* `keypoints` (the default): a keypoint session (Pose2Sim's layout: pose/<camera>/<camera>_<frame>.json),
  the candidates of each view and frame grouped into 2D people by their part affinities, as
  OpenPose itself groups them. Harvest then finds the people across views, tracks them and solves
  each one's exact PS from its own 2D joints.
* `heatmaps`: full-frame heatmaps (bench/shelf_heatmaps.py), one map per joint holding every
  candidate, as a bottom-up detector without part affinity fields gives them. Harvest finds the
  people in 3D from the maps alone (docs/method.md, Several people).

Nothing here reads the ground truth before the scoring, and nothing is fitted to it: the one
setting the benchmark chooses is the PS grid (`GRID_SIZE` voxels over the 2.2 m cube), for speed.
The scores follow the data's README: PCP per actor (1-3) and average, under the published protocol
(each actor against the closest prediction) and one-to-one (each prediction to one actor, a missed
actor scores zero), and MPJPE. The JSON also gives each stage's seconds, the PS's milliseconds per
person-frame, the run's peak memory, and the PS of the first frames' people again at 64^3 against
`harvest bench ps`'s frames at 64^3, one after the other in this process (`ps_grid64`).

    harvest bench shelf --data ../shared/data/shelf [--evidence heatmaps] [--json]
"""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_ps import synthetic_frames
from bench.bench_throughput import harvest_run
from bench.paf_grouping import group_people
from bench.shelf_data import BODY25_PAF_PAIRS, ShelfData, read_shelf
from bench.shelf_heatmaps import write_shelf_heatmaps
from bench.shelf_scoring import NUM_SHELF_JOINTS, coco17_to_shelf, score_shelf_protocols
from harvest_tasks.session.calibration import save_calibration_toml
from harvest_tasks.session.keypoints import write_pose_folders
from harvest_tasks.products.rounds import read_finished_persons

GRID_SIZE = 32  # 6.9 cm voxels over a person's 2.2 m cube
SESSION_ID = "shelf"
PS_COMPARISON_GRID = 64  # the bound: a person-frame at 64^3 no slower than a `harvest bench ps` frame
PS_COMPARISON_FRAMES = 32
EVIDENCE = ("keypoints", "heatmaps")
LONG_TRACK_FRAMES = 10  # a track this long is someone, not a moment's ghost


def _keypoint_input(shelf: ShelfData, root: Path, num_frames: int) -> str:
    names = shelf.cameras.names
    people = [[np.array(group_people(shelf.candidates[camera][f].joints, shelf.candidates[camera][f].pafs,
                                     BODY25_PAF_PAIRS)).reshape(-1, 25, 3) for camera in names]
              for f in range(num_frames)]
    write_pose_folders(root / "pose", people, names)
    return 'keypoints = "pose"\nkeypoint_layout = "body_25"\n'


def _heatmap_input(shelf: ShelfData, root: Path, num_frames: int) -> str:
    write_shelf_heatmaps(shelf, root / "heatmaps.zarr", num_frames=num_frames)
    return 'heatmaps = "heatmaps.zarr"\n'


def build_shelf_session(data: str | Path, root: str | Path, evidence: str = "keypoints",
                        num_frames: int | None = None) -> tuple[Path, list]:
    """A session of the Shelf candidates of the first `num_frames` frames (all by default) in
    `root`, as keypoints or full-frame heatmaps (module doc) -> its path and the ground truth (per
    frame, actor -> (15, 3) metres), which the session does not hold."""
    if evidence not in EVIDENCE:
        raise ValueError(f"--evidence must be one of {', '.join(EVIDENCE)}, got {evidence!r}")
    shelf = read_shelf(data)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    num_frames = len(shelf.groundtruth) if num_frames is None else min(num_frames, len(shelf.groundtruth))
    inputs = (_keypoint_input if evidence == "keypoints" else _heatmap_input)(shelf, root, num_frames)
    save_calibration_toml(shelf.cameras, root / "calibration.toml")
    (root / "session.toml").write_text(
        f'session_id = "{SESSION_ID}"\ncalibration = "calibration.toml"\n{inputs}skeleton = "coco17"\n')
    (root / "config.toml").write_text(f"[fusion]\ngrid_size = {GRID_SIZE}\n")
    return root, shelf.groundtruth[:num_frames]


def shelf_scores(poses: np.ndarray, groundtruth: list) -> dict:
    """PCP and MPJPE of per-person poses (F, P, 17, 3) in coco17, NaN where a person is absent."""
    predictions = [coco17_to_shelf(frame[np.isfinite(frame).all(-1).any(-1)]) for frame in poses]
    return {protocol: {"actors": {str(actor + 1): round(pcp, 2) for actor, pcp in score.actor_pcp.items()},
                       "average": round(score.average_pcp, 2), "mpjpe_mm": round(score.mpjpe_mm, 1)}
            for protocol, score in score_shelf_protocols(predictions, groundtruth).items()}


def shelf_identity(poses: np.ndarray, groundtruth: list, long_frames: int = LONG_TRACK_FRAMES) -> dict:
    """Who is who against the ground truth's actors, for per-person poses (F, P, 17, 3) in coco17
    (NaN where a person is absent; the person axis is the identity): tracks, tracks of at least
    `long_frames` frames, tracks matching no actor in any frame (and their person-frames), and
    motmetrics' IDF1, ID switches, fragmentations, MOTA over the frames with an annotated actor.
    Shelf annotates some of the people present in some frames only: a track of an unannotated
    person counts as false positives there, which lowers MOTA and IDF1 but not the switches."""
    from harvest_tasks.products.evaluation.identity_metrics import identity_score

    present = np.isfinite(poses).all(-1).any(-1)  # (F, P)
    annotated = [f for f, people in enumerate(groundtruth) if people]
    truth_ids = [np.array(sorted(groundtruth[f]), dtype=np.int64) for f in annotated]
    truth_poses = [np.array([groundtruth[f][a][:NUM_SHELF_JOINTS] for a in ids]) for f, ids in zip(annotated, truth_ids)]
    ids = [np.flatnonzero(present[f]) for f in annotated]
    ours = [coco17_to_shelf(poses[f, who]) for f, who in zip(annotated, ids)]
    score = identity_score(truth_ids, truth_poses, ids, ours)
    frames = present.sum(0)
    unmatched = [p for p in range(poses.shape[1]) if p in score.unmatched_identities or not present[annotated, p].any()]
    return {"tracks": int(poses.shape[1]), f"tracks_of_{long_frames}_frames": int((frames >= long_frames).sum()),
            "tracks_matching_no_actor": len(unmatched),
            "person_frames_matching_no_actor": int(frames[unmatched].sum()), **score.as_dict()}


def bench_shelf(data: str | Path | None = None, work: str | Path | None = None, evidence: str = "keypoints") -> dict:
    if data is None:
        raise ValueError("the shelf benchmark needs --data DIR: the Shelf directory (calibration.json, detection/, gt.txt)")
    with tempfile.TemporaryDirectory(prefix="harvest-shelf-", dir=work) as scratch:
        started = time.perf_counter()
        session, groundtruth = build_shelf_session(data, Path(scratch) / SESSION_ID, evidence)
        build_s = time.perf_counter() - started
        store = Path(scratch) / "store"
        run = harvest_run(session, store, "--config", str(session / "config.toml"))
        # The largest resident set of any finished child: the harvest run's (ru_maxrss is in KiB on Linux).
        peak_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        persons = read_finished_persons(store, SESSION_ID)
        ps_grid64 = ps_at_grid(session, store, PS_COMPARISON_GRID)
    poses = np.stack([person.mean for person in persons], axis=1)  # (F, P, 17, 3)
    num_frames = len(groundtruth)
    return {
        "benchmark": "shelf",
        "evidence": evidence,
        "input": ("OpenPose BODY_25 candidates of the data, PAF-grouped per view, as a keypoint session"
                  if evidence == "keypoints" else
                  "OpenPose BODY_25 candidates of the data as full-frame heatmaps (stride 4, a Gaussian per "
                  "candidate, its score as amplitude), no part affinities"),
        "frames": num_frames,
        "ps_grid": GRID_SIZE,
        "pcp": shelf_scores(poses, groundtruth),
        "persons_tracked": len(persons),
        "identity": shelf_identity(poses, groundtruth),
        "people_per_frame": round(float(np.isfinite(poses).all(-1).any(-1).sum(1).mean()), 2),
        "harvest_run_wall_s": run["wall_s"],
        "seconds_per_frame": round(run["wall_s"] / num_frames, 4),
        "stage_s": run["stage_s"],
        "ps_ms_per_person_frame": round(1e3 * run["stage_s"]["ps"] / sum(int(p.present.sum()) for p in persons), 1),
        f"ps_grid{PS_COMPARISON_GRID}": ps_grid64,
        "peak_rss_gib": round(peak_rss / 2**30, 2),
        "session_build_s": round(build_s, 2),
    }


def ps_at_grid(session: Path, store: Path, grid_size: int, num_frames: int = PS_COMPARISON_FRAMES) -> dict:
    """The PS of the harvested round's people on its first `num_frames` frames again, at
    `grid_size`^3, against `harvest bench ps`'s synthetic frames at the same grid, in this process
    one after the other: milliseconds per person-frame and per bench frame (median)."""
    import torch

    from harvest_tasks.evidence.person_frames import harvest_person_frames
    from harvest_tasks.fusion.unaries import fusion_cameras
    from harvest_tasks.ps.frame import harvest_frame
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext
    from harvest_tasks.store.reads import read_array
    from storage_schemas.configs import FusionConfig, PSConfig, load_config

    config = load_config(session / "config.toml")
    config = config.model_copy(update={"fusion": config.fusion.model_copy(update={"grid_size": grid_size})})
    ctx = HarvestContext(load_session(session), str(store), config)
    limb_lengths = read_array(ctx.round["limb_lengths"])
    device = torch.device("cpu")
    frames = np.arange(min(num_frames, ctx.plan.num_frames))
    list(harvest_person_frames(ctx, frames[:1], limb_lengths, device))  # warm-up
    person_seconds = []
    started = time.perf_counter()
    for _ in harvest_person_frames(ctx, frames, limb_lengths, device):
        person_seconds.append(time.perf_counter() - started)
        started = time.perf_counter()
    rig, skeleton, bench_frames, bench_limbs = synthetic_frames(12, 4)
    cameras = fusion_cameras(rig, device)
    fusion, ps = FusionConfig(grid_size=grid_size), PSConfig()
    bench_seconds = []
    for heatmaps, rois, cube in bench_frames:
        inputs = [torch.as_tensor(a, dtype=torch.float32) for a in (heatmaps, rois, cube)]
        started = time.perf_counter()
        harvest_frame(inputs[0], inputs[1], cameras, inputs[2], skeleton.parents, bench_limbs, fusion, ps)
        bench_seconds.append(time.perf_counter() - started)
    return {"person_frames": len(person_seconds),
            "ms_per_person_frame_median": round(1e3 * float(np.median(person_seconds)), 1),
            "ms_per_person_frame_mean": round(1e3 * float(np.mean(person_seconds)), 1),
            "bench_ps_ms_per_frame_median": round(1e3 * float(np.median(bench_seconds[1:])), 1)}
