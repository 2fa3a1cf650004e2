"""BOP format: dataset reader and writer, results CSV, detections JSON, symmetries (``docs/bop.md``)."""

from eprogdr.bop.dataset import (
    BopDataset,
    load_depth,
    load_image_size,
    load_mask,
    load_rgb,
    read_test_targets,
)
from eprogdr.bop.detections import Detection, read_detections_json, write_detections_json
from eprogdr.bop.images import (
    read_depth,
    read_image_size,
    read_mask,
    read_rgb,
    write_depth,
    write_mask,
    write_rgb,
)
from eprogdr.bop.json_io import read_json, write_bop_json
from eprogdr.bop.models import (
    compute_diameter,
    models_info_entry,
    read_models,
    read_models_info,
    read_user_mesh,
    resample_for_evaluation,
    write_models,
)
from eprogdr.bop.records import Camera, GTInfo, GTInstance, ImageRecord, ObjectModel, Scene, TestTarget
from eprogdr.bop.results import PoseEstimate, read_results_csv, write_results_csv
from eprogdr.bop.scene_files import read_scene_camera, read_scene_gt, read_scene_gt_info
from eprogdr.bop.symmetry import continuous_steps, symmetry_transforms
from eprogdr.bop.writer import (
    compute_test_targets,
    depth_path,
    mask_path,
    rgb_path,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_test_targets,
)

__all__ = [
    "BopDataset",
    "Camera",
    "Detection",
    "GTInfo",
    "GTInstance",
    "ImageRecord",
    "ObjectModel",
    "PoseEstimate",
    "Scene",
    "TestTarget",
    "compute_diameter",
    "compute_test_targets",
    "continuous_steps",
    "depth_path",
    "load_depth",
    "load_image_size",
    "load_mask",
    "load_rgb",
    "mask_path",
    "models_info_entry",
    "read_depth",
    "read_detections_json",
    "read_image_size",
    "read_json",
    "read_mask",
    "read_models",
    "read_models_info",
    "read_results_csv",
    "read_rgb",
    "read_scene_camera",
    "read_scene_gt",
    "read_scene_gt_info",
    "read_test_targets",
    "read_user_mesh",
    "resample_for_evaluation",
    "rgb_path",
    "symmetry_transforms",
    "write_bop_json",
    "write_depth",
    "write_detections_json",
    "write_mask",
    "write_models",
    "write_results_csv",
    "write_rgb",
    "write_scene_camera",
    "write_scene_gt",
    "write_scene_gt_info",
    "write_test_targets",
]
