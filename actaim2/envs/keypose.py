"""The action representation of ActAIM2: four key poses (initiation, reaching, grasping, manipulating).

A key pose is a world-frame position, a rotation (unit quaternion, ``w x y z``)
and a gripper state (1 = open, 0 = closed). :class:`KeyPoses` is a
``tensorclass``: it batches, indexes and moves between devices like a tensor.
Its flat form, ``[..., 4, 8]`` = position (3), quaternion (4), gripper (1), is
what torchrl envs and policies exchange under ``"action"``.

Rotations convert to matrices and to the XYZ Euler angles of ManiSkill's
``pd_ee_pose`` controller. The Euler conversion runs in float64 through SciPy,
which stays correct at the gimbal-lock case of a horizontal approach (the TCP
z-axis along +-x), where ManiSkill's own matrix-to-Euler conversion is off by
about 1.5 rad.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tensordict import tensorclass

#: Stage names, in order.
STAGES = ("initiation", "reaching", "grasping", "manipulating")
NUM_STAGES = len(STAGES)
#: Width of one flat key pose: position (3) + quaternion wxyz (4) + gripper (1).
KEYPOSE_DIM = 8
OPEN, CLOSED = 1.0, 0.0


class InvalidKeyPoseError(ValueError):
    """A key pose is NaN, has a non-unit quaternion, or lies outside the workspace."""


# --- rotation utilities (torch, any batch shape) ---------------------------------------------

def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` unit quaternions (w, x, y, z) -> ``[..., 3, 3]`` rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` rotation matrices -> ``[..., 4]`` unit quaternions (w, x, y, z), w >= 0."""
    flat = m.detach().reshape(-1, 3, 3).cpu().double().numpy()
    xyzw = Rotation.from_matrix(flat).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return torch.as_tensor(wxyz, dtype=m.dtype, device=m.device).reshape(*m.shape[:-2], 4)


