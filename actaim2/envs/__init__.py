"""Simulation: articulated objects, the ManiSkill3 task and the torchrl env wrapper.

The objects, the key poses, the point-cloud geometry and the observation transforms import with torch
alone. The names that need SAPIEN and ManiSkill (the task, the env wrappers, the key-pose primitive) load
on first use (PEP 562); loading the task (:mod:`actaim2.envs.task`, which ``ENV_ID``, ``KeyPoseEnv`` and
``ManiSkillEnv`` do) registers ``ActAIM2-Articulated-v1`` with ManiSkill.
"""

import importlib

from .geometry import OrthoViews, backproject_depth, fuse_point_cloud
from .keypose import STAGES, InvalidKeyPoseError, KeyPoses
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
from .transforms import FusedPointCloud, ObservationViews, OrthographicViews, RandomViewShift

#: the names that load SAPIEN / ManiSkill, and the module of each
_SIMULATOR = {
    **dict.fromkeys(["ENV_ID", "HOME_QPOS", "ActAIM2ArticulatedEnv", "camera_poses", "place_object"], "task"),
    **dict.fromkeys(["ManiSkillEnv", "stack_cameras"], "maniskill_env"),
    "KeyPoseEnv": "keypose_env",
    **dict.fromkeys(["KeyPosePrimitive", "PrimitiveConfig"], "primitive"),
}

__all__ = [
    "CATEGORIES", "ArticulatedObjectAsset", "FusedPointCloud", "InvalidKeyPoseError", "JointInfo",
    "KeyPoses", "ObjectAssetError", "ObservationViews", "OrthoViews", "OrthographicViews",
    "RandomViewShift", "STAGES", "backproject_depth", "fuse_point_cloud", "list_procedural",
    "load_partnet_mobility", "procedural_object", "resolve_object", *_SIMULATOR
]


def __getattr__(name: str):
    if name not in _SIMULATOR:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_SIMULATOR[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
