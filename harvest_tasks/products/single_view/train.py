"""Training the single-view 3D ConvNet from scratch on harvested annotations (L2 loss, each joint's
term weighted by its selection weight), checkpoints, and prediction on one crop or one image."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from harvest_tasks.device import default_device
from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.crops import crop_roi
from harvest_tasks.products.personalize.augment import augment_sample, augmentation_affine, draw_augmentation
from harvest_tasks.products.single_view.data import SingleViewSet
from harvest_tasks.products.single_view.model import SingleView3D

__all__ = ["SingleViewConfig", "SingleViewPredictor", "masked_l2_loss", "make_batch", "mean_pose", "target_statistics",
           "train_single_view", "evaluate_single_view", "mean_pose_errors", "save_single_view", "load_single_view"]

CHECKPOINT_FORMAT = "harvest-single-view-3d/2"
# /1: outputs x / S - 0.5, y / S - 0.5, z / depth_scale, no mean pose; its weights mean nothing under /2
OLD_FORMATS = ("harvest-single-view-3d/1",)


class SingleViewConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    epochs: int = Field(40, ge=1)
    batch_size: int = Field(8, ge=1)
    learning_rate: float = Field(2.5e-4, gt=0, description="RMSprop (the paper's fine-tuning rate), decayed to zero on a cosine")
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    weight_decay: float = Field(0.0, ge=0)
    channels: int = Field(64, ge=8)
    depth: int = Field(4, ge=1, le=5)
    input_size: int = Field(128, ge=32, multiple_of=32,
                            description="the network's input side: the round's crops (256 for BlazePose) are "
                                        "resampled to it, and x, y are pixels of this crop")
    rotation_deg: float = Field(30.0, ge=0, le=180)
    scale: float = Field(0.25, ge=0, lt=1)
    flip: bool = True
    block_frames: int = Field(20, ge=1, description="hold-out split: blocks of frames ...")
    holdout_every: int = Field(2, ge=2, description="... every n-th block held out (0 blocks: none)")
    holdout: bool = True
    seed: int = 0


def masked_l2_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Squared L2 distance of normalised (x, y, z) (B, J, 3), each joint's term times its weight
    (B, J) in [0, 1] (its selection weight; a bool mask weighs 0 or 1), over the weights' sum."""
    per_joint = (pred - target).pow(2).sum(-1)
    weight = weight.to(per_joint.dtype)
    return (per_joint * weight).sum() / weight.sum().clamp_min(1.0)


def to_input_pixels(xy: np.ndarray, crop_size: int, input_size: int) -> np.ndarray:
    """Pixel indices of a `crop_size` crop -> those of the same crop resampled to `input_size`."""
    k = input_size / crop_size
    return (np.asarray(xy, np.float64) + 0.5) * k - 0.5


def make_batch(data: SingleViewSet, indices: Sequence[int], rng: np.random.Generator | None, config: SingleViewConfig,
               flip_permutation: Sequence[int], output_size: int | None = None) -> tuple[torch.Tensor, np.ndarray, torch.Tensor]:
    """x (B, 3, s, s), xyz (B, J, 3) crop pixels of the s-side input + relative depth, weight (B, J)
    float32 (0 for a joint the augmentation moved outside the input); augmented when rng. s =
    `output_size` (default the data's crop size): the augmented crop is resampled to it (area
    filter when shrinking)."""
    crop = data.input_size
    s = int(output_size or crop)
    images, xyzs, weights = [], [], []
    for i in indices:
        angle, scale, flip = draw_augmentation(rng, config.rotation_deg, config.scale, config.flip)
        affine = augmentation_affine(crop, angle, scale, flip)
        image, xy, weight = augment_sample(data.contexts[i], crop, data.xyz[i, :, :2], data.weight[i], affine, flip,
                                           flip_permutation)
        if s != crop:
            image = cv2.resize(image, (s, s), interpolation=cv2.INTER_AREA if s < crop else cv2.INTER_LINEAR)
            xy = to_input_pixels(xy, crop, s)
        z = data.xyz[i, :, 2][np.asarray(flip_permutation)] if flip else data.xyz[i, :, 2]
        # a zoomed crop shows the same body: depth in world units does not change with image scale
        weight = np.where((xy >= -0.5).all(-1) & (xy <= s - 0.5).all(-1), weight, 0).astype(np.float32)
        images.append(image)
        xyzs.append(np.concatenate([xy, z[:, None]], axis=-1))
        weights.append(weight)
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)
    return x, np.stack(xyzs), torch.from_numpy(np.stack(weights))


def mean_pose(data: SingleViewSet) -> np.ndarray:
    """(J, 3) mean target of every joint over the views, weighted by its selection weight (x, y
    pixels of the data's crops, z world units); a joint of weight 0 everywhere sits at the crop
    centre at the root's depth."""
    m = data.weight[..., None].astype(np.float64)
    count = m.sum(0)
    centre = (data.input_size - 1) / 2.0
    fallback = np.array([centre, centre, 0.0])
    return np.where(count > 0, (data.xyz * m).sum(0) / np.maximum(count, 1.0), fallback)


