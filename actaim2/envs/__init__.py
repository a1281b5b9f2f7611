"""Simulation: articulated objects, the ManiSkill3 task and the torchrl env wrapper.

Importing this package registers ``ActAIM2-Articulated-v1`` with ManiSkill.
"""

from .objects import (
    CATEGORIES,
    ArticulatedObjectAsset,
    JointInfo,
    ObjectAssetError,
    list_procedural,
    load_partnet_mobility,
    procedural_object,
    resolve_object,
)
from .task import ENV_ID, HOME_QPOS, ActAIM2ArticulatedEnv, camera_poses, place_object

__all__ = [
    "CATEGORIES",
    "ENV_ID",
    "HOME_QPOS",
    "ActAIM2ArticulatedEnv",
    "ArticulatedObjectAsset",
    "JointInfo",
    "ObjectAssetError",
    "camera_poses",
    "list_procedural",
    "load_partnet_mobility",
    "place_object",
    "procedural_object",
    "resolve_object",
]

from .maniskill_env import ManiSkillEnv, stack_cameras  # noqa: E402

__all__ += ["ManiSkillEnv", "stack_cameras"]

from .geometry import OrthoViews, backproject_depth, fuse_point_cloud  # noqa: E402
from .transforms import FusedPointCloud, ObservationViews, OrthographicViews, RandomViewShift  # noqa: E402

__all__ += ["FusedPointCloud", "ObservationViews", "OrthoViews", "OrthographicViews", "RandomViewShift",
            "backproject_depth", "fuse_point_cloud"]

from .keypose import STAGES, InvalidKeyPoseError, KeyPoses  # noqa: E402
from .keypose_env import KeyPoseEnv  # noqa: E402
from .primitive import KeyPosePrimitive, PrimitiveConfig  # noqa: E402

__all__ += ["STAGES", "InvalidKeyPoseError", "KeyPoseEnv", "KeyPosePrimitive", "KeyPoses", "PrimitiveConfig"]
