"""Stage configurations. Each stage's config is hashed into its cache key, so a field added here
changes the key of that stage and of everything downstream of it."""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from storage_schemas.errors import HarvestError


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def digest(self) -> str:
        """Content hash of the config: part of every cache key of the stage."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


class HeatmapConfig(StageConfig):
    model: str = "blazepose-full"
    batch_size: int = Field(16, ge=1)
    crop_margin: float = Field(0.25, ge=0.0, le=2.0)
    noise_floor: float = Field(
        1e-4, ge=0.0, lt=1.0,
        description="scores below are stored as 0: below the fusion floor (exp(-9) = 1.2e-4) they change nothing, "
        "and zeros compress (demo heatmaps: 6.9x with zstd against 2.4x)",
    )


class CubeConfig(StageConfig):
    """Where each person's voxel cube goes: one subject's from robust triangulation of its heatmap
    peaks (no ground truth), each of several people's around its triangulated joints."""

    peak_threshold: float = Field(0.2, ge=0.0, le=1.0, description="peaks below this score are ignored")
    ransac_threshold_px: float = Field(4.0, gt=0, description="inlier threshold in heatmap pixels")
    min_joints: int = Field(6, ge=2, description="frames with fewer triangulated joints borrow their neighbours' cube")
    # World units are metres for these defaults. One person's cube: past 10 m (5 m of margin) its
    # voxels are coarser than the limbs themselves (16 cm at the default 64 voxels), so PS has
    # nothing left to resolve; a bigger value is a unit mistake (millimetres), not a setting.
    margin: float = Field(0.25, ge=0, le=5.0, description="added on every side of the body's bounding box, world units")
    min_side: float = Field(1.0, gt=0, le=10.0, description="smallest cube side, world units")
    max_jump: float = Field(0.3, gt=0, description="largest plausible centre move between frames, world units")
    smoothing_frames: int = Field(5, ge=1, description="odd window of the running median over cube centres")
    # Each of several people: a cube of this side centred on the person's triangulated joints.
    person_side: float = Field(2.2, gt=0, le=10, description="world units: a standing person with the arms up")

    @field_validator("smoothing_frames")
    @classmethod
    def _odd(cls, value: int) -> int:
        # The median window is centred on its frame: an even one would take one more neighbour on
        # one side (the running median reads value // 2 frames either way, so 4 acts as 5).
        if value % 2 == 0:
            raise ValueError(f"must be odd (a window centred on its frame), got {value}")
        return value


class FusionConfig(StageConfig):
    grid_size: int = Field(64, ge=4, le=256)
    log_floor: float = Field(-9.0, le=0.0, description="floor of each view's log-likelihood: one missing view cannot zero the truth")
    prune_threshold: float = Field(
        1e-6, ge=0, lt=1,
        description="fine voxels are evaluated only near cells where the coarse PS marginal reaches this share of its peak; 0 evaluates all",
    )
    # 4 meets the same bound (docs/method.md, Fast exact inference) but evaluates about three times
    # the fine voxels, which costs more than its cheaper coarse pass saves: 2 stays the default.
    coarse_stride: int = Field(
        2, ge=2, le=8,
        description="voxels per cell side of the coarse pass; a grid_size it does not divide evaluates every voxel",
    )
    # The coarse pass decides only which cells reach prune_threshold of a marginal's peak, so its
    # messages need not cover the whole grid: windowed messages (harvest_tasks/ps/sparse.py) kept
    # the same cells as whole-grid ones on every frame measured, the coarse pass in 0.65x the time
    # (docs/measurements.md, Fusion and PS).
    coarse_message_tolerance: float = Field(
        1e-4, ge=0, lt=1,
        description="coarse pass: sup-norm error allowed on each message, relative to its max (both coarse "
        "settings 0: whole-grid messages)",
    )
    coarse_unary_threshold: float = Field(
        1e-7, ge=0, lt=1, description="coarse pass: unary values below this share of the maximum are not carried",
    )


class LimbConfig(StageConfig):
    min_confident_frames: int = Field(5, ge=1)
    refine_passes: int = Field(1, ge=0, description="PS passes whose confident means re-estimate the limb lengths")
    # Each refinement frame is a PS solve beside the PS stage's own; 16 instead of 48 costs 0.0-0.3 mm
    # of MPJPE on the synthetic walks (docs/method.md, Limb lengths).
    refine_frames: int = Field(16, ge=1, le=1000, description="evenly spaced frames of each refinement pass")


