"""`harvest bench shelf`'s identity figures on a made-up stretch of Shelf ground truth: tracks, long
tracks, tracks matching no actor, and motmetrics' figures over the annotated frames."""

import numpy as np

from bench.bench_shelf import shelf_identity
from bench.shelf_scoring import coco17_to_shelf
from harvest_tasks.synthetic.identity_scenes import straight_walk


def test_shelf_identity_counts_tracks_ghosts_and_switches():
    walks = [straight_walk(20, (0.0, y, 0.0), (0.5, 0.0, 0.0)) for y in (0.0, 1.5)]  # (20, 17, 3) each, coco17
    truth = [coco17_to_shelf(w) for w in walks]
    # Actor 0 annotated in every frame but the first two, actor 3 in frames 10-19; frames 0-1 not at all.
    groundtruth = [{**({0: np.vstack([truth[0][f], [0, 0, 0]])} if f >= 2 else {}),
                    **({3: truth[1][f]} if f >= 10 else {})} for f in range(20)]
    poses = np.full((20, 4, 17, 3), np.nan)
    poses[:, 0] = walks[0]
    poses[10:, 1] = walks[1][10:]
    poses[3:8, 2] = walks[0][3:8] + np.array([4.0, 0.0, 0.0])  # a ghost, far from everyone
    poses[0:2, 3] = walks[1][0:2]  # present only where nobody is annotated
    figures = shelf_identity(poses, groundtruth, long_frames=10)
    assert figures["tracks"] == 4 and figures["tracks_of_10_frames"] == 2
    assert figures["tracks_matching_no_actor"] == 2 and figures["person_frames_matching_no_actor"] == 5 + 2
    assert figures["id_switches"] == 0 and figures["identities_per_person"] == {"0": 1, "3": 1}
    # 28 true person-frames all matched, 5 ghost frames false positives (frames 0-1 are not scored).
    assert figures["mota"] == np.float64(1 - 5 / 28).round(4)
