"""Data collection: samplers (torchrl policies that write key poses), the success filter, collection loops."""

from .policies import UniformKeyPosePolicy, random_unit_quaternions, use_file_system_sharing
from .samplers import (
    AntipodalGraspProposer,
    GMMAdaptiveSampler,
    GraspHeuristicSampler,
    RandomSampler,
    clearance,
    handle_segments,
)
from .success import SuccessFilter, TaskEmbedder

__all__ = [
    "AntipodalGraspProposer",
    "GMMAdaptiveSampler",
    "GraspHeuristicSampler",
    "RandomSampler",
    "SuccessFilter",
    "TaskEmbedder",
    "UniformKeyPosePolicy",
    "clearance",
    "handle_segments",
    "random_unit_quaternions",
    "use_file_system_sharing",
]
