"""Training of AE-GDN: the data pipeline from a labelled dataset to batches, and the training loop.

``data`` turns any :class:`~aegdn_core.datasets.GraspDataset` into network inputs and per-pixel
targets through the same crop and :func:`~aegdn_core.preprocess.prepare_input` as live inference,
and reads our simulator's output (:class:`SyntheticDataset`); ``trainer`` holds
:class:`TrainConfig` and :func:`train`.
"""

from aegdn_core.training.data import (
    DATASET_CARD_NAME,
    DATASET_KINDS,
    SPLIT_KINDS,
    DatasetKind,
    GraspTrainingData,
    SplitKind,
    SyntheticDataset,
    TrainingBatch,
    TrainingItem,
    collate,
    open_dataset,
    split_indices,
    write_dataset_card,
    write_jacquard_view,
)
from aegdn_core.training.trainer import PRECISIONS, Precision, TrainConfig, TrainResult, resolve_device, train

__all__ = [
    "DATASET_CARD_NAME",
    "DATASET_KINDS",
    "PRECISIONS",
    "SPLIT_KINDS",
    "DatasetKind",
    "GraspTrainingData",
    "Precision",
    "SplitKind",
    "SyntheticDataset",
    "TrainConfig",
    "TrainResult",
    "TrainingBatch",
    "TrainingItem",
    "collate",
    "open_dataset",
    "resolve_device",
    "split_indices",
    "train",
    "write_dataset_card",
    "write_jacquard_view",
]
