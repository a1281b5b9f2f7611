"""Scripted interactions built from an object's known geometry: for tests and evaluation data only.

These read the asset's kinematics and handle metadata (which a procedural
object records and a real PartNet-Mobility asset does not), so they are
privileged: samplers, filters and models never use them. They exist to show
that the primitive can open and close things, and to give the success filter's
evaluation both outcomes in good numbers.
"""

from __future__ import annotations

import numpy as np
import torch

from .keypose import CLOSED, OPEN, KeyPoses, look_rotation
from .objects import ArticulatedObjectAsset
from .task import Placement


def _rotate_about(point: np.ndarray, pivot: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    from .objects.loader import _axis_angle

    return pivot + _axis_angle(axis, angle) @ (point - pivot)


def joint_frame(asset: ArticulatedObjectAsset, joint_name: str, qpos: dict[str, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pivot and unit axis (object frame) of a joint at ``qpos``, and its JointInfo."""
    joint = next((j for j in asset.joints if j.name == joint_name), None)
    if joint is None:
        raise KeyError(f"{asset.name} has no movable joint {joint_name!r}; it has {[j.name for j in asset.joints]}")
    pose = asset.link_poses(qpos)[joint.child]
    return pose[:3, 3].copy(), pose[:3, :3] @ np.asarray(joint.axis), joint


def scripted_keyposes(asset: ArticulatedObjectAsset, placement: Placement, joint_name: str, direction: int, *,
                      mode: str = "grasp", amount: float = 0.5, approach_offset: float = 0.1,
                      qpos: dict[str, float] | None = None, handle_index: int = 0) -> KeyPoses:
    """Key poses that move ``joint_name`` by ``amount`` of its range in ``direction`` (+1 / -1).

    ``mode="grasp"`` approaches the handle along its approach direction, closes
    the gripper on it and pulls (or pushes) along the part's motion;
    ``mode="push"`` closes the gripper in free space and pushes the handle point
    along the motion, for parts that move away from the gripper.

    Returns key poses of batch shape ``[4]`` in the world frame.
    """
    if direction not in (1, -1):
        raise ValueError("direction must be +1 or -1")
    qpos = qpos or asset.middle_qpos()
    handles = [h for h in asset.handles if h["joint"] == joint_name]
    if not handles:
        raise KeyError(f"{asset.name}: no known handle on joint {joint_name!r}")
    handle = handles[handle_index % len(handles)]
    pivot, axis, joint = joint_frame(asset, joint_name, qpos)
    link_pose = asset.link_poses(qpos)[handle["link"]]
    c = link_pose[:3, :3] @ np.asarray(handle["grasp"]) + link_pose[:3, 3]
    delta = direction * amount * joint.range
    # the handle point after the move (the moving link turns or slides rigidly about/along the joint)
    if joint.type == "prismatic":
        target = c + axis * delta
    else:
        target = _rotate_about(c, pivot, axis, delta)
    offset = np.asarray(placement.position)
    c_w, target_w = c + offset, target + offset
    move = target_w - c_w
    if np.linalg.norm(move) < 1e-3:
        raise ValueError(f"{asset.name}: the handle of {joint_name!r} lies on the joint axis; a straight "
                         "move cannot turn it")
    m = move / np.linalg.norm(move)
    if mode == "grasp":
        approach = link_pose[:3, :3] @ np.asarray(handle.get("approach", [1.0, 0.0, 0.0]))
        bar = handle.get("bar_axis")
        finger = np.cross(approach, link_pose[:3, :3] @ np.asarray(bar)) if bar is not None else None
        p0 = c_w - approach * approach_offset
        p1 = c_w
        p2 = target_w
    elif mode == "push":
        approach = m
        finger = None
        p0 = c_w - m * approach_offset
        p1 = c_w - m * 0.02
        p2 = c_w + m * (np.linalg.norm(move) * 1.15 + 0.01)
    else:
        raise ValueError("mode must be 'grasp' or 'push'")
    q = look_rotation(torch.as_tensor(approach, dtype=torch.float32),
                      None if finger is None else torch.as_tensor(finger, dtype=torch.float32))
    pos = np.stack([p0, p1, p1, p2]).astype(np.float32)
    grip = [OPEN, OPEN, CLOSED, CLOSED]
    return KeyPoses.from_sequence(pos, q.expand(4, 4).numpy(), grip)


def interaction_catalog(asset: ArticulatedObjectAsset, placement: Placement | None = None) -> list[dict]:
    """Every scripted interaction worth trying on ``asset``: per joint, both directions.

    Levers, knobs, rockers, toggles and buttons are pushed, doors are pushed
    closed, the others are grasped and pulled or pushed. Interactions that a
    straight move cannot perform (a knob turned about its own axis) are left
    out. Returns dicts of ``scripted_keyposes`` keyword arguments.
    """
    from .task import place_object

    placement = placement or place_object(asset)
    out = []
    for j in asset.joints:
        if not any(h["joint"] == j.name for h in asset.handles):
            continue
        for direction in (1, -1):
            kinds = {h.get("kind") for h in asset.handles if h["joint"] == j.name}
            pushy = kinds & {"lever", "knob", "rocker", "toggle", "button"} or j.semantic in ("door",) and direction < 0
            spec = dict(joint_name=j.name, direction=direction, mode="push" if pushy else "grasp")
            try:
                scripted_keyposes(asset, placement, **spec)
            except ValueError:
                continue
            out.append(spec)
    return out
