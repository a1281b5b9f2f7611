"""Data collection: samplers (torchrl policies that write key poses) and collection loops."""

from .policies import UniformKeyPosePolicy, random_unit_quaternions, use_file_system_sharing

__all__ = ["UniformKeyPosePolicy", "random_unit_quaternions", "use_file_system_sharing"]
