"""The key-pose action representation (no simulator)."""

import math

import pytest
import torch

from actaim2.envs.keypose import (
    KeyPoses,
    euler_xyz_to_matrix,
    look_rotation,
    matrix_to_quat,
    quat_angle,
    quat_to_euler_xyz,
    quat_to_matrix,
    random_unit_quaternions,
    slerp,
)


def test_flat_round_trip_and_rotation_matrix():
    act = torch.randn(3, 4, 8)
    act[..., 3:7] = random_unit_quaternions(12).reshape(3, 4, 4)
    act[..., 7] = torch.tensor([1.0, 1.0, 0.0, 0.0])
    kp = KeyPoses.from_action(act)
    assert kp.shape == (3, 4)
    assert torch.equal(kp.to_action(), act)
    R = kp.rotation_matrix()
    assert R.shape == (3, 4, 3, 3)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(3, 4, 3, 3), atol=1e-5)
    assert kp[1].shape == (4,)  # indexes like a tensor


def test_quaternion_matrix_round_trip():
    q = random_unit_quaternions(200, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-5)


def test_euler_is_right_at_the_horizontal_gimbal_lock():
    # TCP z-axis along +x (a horizontal approach) and along -x: pitch = +-90 deg, the singular case
    for approach in ([1.0, 0, 0], [-1.0, 0, 0], [0.7071, 0, 0.7071]):
        for finger in ([0, 0, 1.0], [0, 1.0, 0]):
            q = look_rotation(torch.tensor(approach), torch.tensor(finger))
            e = quat_to_euler_xyz(q.double())
            R = euler_xyz_to_matrix(e)
            assert torch.allclose(R, quat_to_matrix(q.double()), atol=1e-6), (approach, finger)
            assert torch.allclose(R[:, 2], torch.tensor(approach).double() / torch.tensor(approach).norm(), atol=1e-4)


def test_slerp_and_angle():
    a = torch.tensor([1.0, 0, 0, 0])
    b = matrix_to_quat(euler_xyz_to_matrix(torch.tensor([0.0, 0.0, 1.0])))
    mid = slerp(a, b, torch.tensor([0.5]))
    assert math.isclose(float(quat_angle(a, mid)), 0.5, abs_tol=1e-5)
    assert math.isclose(float(quat_angle(a, b)), 1.0, abs_tol=1e-5)


def good():
    q = torch.tensor([1.0, 0, 0, 0])
    return KeyPoses.from_sequence([[0.5, 0, 0.6]] * 4, [q.tolist()] * 4, [1, 1, 0, 0])


def test_invalid_key_poses_are_rejected_with_a_reason():
    bounds = torch.tensor([[0.0, -0.5, 0.0], [1.0, 0.5, 1.0]])
    kp = good()
    assert kp.problems(bounds=bounds) == [[]] and bool(kp.validate(bounds=bounds))
    nan = good()
    nan.position[2, 0] = float("nan")
    assert nan.problems(bounds=bounds) == [["grasping: NaN or infinite value"]]
    bad_q = good()
    bad_q.quaternion[1] = torch.tensor([1.0, 1.0, 0, 0])
    assert bad_q.problems() == [["reaching: quaternion norm 1.4142 is not 1"]]
    outside = good()
    outside.position[3] = torch.tensor([2.0, 0.0, 0.5])
    (problem,), = outside.problems(bounds=bounds)
    assert problem.startswith("manipulating: position") and "outside the workspace" in problem
    grip = good()
    grip.gripper[0] = 2.0
    assert not bool(grip.validate())
    with pytest.raises(ValueError, match="a flat key pose has 8 values"):
        KeyPoses.from_action(torch.zeros(4, 7))
