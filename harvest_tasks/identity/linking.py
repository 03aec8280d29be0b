"""The tracklets of the whole session linked into identities by one exact assignment.

Every frame a tracklet covers is worth `birth_cost / (confirm_frames - ½)`, the cost of leaving it
out (a miss); a new identity costs `birth_cost`; a link costs what `link_costs.py` says. So an
identity is made only of tracklets covering at least `confirm_frames` frames in all (a birth seen
less is tentative and left out: a ghost), and a link is made where it costs less than the second
identity it saves, or where it brings in a tentative tracklet for less than that tracklet is worth.
The least total over every choice is found exactly (`min_cost_paths.py`), with at most `capacity`
identities (`persons = N`): the capacity is the linking's, not a cut of the longest tracks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvest_tasks.identity.link_costs import LinkCosts
from harvest_tasks.identity.min_cost_paths import min_cost_paths
from harvest_tasks.identity.tracklets import Tracklet
from storage_schemas.configs import TrackingConfig


@dataclass(frozen=True)
class Link:
    """One link an identity was made of: tracklet `before`'s person is tracklet `after`'s."""

    before: int
    after: int
    gap: int  # frames from before's last frame to after's first (<= 0: frames shared)
    motion: float
    absence: float
    signature: float

    @property
    def cost(self) -> float:
        return self.motion + self.absence + self.signature


def frame_reward(num_frames: int, config: TrackingConfig = TrackingConfig()) -> float:
    """What each frame an identity covers is worth: an identity pays its birth from `confirm_frames`
    frames on (or from every frame of a shorter session of `num_frames`)."""
    confirm = max(min(config.confirm_frames, num_frames), 1)
    return config.birth_cost / (confirm - 0.5)


def link_tracklets(tracklets: Sequence[Tracklet], costs: LinkCosts, num_frames: int, capacity: int | None = None,
                   config: TrackingConfig = TrackingConfig()) -> tuple[list[list[int]], list[Link]]:
    """The identities, each the indices of its tracklets in time order, and the links made
    between them. tracklets in order of their start; costs from `link_costs` over them."""
    total = costs.total
    if capacity is None:
        # Without a cap a link is worth making only below a birth (it saves one, or brings in a
        # tentative tracklet worth less than one): the dearer pairs are left out of the graph.
        cheap = total < config.birth_cost
    else:
        cheap = np.ones(len(total), bool)
    lengths = np.array([t.length for t in tracklets], dtype=np.float64)
    reward = frame_reward(num_frames, config)
    paths = min_cost_paths(-reward * lengths, np.full(len(tracklets), config.birth_cost), np.zeros(len(tracklets)),
                           np.stack([costs.before[cheap], costs.after[cheap]], axis=-1), total[cheap], capacity)
    index = {(int(b), int(a)): k for k, (b, a) in enumerate(zip(costs.before, costs.after))}
    links = []
    for path in paths:
        for before, after in zip(path, path[1:]):
            k = index[(before, after)]
            links.append(Link(before, after, int(costs.gaps[k]), float(costs.motion[k]), float(costs.absence[k]),
                              float(costs.signature[k])))
    return paths, links