def target_statistics(data: SingleViewSet, input_size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The training set's mean pose (J, 3) and the std (3,) of x, y, z about it (the joints of weight
    > 0 pooled, each weighted by its selection weight), x, y in pixels of the `input_size` input
    (default the data's crops)."""
    s = int(input_size or data.input_size)
    mean = mean_pose(data)
    scaled = data.xyz.copy()
    scaled[..., :2] = to_input_pixels(scaled[..., :2], data.input_size, s)
    mean[:, :2] = to_input_pixels(mean[:, :2], data.input_size, s)
    residual, weight = (scaled - mean)[data.mask], data.weight[data.mask].astype(np.float64)
    fallback = np.array([s / 4.0, s / 4.0, 0.25])
    if len(residual) < 2:
        return mean, fallback
    std = np.sqrt((weight[:, None] * residual ** 2).sum(0) / weight.sum())
    # a coordinate that never varies (a degenerate set) keeps a neutral scale rather than dividing by ~0
    std = np.where(std > 1e-3 * fallback, std, fallback)
    return mean, std


def train_single_view(data: SingleViewSet, config: SingleViewConfig | None = None, flip_permutation: Sequence[int] | None = None,
                      device: torch.device | str | None = None,
                      progress: Callable[[str, int, int], None] | None = None) -> tuple[SingleView3D, dict]:
    """Train a SingleView3D from scratch on `data`; returns it (eval mode, on `device`) and figures.

    The targets are normalised by the training set's mean pose and per-coordinate std (kept in the
    model), the fully connected layer starts at zero (the network starts at the mean pose), RMSprop
    at `learning_rate` decayed on a cosine to zero over the run."""
    config = config or SingleViewConfig()
    if len(data) == 0:
        raise HarvestError("no training views with selected joints: nothing to train the single-view network on")
    device = default_device(device)
    perm = tuple(flip_permutation) if flip_permutation is not None else tuple(range(len(data.joint_names)))
    torch.manual_seed(config.seed)
    mean, std = target_statistics(data, config.input_size)
    model = SingleView3D(len(data.joint_names), config.channels, config.depth, config.input_size, mean, std).to(device)
    optimizer = torch.optim.RMSprop(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    # a last batch of one is dropped: batch norm needs two samples
    steps = max(1, len(data) // config.batch_size + (len(data) % config.batch_size >= 2))
    total_steps = steps * config.epochs
    schedule = (lambda t: 0.5 * (1.0 + math.cos(math.pi * t / total_steps))) if config.lr_schedule == "cosine" \
        else (lambda t: 1.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    losses = []
    started = time.perf_counter()
    model.train()
    done = 0
    for epoch in range(config.epochs):
        order = rng.permutation(len(data))
        total, count = 0.0, 0
        for step in range(steps):
            idx = order[step * config.batch_size:(step + 1) * config.batch_size]
            if len(idx) < 2:
                if len(data) >= 2:
                    continue
                idx = np.array([0, 0])  # one view: a batch of two copies (different augmentations)
            x, xyz, weight = make_batch(data, idx, rng, config, perm, config.input_size)
            optimizer.zero_grad(set_to_none=True)
            loss = masked_l2_loss(model(x.to(device)), model.encode(xyz), weight.to(device))
            loss.backward()
            optimizer.step()
            scheduler.step()
            done += 1
            total += float(loss.detach())
            count += 1
            if progress is not None:
                progress(f"train3d epoch {epoch + 1}/{config.epochs}", step + 1, steps)
        losses.append(total / max(count, 1))
    model.eval()
    return model, {"epoch_losses": [round(v, 6) for v in losses], "views": len(data), "steps": done,
                   "seconds": round(time.perf_counter() - started, 2)}


def _errors(pred: np.ndarray, xyz: np.ndarray, mask: np.ndarray, views: int) -> dict:
    xy = np.linalg.norm(pred[..., :2] - xyz[..., :2], axis=-1)[mask]
    z = np.abs(pred[..., 2] - xyz[..., 2])[mask]
    if len(xy) == 0:
        return {"views": views, "joints": 0}
    return {"views": views, "joints": int(len(xy)), "xy_px_mean": round(float(xy.mean()), 3),
            "xy_px_median": round(float(np.median(xy)), 3), "z_abs_mean": round(float(z.mean()), 5),
            "z_abs_median": round(float(np.median(z)), 5)}


@torch.no_grad()
def evaluate_single_view(model: SingleView3D, data: SingleViewSet, batch_size: int = 16) -> dict:
    """Errors on `data` (no augmentation) against its harvested targets, on its scored joints (the
    selection's cut, SingleViewSet.scored): 2D error in pixels of the data's crops (the round's, 256
    for BlazePose, whatever the network's input size) and absolute relative-depth error in world
    units."""
    if len(data) == 0:
        return {"views": 0}
    device = next(model.parameters()).device
    preds = []
    cfg = SingleViewConfig()
    identity = range(len(data.joint_names))
    for start in range(0, len(data), batch_size):
        idx = list(range(start, min(start + batch_size, len(data))))
        x, _, _ = make_batch(data, idx, None, cfg, identity, model.input_size)
        pred = model.decode(model(x.to(device))).cpu().numpy().astype(np.float64)
        pred[..., :2] = to_input_pixels(pred[..., :2], model.input_size, data.input_size)
        preds.append(pred)
    return _errors(np.concatenate(preds), data.xyz, data.scored, len(data))


def mean_pose_errors(train: SingleViewSet, test: SingleViewSet) -> dict:
    """The baseline the network must beat: the training set's mean pose predicted for every view of
    `test`, same measures as `evaluate_single_view`."""
    if len(test) == 0:
        return {"views": 0}
    pred = np.broadcast_to(mean_pose(train), test.xyz.shape)
    return _errors(pred, test.xyz, test.scored, len(test))


def save_single_view(model: SingleView3D, path: str | Path, joint_names: Sequence[str], meta: dict | None = None) -> Path:
    """A weights-only checkpoint: {"format", "hyperparameters", "joint_names", "meta", "state_dict"}."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "hyperparameters": model.hyperparameters(),
                "joint_names": list(joint_names), "meta": dict(meta or {}),
                "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}}, tmp)
    tmp.replace(path)
    return path


class SingleViewPredictor:
    """A trained single-view network: `predict(crop)` -> (J, 3) x, y crop pixels, z relative depth."""

    def __init__(self, model: SingleView3D, joint_names: Sequence[str], meta: dict | None = None):
        self.model = model.eval()
        self.joint_names = tuple(joint_names)
        self.meta = dict(meta or {})

    @property
    def input_size(self) -> int:
        return self.model.input_size

    @torch.no_grad()
    def predict(self, image_crop: np.ndarray | torch.Tensor) -> np.ndarray:
        """(S, S, 3) uint8 RGB crop (or float (3, S, S) / (B, 3, S, S) in [0, 1]) -> (J, 3) or (B, J, 3)."""
        x = image_crop
        single = False
        if isinstance(x, np.ndarray):
            if x.ndim == 3 and x.shape[-1] == 3:
                x = x[None]
            if x.ndim == 4 and x.shape[-1] == 3:
                x = torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2)
                x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            else:
                x = torch.from_numpy(np.ascontiguousarray(x))
        if x.dim() == 3:
            x = x[None]
            single = True
        elif isinstance(image_crop, np.ndarray) and image_crop.ndim == 3:
            single = True
        device = next(self.model.parameters()).device
        out = self.model.decode(self.model(x.to(device, torch.float32))).cpu().numpy()
        return out[0] if single else out

    def predict_image(self, image_rgb: np.ndarray, roi) -> np.ndarray:
        """A person in a whole image: the crop of `roi` (a `Roi`, upright body); returns (J, 3) with
        x, y in image pixels and z relative depth."""
        crop = crop_roi(image_rgb, roi, self.input_size)
        xyz = self.predict(crop)
        m = roi.crop_to_image_matrix(self.input_size)
        xy = xyz[:, :2] @ m[:, :2].T + m[:, 2]
        return np.concatenate([xy, xyz[:, 2:]], axis=-1)


def load_single_view(path: str | Path, device: torch.device | str | None = None) -> SingleViewPredictor:
    """Read a checkpoint written by `save_single_view` (weights_only); one-line ValueError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise HarvestError(f"single-view model {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling errors come in many types
        raise HarvestError(f"{path} is not a single-view model checkpoint: {str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__}") from None
    if isinstance(data, dict) and data.get("format") in OLD_FORMATS:
        raise HarvestError(f"{path} is a single-view checkpoint of an older format ({data['format']}, outputs not "
                         f"normalised by the mean pose); retrain it with `harvest train3d`")
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise HarvestError(f"{path} is not a single-view model checkpoint (format {CHECKPOINT_FORMAT}); "
                         "`harvest train3d` writes them")
    try:
        model = SingleView3D(**data["hyperparameters"])
    except (KeyError, TypeError, ValueError) as err:
        raise HarvestError(f"{path}: bad single-view hyperparameters: {str(err).splitlines()[0][:200] if str(err) else type(err).__name__}") from None
    try:
        model.load_state_dict(data["state_dict"], strict=True)
    except (KeyError, RuntimeError) as err:
        raise HarvestError(f"{path}: weights do not fit the single-view network: {str(err).splitlines()[0][:200]}") from None
    return SingleViewPredictor(model.to(default_device(device)), data.get("joint_names", []), data.get("meta"))