class PSConfig(StageConfig):
    # A tolerance on the limb length, one voxel in the paper. Past 16 voxels (a quarter of the
    # default grid) the shell of every limb is a ball over most of the cube, so it no longer
    # constrains the pose, and its (2 (L + eps) + 1)^3 kernel outgrows the grid it runs on.
    eps_voxels: float = Field(1.0, gt=0, le=16.0, description="shell half-width of the limb-length prior, in voxels")
    method: Literal["sparse", "fft", "direct"] = "sparse"
    unary_threshold: float = Field(1e-7, ge=0, lt=1, description="sparse method: unary values below this share of the maximum are not carried")
    message_tolerance: float = Field(1e-2, ge=0, description="sparse method: sup-norm error allowed on each message, relative to its max")
    window: int = Field(16, ge=2, le=64, description="side of the stored marginal window, voxels")
    batch_frames: int = Field(
        1, ge=1, le=4096,
        description="frames of one person solved together, every voxel and whole-grid messages (exact dense "
        "inference; needs method = \"fft\" and fusion.prune_threshold = 0): the GPU path. 1: frame by frame",
    )
    # Time as evidence (harvest_tasks/fusion/temporal_prior.py): each joint's unary is multiplied by
    # epsilon + (1 - epsilon) N(prediction, sigma), the prediction taken from the person's own
    # triangulated path in the frames around (harvest_tasks/identity/path_prediction.py).
    temporal_epsilon: float = Field(1.0, gt=0, le=1, description="floor of the temporal prior: far from its "
                                    "prediction a joint's evidence keeps this share of its weight; 1: no prior")
    temporal_sigma: float = Field(0.1, gt=0, le=2.0, description="world units: the spread of the temporal prior")
    temporal_frames: int = Field(3, ge=1, le=30, description="frames on each side of a frame whose triangulated "
                                 "joints predict its joints")


def exact_dense(fusion: FusionConfig, ps: PSConfig, batch_frames: int | None = None) -> tuple[FusionConfig, PSConfig]:
    """The settings of exact dense inference, every voxel and whole-grid FFT messages: `fusion`
    without pruning and `ps` with method "fft"; with `batch_frames`, that many frames of a person
    solved together (the GPU path, which needs these settings)."""
    return (fusion.model_copy(update={"prune_threshold": 0.0}),
            ps.model_copy(update={"method": "fft", "batch_frames": batch_frames or ps.batch_frames}))


class SelectionConfig(StageConfig):
    rule: Literal["covariance_det", "heatmap_max", "all"] = "covariance_det"
    fraction: float = Field(0.7, gt=0, le=1)
    soft_band: float = Field(
        0.005, ge=0, le=10,
        description="half-width of the soft cut of `selection_weight` around the selected fraction's threshold: "
        "natural-log units of det(cov) for covariance_det (0.005: a determinant 0.5 % above the threshold's "
        "weighs 0, 0.5 % below it 1: near the paper's cut, yet continuous), heatmap score units for heatmap_max; "
        "a hard rank cut flips the joints "
        "nearest it under any noise, the weights move by at most the noise / (2 soft_band); 0: the hard rule, "
        "weight 1 for the selected joints and 0 for every other",
    )


class AssociationConfig(StageConfig):
    """Cross-view association of per-view 2D people into 3D people (harvest_tasks/multiperson/
    association.py). Distances are in world units (the defaults assume metres)."""

    min_confidence: float = Field(0.1, ge=0, le=1, description="a 2D joint scored below this is missing")
    support_distance: float = Field(0.15, gt=0, description="median joint distance under which a 2D person fits a 3D one")
    inlier_distance: float = Field(0.08, gt=0, description="RANSAC threshold of the final triangulation, per joint")
    min_common_joints: int = Field(4, ge=1, description="joints a 2D person must share with a 3D one to be compared")
    min_joints: int = Field(6, ge=2, description="triangulated joints a 3D person needs to be kept")
    max_limb_length: float = Field(0.75, gt=0, description="no limb of a human body is longer")
    max_extent: float = Field(2.5, gt=0, description="no two joints of one body are further apart")
    duplicate_distance: float = Field(0.2, ge=0, description="a person closer than this to one already found is its double")
    # A joint no two views agree on is put on the ray of the view most confident of it, at the depth
    # of a triangulated neighbour in the skeleton: an ear seen in profile, a wrist behind the body.
    complete_from_one_view: bool = True