def quat_to_euler_xyz(q: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` (w, x, y, z) -> ``[..., 3]`` intrinsic XYZ Euler angles, as ``pd_ee_pose`` takes them.

    Computed in float64 with SciPy, robust at gimbal lock.
    """
    flat = q.detach().reshape(-1, 4).cpu().double().numpy()
    rot = Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], 1))
    import warnings

    with warnings.catch_warnings():  # gimbal lock is handled; SciPy only warns about it
        warnings.simplefilter("ignore", UserWarning)
        eul = rot.as_euler("XYZ")
    return torch.as_tensor(eul, dtype=q.dtype, device=q.device).reshape(*q.shape[:-1], 3)


def euler_xyz_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` intrinsic XYZ Euler angles -> ``[..., 3, 3]``."""
    flat = e.detach().reshape(-1, 3).cpu().double().numpy()
    return torch.as_tensor(Rotation.from_euler("XYZ", flat).as_matrix(), dtype=e.dtype,
                           device=e.device).reshape(*e.shape[:-1], 3, 3)


def random_unit_quaternions(n: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
    """``[n, 4]`` rotations uniform on SO(3) (w, x, y, z; Shoemake's method)."""
    u = torch.rand((n, 3), generator=generator)
    a, b = torch.sqrt(1 - u[:, 0]), torch.sqrt(u[:, 0])
    t1, t2 = 2 * torch.pi * u[:, 1], 2 * torch.pi * u[:, 2]
    q = torch.stack([b * torch.cos(t2), a * torch.sin(t1), a * torch.cos(t1), b * torch.sin(t2)], -1)
    return q * torch.where(q[:, :1] < 0, -1.0, 1.0)


def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between two batches of unit quaternions."""
    dot = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.arccos(dot)


def slerp(q1: torch.Tensor, q2: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation between unit quaternions; ``t`` broadcasts against ``[..., 1]``."""
    dot = (q1 * q2).sum(-1, keepdim=True)
    q2 = torch.where(dot < 0, -q2, q2)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.arccos(dot)
    s = torch.sin(theta)
    small = s < 1e-6
    a = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / s.clamp_min(1e-12))
    b = torch.where(small, t, torch.sin(t * theta) / s.clamp_min(1e-12))
    out = a * q1 + b * q2
    return out / out.norm(dim=-1, keepdim=True)


def look_rotation(approach: torch.Tensor, finger: torch.Tensor | None = None) -> torch.Tensor:
    """Quaternion of a TCP whose z-axis points along ``approach`` and y-axis (the fingers) along ``finger``.

    ``finger`` is projected orthogonal to ``approach``; when it is None or
    parallel to it, a perpendicular direction is chosen.
    """
    z = approach / approach.norm(dim=-1, keepdim=True)
    if finger is None:
        finger = torch.zeros_like(z)
        finger[..., 2] = 1.0
    y = finger - (finger * z).sum(-1, keepdim=True) * z
    bad = y.norm(dim=-1, keepdim=True) < 1e-6
    alt = torch.zeros_like(z)
    alt[..., 1] = 1.0
    y = torch.where(bad, alt - (alt * z).sum(-1, keepdim=True) * z, y)
    y = y / y.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(y, z)
    return matrix_to_quat(torch.stack([x, y, z], -1))


# --- the key-pose record ---------------------------------------------------------------------

@tensorclass
class KeyPoses:
    """World-frame key poses with batch shape ``[..., 4]`` (one entry per stage).

    Attributes:
        position: ``[..., 4, 3]`` metres.
        quaternion: ``[..., 4, 4]`` unit quaternion (w, x, y, z).
        gripper: ``[..., 4]``, 1 = open, 0 = closed.

    Examples:
        >>> import torch
        >>> kp = KeyPoses.from_action(torch.tensor([[0.5, 0, 0.6, 1, 0, 0, 0, 1.0]] * 4))
        >>> kp.shape
        torch.Size([4])
        >>> kp.to_action().shape
        torch.Size([4, 8])
    """

    position: torch.Tensor
    quaternion: torch.Tensor
    gripper: torch.Tensor

    @classmethod
    def from_action(cls, action: torch.Tensor) -> KeyPoses:
        """From the flat ``[..., 8]`` layout (position, quaternion wxyz, gripper)."""
        if action.shape[-1] != KEYPOSE_DIM:
            raise ValueError(f"a flat key pose has {KEYPOSE_DIM} values (xyz, wxyz, gripper), got shape "
                             f"{tuple(action.shape)}")
        return cls(position=action[..., 0:3], quaternion=action[..., 3:7], gripper=action[..., 7],
                   batch_size=action.shape[:-1])

    @classmethod
    def from_sequence(cls, positions, quaternions, grippers) -> KeyPoses:
        """From per-stage lists or tensors ``[4, 3]``, ``[4, 4]``, ``[4]`` (or with batch dims)."""
        p = torch.as_tensor(np.asarray(positions, dtype=np.float32))
        q = torch.as_tensor(np.asarray(quaternions, dtype=np.float32))
        g = torch.as_tensor(np.asarray(grippers, dtype=np.float32))
        return cls(position=p, quaternion=q, gripper=g, batch_size=p.shape[:-1])

    def to_action(self) -> torch.Tensor:
        """The flat ``[..., 8]`` layout."""
        return torch.cat([self.position, self.quaternion, self.gripper[..., None]], -1)

    def rotation_matrix(self) -> torch.Tensor:
        """``[..., 3, 3]``."""
        return quat_to_matrix(self.quaternion)

    def problems(self, *, bounds: torch.Tensor | None = None, tol: float = 1e-3) -> list[list[str]]:
        """Per batch entry (flattened), the list of what is wrong; empty lists are valid."""
        n_stage = self.shape[-1] if len(self.shape) else 1
        p = self.position.reshape(-1, n_stage, 3)
        q = self.quaternion.reshape(-1, n_stage, 4)
        g = self.gripper.reshape(-1, n_stage)
        out = []
        for b in range(p.shape[0]):
            issues = []
            for s in range(n_stage):
                name = STAGES[s] if n_stage == NUM_STAGES else f"pose {s}"
                if not torch.isfinite(p[b, s]).all() or not torch.isfinite(q[b, s]).all() or not torch.isfinite(g[b, s]):
                    issues.append(f"{name}: NaN or infinite value")
                    continue
                norm = float(q[b, s].norm())
                if abs(norm - 1.0) > tol:
                    issues.append(f"{name}: quaternion norm {norm:.4f} is not 1")
                if not (0.0 <= float(g[b, s]) <= 1.0):
                    issues.append(f"{name}: gripper {float(g[b, s]):.3f} outside [0, 1]")
                if bounds is not None:
                    lo, hi = bounds[0].to(p), bounds[1].to(p)
                    if not ((p[b, s] >= lo) & (p[b, s] <= hi)).all():
                        issues.append(f"{name}: position {p[b, s].tolist()} outside the workspace "
                                      f"{lo.tolist()}..{hi.tolist()}")
            out.append(issues)
        return out

    def validate(self, *, bounds: torch.Tensor | None = None, tol: float = 1e-3) -> torch.Tensor:
        """Boolean validity per batch entry (shape: the batch shape without the stage dim)."""
        ok = torch.tensor([not p for p in self.problems(bounds=bounds, tol=tol)], dtype=torch.bool)
        return ok.reshape(self.shape[:-1]) if len(self.shape) > 1 else ok.reshape(())
