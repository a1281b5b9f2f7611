"""Data collection: samplers (torchrl policies that write key poses), the success filter, collection loops."""

from .contact_graspnet import ContactGraspNetProposer
from .dataset import DatasetError, TrajectoryDataset, verify_dataset
from .iterative import CollectionConfig, IterativeCollector, dataset_stats
from .policies import UniformKeyPosePolicy, use_file_system_sharing
from .samplers import (
    AntipodalGraspProposer,
    GMMAdaptiveSampler,
    GraspHeuristicSampler,
    HandleSegment,
    MixedSampler,
    RandomSampler,
    clearance,
    handle_segments,
    reverse_move,
)
from .success import (
    ChangeMask,
    SuccessFilter,
    TaskEmbedder,
    change_size,
    group_shares,
    partwise_success,
)

__all__ = [
    "CollectionConfig",
    "DatasetError",
    "IterativeCollector",
    "TrajectoryDataset",
    "dataset_stats",
    "verify_dataset",
    "AntipodalGraspProposer",
    "ChangeMask",
    "ContactGraspNetProposer",
    "GMMAdaptiveSampler",
    "GraspHeuristicSampler",
    "HandleSegment",
    "MixedSampler",
    "RandomSampler",
    "SuccessFilter",
    "TaskEmbedder",
    "UniformKeyPosePolicy",
    "clearance",
    "handle_segments",
    "partwise_success",
    "change_size",
    "group_shares",
    "reverse_move",
    "use_file_system_sharing",
]
