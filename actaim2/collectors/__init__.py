"""Data collection: samplers (torchrl policies that write key poses) and collection loops."""

from .policies import UniformKeyPosePolicy, random_unit_quaternions, use_file_system_sharing
from .samplers import (
           AntipodalGraspProposer,
           GraspHeuristicSampler,
           RandomSampler,
           clearance,
           handle_segments,
)
from .success import SuccessFilter, TaskEmbedder

__all__ = ["AntipodalGraspProposer", "GraspHeuristicSampler", "handle_segments", "RandomSampler", "SuccessFilter", "TaskEmbedder", "UniformKeyPosePolicy", "clearance",
           "random_unit_quaternions", "use_file_system_sharing"]
