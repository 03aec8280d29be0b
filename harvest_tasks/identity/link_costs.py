"""What it costs to say that one tracklet's person is the one of a later tracklet. Every cost is
at least 0, so that a path gains nothing by a detour through one more tracklet but what that
tracklet's frames are worth (linking.py); a link is made where it costs less than what it saves.

* Motion: the move from the earlier tracklet's last pose to the later one's first pose (the mean
  move of their shared joints), less what the two ends' velocities predict over the gap (carried at
  most `velocity_horizon_s`), costs ½ (miss / sigma)², sigma growing with the gap from
  `motion_sigma` by `motion_sigma_per_s`. A move faster than `max_speed` (beyond twice
  `motion_sigma` of noise) is no link at all: a speed veto.
* Absence: a person is less likely unseen the longer the gap: `gap_cost` for every doubling of
  1 + the gap in seconds. Of two links that move alike, the one over the shorter gap is taken.
* Signature: each tracklet's median length of every limb, uncertain by its frame-to-frame spread
  (robustly measured, shrunk towards `limb_noise` where the frames are few) over the square root of
  its frames, and never less than `limb_floor`. Per limb, the two medians' difference is weighed
  as the same limb (its uncertainty alone) against two people's limbs (that plus `limb_spread`
  twice), as a negative log likelihood ratio summed over the limbs. Some medians are simply wrong
  (a joint mistaken for another over most of a tracklet, `limb_outlier` of them): a difference far
  beyond both spreads speaks for neither, so one wrong limb cannot veto a link alone. Unlike limbs
  are evidence of someone else; alike limbs are not evidence of the same person (many people's
  limbs are alike within a centimetre or two), so a sum below 0 costs 0.
* Time: a tracklet may follow one that ends at most `overlap_frames` after it starts (a gap of
  0 or less): one body seen as two 3D people for a while (their mean positions nearly the same,
  their joints not, so no double test merges them), each of which starts a tracklet. Its motion
  is then measured in the first frame they share, and the identity keeps the earlier tracklet's
  detection in the frames both hold (identities.py). A pair that overlaps more, or where the
  later one does not outlast the earlier, is not priced: one person is not two people for long.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvest_tasks.identity.poses import limb_lengths, mean_shift
from harvest_tasks.identity.tracklets import Tracklet, end_velocity, start_velocity
from storage_schemas.configs import TrackingConfig

PRIOR_FRAMES = 3.0  # how many frames' worth the prior spread `limb_noise` weighs against a tracklet's own
MEDIAN_EFFICIENCY = np.pi / 2  # a median's variance over the mean's, for normal samples


@dataclass(frozen=True)
class Signature:
    """A tracklet's limbs: median lengths (E,) and their uncertainty (E,), NaN where never measured."""

    medians: np.ndarray
    sigmas: np.ndarray


