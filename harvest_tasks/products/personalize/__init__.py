"""Personalisation (docs/method.md, Personalisation): fine-tune the 2D model on its own harvested
annotations, then harvest again with it.

    from harvest_tasks.products.personalize import PersonalizeConfig, personalize_round, next_round_config

    result = personalize_round(session, store, config, round_index=0, pconfig=PersonalizeConfig(arm="ps-sel"))
    harvest_session(session_path, store, next_round_config(config, result.model_spec), round_index=1)

Pieces: `targets` (projected annotations -> Gaussian heatmaps, the four ablation arms), `crops`
(the model's crops rebuilt from the stored ROIs), `augment` (rotation, scale, flip with joint swap),
`finetune` (MSE weighted by each joint's selection weight, RMSprop), `rounds` (hold-out split, versioned cached checkpoints),
`evaluate` (held-out leave-one-camera-out 2D error, reprojection error, camera agreement and
limb-length stability).
"""

from harvest_tasks.products.personalize.augment import augment_sample, augmentation_affine
from harvest_tasks.products.personalize.config import ARMS, PersonalizeConfig
from harvest_tasks.products.personalize.crops import read_context_crops
from harvest_tasks.products.personalize.evaluate import (
    camera_agreement_errors,
    heldout_figures,
    limb_stability_pct,
    loco_errors,
    reprojection_errors,
)
from harvest_tasks.products.personalize.finetune import TrainingSet, fine_tune, masked_heatmap_loss, training_step
from harvest_tasks.products.personalize.rounds import (
    PERSONALIZE_VERSION,
    PersonalizeResult,
    check_personalizable,
    models_dir,
    next_round_config,
    personalize_round,
    spec_with_checkpoint,
    split_frames,
)
from harvest_tasks.products.personalize.targets import (
    ViewAnnotations,
    gaussian_heatmaps,
    project_to_heatmaps,
    training_selection,
    training_weights,
    view_annotations,
)

__all__ = [
    "ARMS", "PERSONALIZE_VERSION", "PersonalizeConfig", "PersonalizeResult", "TrainingSet", "ViewAnnotations",
    "augment_sample", "augmentation_affine", "camera_agreement_errors", "check_personalizable",
    "fine_tune", "gaussian_heatmaps", "heldout_figures", "limb_stability_pct", "loco_errors", "masked_heatmap_loss",
    "models_dir", "next_round_config", "personalize_round", "project_to_heatmaps", "read_context_crops",
    "reprojection_errors", "spec_with_checkpoint", "split_frames", "training_selection", "training_step",
    "training_weights", "view_annotations",
]
