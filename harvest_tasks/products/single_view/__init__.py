"""The single-view 3D ConvNet (docs/method.md, Single-view network), trained from scratch on
harvested annotations only: one hourglass + a fully connected layer regressing x, y (crop pixels)
and z (camera-frame depth relative to the mid-hip root) for every joint, L2 loss on the selected
joints.

    from harvest_tasks.products.single_view import train3d, load_single_view
    figures = train3d([session_dir], store, "single-view.pt", SingleViewConfig(epochs=10))
    joints = load_single_view("single-view.pt").predict(crop_rgb_128)   # (J, 3), SingleViewConfig.input_size
"""

from harvest_tasks.products.single_view.data import (
    SingleViewSet,
    camera_targets,
    latest_round,
    root_indices,
    single_view_samples,
)
from harvest_tasks.products.single_view.model import SingleView3D, default_target_statistics
from harvest_tasks.products.single_view.pipeline import heldout_mask, train3d
from harvest_tasks.products.single_view.predict import parse_roi, predict_image_file
from harvest_tasks.products.single_view.train import (
    SingleViewConfig,
    SingleViewPredictor,
    evaluate_single_view,
    load_single_view,
    make_batch,
    masked_l2_loss,
    mean_pose,
    mean_pose_errors,
    save_single_view,
    target_statistics,
    train_single_view,
)

__all__ = [
    "SingleView3D", "SingleViewConfig", "SingleViewPredictor", "SingleViewSet", "camera_targets", "default_target_statistics",
    "evaluate_single_view", "heldout_mask", "latest_round", "load_single_view", "make_batch", "masked_l2_loss", "mean_pose",
    "mean_pose_errors", "parse_roi", "predict_image_file", "root_indices", "save_single_view", "single_view_samples",
    "target_statistics", "train3d", "train_single_view",
]