def signature(poses: np.ndarray, edges: Sequence[tuple[int, int]], config: TrackingConfig = TrackingConfig()) -> Signature:
    """The limb signature of one tracklet's poses (L, J, 3) over the skeleton's limbs `edges`."""
    lengths = limb_lengths(poses, edges)  # (L, E)
    counts = np.isfinite(lengths).sum(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a limb the tracklet never saw: an all-NaN column
        medians = np.nanmedian(lengths, axis=0)
        spread = 1.4826 * np.nanmedian(np.abs(lengths - medians), axis=0)  # normal sd from the MAD
    spread = np.where(counts > 0, spread, 0.0)
    per_frame = np.sqrt((PRIOR_FRAMES * config.limb_noise**2 + counts * spread**2) / (PRIOR_FRAMES + counts))
    sigmas = np.sqrt(config.limb_floor**2 + MEDIAN_EFFICIENCY * per_frame**2 / np.maximum(counts, 1))
    return Signature(np.where(counts > 0, medians, np.nan), np.where(counts > 0, sigmas, np.nan))


def _log_normal(squared: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """log N(x; 0, variance) of x² = squared."""
    return -0.5 * (squared / variance + np.log(2 * np.pi * variance))


def signature_costs(first: Signature, second: Signature, config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(...) the summed per-limb cost (module doc) of two signatures of matching shapes (..., E):
    per limb, -log of how much likelier its two medians' difference is for one person than for two.
    Either way a share `limb_outlier` of the medians are wrong (a joint mistaken for another over
    most of a tracklet), off by about `limb_outlier_spread`: a difference that large speaks for
    neither."""
    squared = (first.medians - second.medians) ** 2
    measured = np.isfinite(squared)  # a limb either never saw says nothing
    squared = np.where(measured, squared, 0.0)
    same = np.where(measured, first.sigmas**2 + second.sigmas**2, 1.0)
    wrong = same + config.limb_outlier_spread**2
    outlier = np.log(config.limb_outlier) + _log_normal(squared, wrong)
    keep = np.log1p(-config.limb_outlier)
    one = np.logaddexp(keep + _log_normal(squared, same), outlier)
    two = np.logaddexp(keep + _log_normal(squared, same + 2 * config.limb_spread**2), outlier)
    return np.where(measured, two - one, 0.0).sum(-1)


def within_speed(distance: np.ndarray, seconds: np.ndarray, config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(...) bool: whether a move of `distance` world units (the mean move of the joints two poses
    share, NaN where none) over `seconds` of gap is one a person can make: at most `max_speed`,
    beyond twice `motion_sigma` of noise. False where the distance is unknown: the speed veto."""
    distance = np.asarray(distance, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(distance) & (distance <= config.max_speed * np.asarray(seconds) + 2 * config.motion_sigma)


def motion_sigma(seconds: np.ndarray, config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(...) world units: the expected miss of a predicted position across `seconds` of gap,
    `motion_sigma` growing by `motion_sigma_per_s`."""
    return config.motion_sigma + config.motion_sigma_per_s * np.asarray(seconds, dtype=np.float64)


@dataclass(frozen=True)
class LinkCosts:
    """The priced pairs of tracklets: before[k] ends before after[k] starts."""

    before: np.ndarray  # (K,) int, tracklet index
    after: np.ndarray  # (K,) int
    gaps: np.ndarray  # (K,) frames from the one's last frame to the other's first (<= 0: frames shared)
    motion: np.ndarray  # (K,)
    absence: np.ndarray  # (K,)
    signature: np.ndarray  # (K,)
    vetoed: int  # pairs refused for speed

    @property
    def total(self) -> np.ndarray:
        return self.motion + self.absence + self.signature


def link_costs(tracklets: Sequence[Tracklet], edges: Sequence[tuple[int, int]], fps: float,
               config: TrackingConfig = TrackingConfig()) -> LinkCosts:
    """The cost of every pair of tracklets (in order of their start) one of which ends before the
    other starts, or at most `overlap_frames` after, but for those the speed veto refuses; fps:
    frames per second of the session."""
    starts = np.array([t.start for t in tracklets], dtype=np.int64)
    lasts = np.array([t.last for t in tracklets], dtype=np.int64)
    before, after = np.nonzero((lasts[:, None] < starts[None, :] + config.overlap_frames)
                               & (starts[:, None] < starts[None, :]) & (lasts[:, None] < lasts[None, :]))
    gaps = starts[after] - lasts[before]
    first_poses = np.stack([t.poses[0] for t in tracklets]) if tracklets else np.zeros((0, 0, 3))
    last_poses = np.stack([t.poses[-1] for t in tracklets]) if tracklets else np.zeros((0, 0, 3))
    # The earlier tracklet's pose where the later begins: its last across a gap, the first frame
    # they share where they overlap (few pairs: the rest stay one gather).
    leaving = last_poses[before]
    for k in np.flatnonzero(gaps <= 0):
        leaving[k] = tracklets[before[k]].poses[starts[after[k]] - starts[before[k]]]
    moves = mean_shift(leaving, first_poses[after])  # (K, 3)
    seconds = np.maximum(gaps, 0) / fps
    allowed = within_speed(np.linalg.norm(moves, axis=-1), seconds, config)
    vetoed = int((~allowed).sum())
    before, after, gaps, moves, seconds = before[allowed], after[allowed], gaps[allowed], moves[allowed], seconds[allowed]
    ends = np.array([end_velocity(t.poses, config.velocity_frames) for t in tracklets]).reshape(-1, 3)
    beginnings = np.array([start_velocity(t.poses, config.velocity_frames) for t in tracklets]).reshape(-1, 3)
    velocity = (ends[before] + beginnings[after]) / 2
    carried = np.minimum(np.maximum(gaps, 0), config.velocity_horizon_s * fps)
    miss = np.linalg.norm(moves - velocity * carried[:, None], axis=-1)
    sigma = motion_sigma(seconds, config)
    signatures = [signature(t.poses, edges, config) for t in tracklets]
    medians = np.array([s.medians for s in signatures]).reshape(len(tracklets), len(edges))
    sigmas = np.array([s.sigmas for s in signatures]).reshape(len(tracklets), len(edges))
    unlike = signature_costs(Signature(medians[before], sigmas[before]), Signature(medians[after], sigmas[after]), config)
    return LinkCosts(before, after, gaps, 0.5 * (miss / sigma) ** 2, config.gap_cost * np.log2(1.0 + seconds),
                     np.maximum(unlike, 0.0), vetoed)
