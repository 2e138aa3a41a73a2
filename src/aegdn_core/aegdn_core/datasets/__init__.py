"""Dataset readers (Cornell, Jacquard), train/test splits and training augmentation.

Every reader returns :class:`GraspSample` records and satisfies the :class:`GraspDataset`
protocol; splits work on indices into such a dataset; augmentation maps a sample to a new one.
"""

from aegdn_core.datasets.augment import DEFAULT_ZOOM_RANGE, random_rotate_zoom, rotate_zoom
from aegdn_core.datasets.cornell import (
    CORNELL_CAMERA_DISTANCE_M,
    CORNELL_INTRINSICS,
    CornellDataset,
    read_cornell_rectangles,
)
from aegdn_core.datasets.jacquard import (
    JACQUARD_INTRINSICS,
    JacquardDataset,
    JacquardDepth,
    grades_path,
    read_grasp_grades,
    read_jacquard_grasps,
    write_grasp_grades,
    write_jacquard_grasps,
)
from aegdn_core.datasets.sample import GraspDataset, GraspSample, read_depth_tiff, read_rgb_image
from aegdn_core.datasets.splits import DEFAULT_TEST_FRACTION, Split, image_wise_split, object_wise_split

__all__ = [
    "CORNELL_CAMERA_DISTANCE_M",
    "CORNELL_INTRINSICS",
    "DEFAULT_TEST_FRACTION",
    "DEFAULT_ZOOM_RANGE",
    "JACQUARD_INTRINSICS",
    "CornellDataset",
    "GraspDataset",
    "GraspSample",
    "JacquardDataset",
    "JacquardDepth",
    "Split",
    "grades_path",
    "image_wise_split",
    "object_wise_split",
    "random_rotate_zoom",
    "read_cornell_rectangles",
    "read_depth_tiff",
    "read_grasp_grades",
    "read_jacquard_grasps",
    "read_rgb_image",
    "rotate_zoom",
    "write_grasp_grades",
    "write_jacquard_grasps",
]
