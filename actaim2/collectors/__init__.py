"""Data collection: samplers (torchrl policies that write key poses) and collection loops."""

from .policies import UniformKeyPosePolicy, random_unit_quaternions, use_file_system_sharing
from .samplers import RandomSampler, clearance
from .success import SuccessFilter, TaskEmbedder

__all__ = ["RandomSampler", "SuccessFilter", "TaskEmbedder", "UniformKeyPosePolicy", "clearance",
           "random_unit_quaternions", "use_file_system_sharing"]
