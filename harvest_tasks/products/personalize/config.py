"""Personalisation settings (docs/method.md, Personalisation) as one pydantic model, hashed into
the checkpoint key."""

from __future__ import annotations

import hashlib
import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from harvest_tasks.heatmaps.models.blazepose import BLAZEPOSE_VARIANTS

PAPER_LEARNING_RATE = 2.5e-4
# The paper's 2.5e-4 is for its stacked hourglass, trained with RMSprop at that rate. The converted
# BlazePose-Full is far more sensitive: one RMSprop step at 2.5e-5 (PyTorch's RMSprop starts its
# square average at zero, so the first steps are ~10x the rate) already collapses every heatmap to
# zero on the demo session, while 2.5e-6 lowers the loss steadily. Every variant of BLAZEPOSE_VARIANTS
# gets full's rate: lite and heavy are the same family (same input and outputs, other sizes), their
# rate not measured on its own.
MODEL_LEARNING_RATES = dict.fromkeys(BLAZEPOSE_VARIANTS, 2.5e-6)

Arm = Literal["ps-sel", "ps", "hm-sel", "hm"]
ARMS: tuple[str, ...] = ("ps-sel", "ps", "hm-sel", "hm")


class PersonalizeConfig(BaseModel):
    """How round k's annotations fine-tune the 2D model that produced them.

    Arms (the paper's ablation): ``ps-sel`` the selected PS joints projected into every view (the
    paper's method); ``ps`` every PS joint projected; ``hm`` each view's own heatmap maxima, all
    joints; ``hm-sel`` heatmap maxima, per joint type the top ``hm_fraction`` by heatmap value.

    Hold-out: the round's frames are cut into blocks of ``block_frames``; every ``holdout_every``-th
    block (counting from ``holdout_offset``) is held out, never fine-tuned on, and is where the
    rounds are compared; ``ps-sel``'s selection is ranked over the fine-tune frames alone.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: Arm = "ps-sel"
    epochs: int = Field(4, ge=1)
    batch_size: int = Field(4, ge=1)
    learning_rate: float | None = Field(
        None, gt=0, description="RMSprop learning rate; None: the model's (see `learning_rate_for`)")
    sigma: float = Field(1.0, gt=0, description="target Gaussian std, heatmap pixels")
    rotation_deg: float = Field(30.0, ge=0, le=180)
    scale: float = Field(0.25, ge=0, lt=1)
    flip: bool = True
    hm_fraction: float = Field(0.7, gt=0, le=1, description="hm-sel: share of heatmap maxima kept per joint type")
    min_annotations: int = Field(50, ge=1, description="fewer selected view-joints than this: refuse to fine-tune")
    block_frames: int = Field(20, ge=1)
    holdout_every: int = Field(2, ge=2, description="every n-th block is held out (2: alternate blocks)")
    holdout_offset: int = Field(1, ge=0, description="index of the first held-out block")
    context: float = Field(2.0, ge=1, le=4, description="side of the stored context around each crop, in crop sides")
    max_train_frames: int | None = Field(None, ge=1, description="subsample fine-tune frames evenly to at most this")
    seed: int = 0

    def learning_rate_for(self, model_spec: str) -> float:
        """The configured rate, else the model's default (`MODEL_LEARNING_RATES`), else the paper's."""
        if self.learning_rate is not None:
            return self.learning_rate
        return MODEL_LEARNING_RATES.get(model_spec.strip().partition("@")[0], PAPER_LEARNING_RATE)

    def digest(self) -> str:
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