class TrackingConfig(StageConfig):
    """Identities over the whole session (harvest_tasks/identity/): confident tracklets frame to
    frame, then one exact linking of them over the session, `persons = N` its capacity. A person
    out of view for any number of frames can come back as who they were."""

    gate_distance: float = Field(0.5, gt=0, description="world units: mean joint distance to its prediction beyond "
                                                          "which a detection cannot continue a tracklet")
    ambiguity_margin: float = Field(0.3, gt=0, description="world units: a tracklet ends, rather than guess, where "
                                                           "a second detection or tracklet is within this of its best match")
    confirm_frames: int = Field(5, ge=1, description="frames an identity must cover (or every frame of a shorter "
                                                     "session): a birth seen less is tentative and left out, a ghost")
    birth_cost: float = Field(6.0, gt=0, description="the cost of a new identity: a link across a gap is made where it "
                                                     "costs less (the link costs: motion, absence and signature below)")
    max_speed: float = Field(3.0, gt=0, description="world units per second: no link across a gap moves a person "
                                                    "faster (beyond twice motion_sigma of noise)")
    motion_sigma: float = Field(0.1, gt=0, description="world units: the expected miss of a link's predicted position "
                                                       "across a gap of one frame")
    motion_sigma_per_s: float = Field(0.5, ge=0, description="world units per second of gap: how fast that miss grows")
    gap_cost: float = Field(1.0, ge=0, description="the cost of a link for each doubling of 1 + its gap in seconds: "
                                                   "a person is less likely unseen for longer")
    overlap_frames: int = Field(1, ge=0, le=5, description="frames a tracklet may share with the one before it "
                                "in an identity: one body seen as two 3D people, each starting a tracklet, "
                                "the identity keeps the earlier one's detection there")
    velocity_frames: int = Field(5, ge=1, description="frames a tracklet's end velocity is measured over")
    velocity_horizon_s: float = Field(0.5, ge=0, description="seconds: a prediction carries the end velocity at most "
                                                             "this long (people stop and turn)")
    limb_noise: float = Field(0.03, gt=0, description="world units: a triangulated limb length's spread from frame to "
                                                      "frame, where a tracklet has too few frames to measure it")
    limb_floor: float = Field(0.01, gt=0, description="world units: the least uncertainty of a tracklet's median limb "
                                                      "length (poses and views bias it)")
    limb_spread: float = Field(0.03, gt=0, description="world units: how much one person's limb length differs from "
                                                       "another's (standard deviation over people)")
    limb_outlier: float = Field(0.1, gt=0, lt=1, description="share of a tracklet's median limb lengths that are "
                                                              "wrong (a joint mistaken for another over most of it)")
    limb_outlier_spread: float = Field(0.1, gt=0, description="world units: how far off such a wrong median is")
    double_distance: float = Field(0.1, gt=0, description="world units: a joint this close to another person's same "
                                                          "joint is the same point")
    double_fraction: float = Field(0.6, gt=0, le=1, description="of the joints two people of a frame share: that many "
                                                                "the same point, and they are one person seen twice")
    double_min_joints: int = Field(4, ge=1, description="joints two people must share to be told a double")
    assumed_fps: float = Field(30.0, gt=0, description="frames per second where the session gives none")


class PersonPSConfig(StageConfig):
    """One person's PS inputs from its own 2D keypoints (harvest_tasks/multiperson/person_ps.py)."""

    heatmap_size: int = Field(64, ge=8, le=256, description="heatmap pixels per side of a person's crop")
    heatmap_sigma: float = Field(1.5, gt=0, description="heatmap pixels: about 2 % of the crop, a 2D detector's spread")
    crop_margin: float = Field(0.25, ge=0, le=2, description="of the 2D joints' extent, on each side")


# Generic adult limb lengths (metres, joint centres), widened to cover small and tall adults and
# the spread of 2D detectors' joint placement; limbs named by their joint names without side.
HUMAN_LIMB_RANGES: dict[str, tuple[float, float]] = {
    "hip-hip": (0.10, 0.45),
    "hip-knee": (0.25, 0.60),
    "knee-ankle": (0.25, 0.60),
    "hip-shoulder": (0.30, 0.75),
    "shoulder-elbow": (0.18, 0.45),
    "elbow-wrist": (0.15, 0.40),
    "shoulder-nose": (0.10, 0.45),
    "nose-eye": (0.01, 0.12),
    "eye-ear": (0.02, 0.18),
}


