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
from .objects.loader import _axis_angle
from .task import Placement, place_object


def _rotate_about(point: np.ndarray, pivot: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    return pivot + _axis_angle(axis, angle) @ (point - pivot)


def joint_frame(asset: ArticulatedObjectAsset, joint_name: str, qpos: dict[str, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pivot and unit axis (object frame) of a joint at ``qpos``, and its JointInfo."""
    joint = next((j for j in asset.joints if j.name == joint_name), None)
    if joint is None:
        raise KeyError(f"{asset.name} has no movable joint {joint_name!r}; it has {[j.name for j in asset.joints]}")
    pose = asset.link_poses(qpos)[joint.child]
    return pose[:3, 3].copy(), pose[:3, :3] @ np.asarray(joint.axis), joint


def _handle_frame(asset: ArticulatedObjectAsset, joint_name: str, qpos: dict[str, float] | None,
                  handle_index: int):
    """A joint's handle at ``qpos`` (default: the middle): (handle, link pose, grasp point, surface normal,
    joint frame), in the object frame; the surface normal points into the part, as the handle is approached."""
    qpos = qpos or asset.middle_qpos()
    handles = [h for h in asset.handles if h["joint"] == joint_name]
    if not handles:
        raise KeyError(f"{asset.name}: no known handle on joint {joint_name!r}")
    handle = handles[handle_index % len(handles)]
    frame = joint_frame(asset, joint_name, qpos)
    pose = asset.link_poses(qpos)[handle["link"]]
    c = pose[:3, :3] @ np.asarray(handle["grasp"]) + pose[:3, 3]
    surface = pose[:3, :3] @ np.asarray(handle.get("approach", [1.0, 0.0, 0.0]))
    return handle, pose, c, surface, frame


def scripted_keyposes(asset: ArticulatedObjectAsset, placement: Placement, joint_name: str, direction: int, *,
                      mode: str = "grasp", amount: float = 0.5, approach_offset: float = 0.1,
                      qpos: dict[str, float] | None = None, handle_index: int = 0,
                      contact_scale: float = 1.0) -> KeyPoses:
    """Key poses that move ``joint_name`` by ``amount`` of its range in ``direction`` (+1 / -1).

    ``mode="grasp"`` approaches the handle along its approach direction, closes
    the gripper on it and pulls (or pushes) along the part's motion;
    ``mode="push"`` closes the gripper in free space and pushes the handle point
    along the motion, for parts that move away from the gripper. A push on a
    rocker whose handle point would come out of its surface presses the
    rocker's other half instead; ``contact_scale`` < 1 pushes a hinged part
    nearer its axis than its handle (a door panel within the arm's reach).

    Returns key poses of batch shape ``[4]`` in the world frame.
    """
    if direction not in (1, -1):
        raise ValueError("direction must be +1 or -1")
    handle, link_pose, c, surface, (pivot, axis, joint) = _handle_frame(asset, joint_name, qpos, handle_index)
    delta = direction * amount * joint.range
    if mode == "push" and joint.type != "prismatic":
        foot = pivot + axis * float((c - pivot) @ axis)  # the handle point's foot on the joint axis
        r_n = surface * float((c - foot) @ surface)  # its depth off the axis, along the surface normal
        r_t = c - foot - r_n  # its lever arm across the surface
        if handle.get("kind") == "rocker" and float(surface @ np.cross(axis, r_t)) * delta < 0:
            r_t = -r_t  # this half would come out of the surface: press the other half
        c = foot + r_n + contact_scale * r_t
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
        approach = surface
        bar = handle.get("bar_axis")
        finger = np.cross(approach, link_pose[:3, :3] @ np.asarray(bar)) if bar is not None else None
        p0 = c_w - approach * approach_offset
        p1 = c_w
        p2 = target_w
    elif mode == "push":
        # push into the surface where the move goes into it (a reachable orientation), else along the move
        approach = surface if float(surface @ m) > 0.5 else m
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


def _moves_into_surface(asset: ArticulatedObjectAsset, joint_name: str, direction: int) -> bool:
    """Whether moving ``joint_name`` in ``direction`` carries its handle point into the handle's surface."""
    _, _, c, surface, (pivot, axis, joint) = _handle_frame(asset, joint_name, None, 0)
    velocity = axis if joint.type == "prismatic" else np.cross(axis, c - pivot)
    return float(surface @ velocity) * direction > 0


def interaction_catalog(asset: ArticulatedObjectAsset, placement: Placement | None = None) -> list[dict]:
    """Every scripted interaction worth trying on ``asset``: per joint, both directions.

    A door or drawer is pushed where the move carries its handle into its
    surface (closing a drawer, a door that swings away) and otherwise grasped by
    its handle (bar, round or knob pull) and pulled; a door with a lever handle
    is pushed on its panel, nearer the hinge, and never pulled by the lever.
    Levers, knobs, rockers, toggles and buttons on other parts are pushed, and a
    button is never pulled out. Interactions that a straight move cannot perform
    (a knob turned about its own axis) are left out. Returns dicts of
    ``scripted_keyposes`` keyword arguments.
    """
    placement = placement or place_object(asset)
    out = []
    for j in asset.joints:
        kinds = {h.get("kind") for h in asset.handles if h["joint"] == j.name}
        if not kinds:
            continue
        for direction in (1, -1):
            spec = dict(joint_name=j.name, direction=direction)
            if j.semantic in ("door", "drawer"):
                push = _moves_into_surface(asset, j.name, direction)
                if not push and "lever" in kinds:
                    continue
                spec["mode"] = "push" if push else "grasp"
                if push and "lever" in kinds and j.type != "prismatic":
                    spec["contact_scale"] = 0.35
            elif "button" in kinds and direction < 0:
                continue
            else:
                spec["mode"] = "push" if kinds & {"lever", "knob", "rocker", "toggle", "button"} else "grasp"
            try:
                scripted_keyposes(asset, placement, **spec)
            except ValueError:
                continue
            out.append(spec)
    return out