class BottomUpConfig(StageConfig):
    """Grouping full-frame bottom-up heatmaps into people (harvest_tasks/multiperson/bottom_up.py).
    Distances are in world units (the defaults assume metres) unless they say heatmap cells."""

    min_score: float = Field(0.1, ge=0, le=1, description="a heatmap peak below this is no candidate")
    nms_radius: int = Field(1, ge=1, description="heatmap cells: a candidate is the maximum of its (2r+1)^2 window")
    max_candidates: int = Field(16, ge=1, description="the best candidates of a joint in a view kept: bounds the "
                                "matching's time on a map of noise")
    match_distance: float = Field(0.08, gt=0, description="a candidate within this of a 3D joint (at the joint's "
                                  "depth) sees it; as the association's inlier_distance (1 px at 5 m, focal 400: 1.25 cm)")
    limb_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=lambda: dict(HUMAN_LIMB_RANGES),
        description="'a-b' (joint names without left_/right_) -> shortest and longest plausible limb")
    default_limb_range: tuple[float, float] = Field((0.0, 0.75), description="a limb limb_ranges does not name")
    limb_tolerance: float = Field(0.08, ge=0, description="a 3D joint's error: limb ranges widen by this at each end")
    min_joints: int = Field(4, ge=1, description="3D joints an assembled person needs to be kept")
    max_people: int = Field(32, ge=1, description="most people per frame (those with the most joints): bounds K")
    min_view_joints: int = Field(1, ge=1, description="joints a person needs in a view to be a 2D person there")
    mask_radius: float = Field(4.0, gt=0, description="heatmap cells around a person's own joint its masked map keeps")
    # On: on the synthetic scenes it finds joints the grouping missed (PCK at 10 cm up 1.4-2.1
    # points) and leaves the joints found without it where they were (docs/method.md, Several people).
    unowned_evidence: bool = Field(True, description="a joint the grouping found for a person in no view keeps, in "
                                   "every view, the cells of the person's box there that no other person's same "
                                   "joint owns, for its PS to find")
    # People found in 3D (harvest_tasks/multiperson/assembly.py). "tree" is the default: on Shelf and
    # on the synthetic scenes the torso-first assembly did not beat it (docs/measurements.md).
    assembly: Literal["tree", "torso"] = Field("tree", description="how the 3D joint candidates become people: "
                                               "along the skeleton tree from its root, or torso first, following "
                                               "the previous frame")
    # The torso-first assembly's settings: sizes of the body, not of a scene.
    body_width: float = Field(0.5, gt=0, description="a person's torso joint moves less than half this between frames")
    continuity_sigma: float = Field(0.1, gt=0, description="how far a joint moves between frames, about")
    continuity_bonus: float = Field(1.0, ge=0, description="what a candidate where the person's joint was in the "
                                    "previous frame adds to its support (one view's confident peak)")
    limb_cost: float = Field(100.0, ge=0, description="per square metre a limb is off the middle of its range, "
                             "in summed heatmap scores: prefers a body's usual proportions to a mix of two bodies")

    @field_validator("limb_ranges")
    @classmethod
    def _ranges_ordered(cls, ranges: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        for name, (low, high) in ranges.items():
            if not 0 <= low < high:
                raise ValueError(f"limb_ranges {name!r}: needs 0 <= shortest < longest, got ({low}, {high})")
        return ranges


class PersonsConfig(StageConfig):
    """Finding every person: bottom-up heatmaps grouped into 2D people, association, tracking,
    per-person PS inputs."""

    bottom_up: BottomUpConfig = BottomUpConfig()
    association: AssociationConfig = AssociationConfig()
    tracking: TrackingConfig = TrackingConfig()
    person_heatmaps: PersonPSConfig = PersonPSConfig()


class PipelineConfig(StageConfig):
    """Everything `harvest run` needs; a `--config FILE` TOML overrides any field."""

    chunk_frames: int = Field(16, ge=1)
    heatmaps: HeatmapConfig = HeatmapConfig()
    persons: PersonsConfig = PersonsConfig()
    cube: CubeConfig = CubeConfig()
    fusion: FusionConfig = FusionConfig()
    limbs: LimbConfig = LimbConfig()
    ps: PSConfig = PSConfig()
    selection: SelectionConfig = SelectionConfig()

    @model_validator(mode="after")
    def _batches_are_dense(self) -> "PipelineConfig":
        if self.ps.batch_frames > 1 and (self.ps.method != "fft" or self.fusion.prune_threshold != 0):
            raise ValueError("ps.batch_frames > 1 solves frames together by exact dense inference: it needs "
                             "ps.method = \"fft\" and fusion.prune_threshold = 0")
        return self


def load_config(path: str | Path | None) -> PipelineConfig:
    """Read a pipeline config TOML; a bad field raises HarvestError naming it."""
    if path is None:
        return PipelineConfig()
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise HarvestError(f"config {path} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise HarvestError(f"config {path} is not valid TOML: {err}") from None
    except UnicodeDecodeError as err:  # TOML is UTF-8 text: a binary file fails before parsing
        raise HarvestError(f"config {path} is not valid TOML: not UTF-8 text (byte {err.start} is "
                           f"0x{err.object[err.start]:02x})") from None
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise HarvestError(f"config {path}: field {where}: {first['msg']}") from None
