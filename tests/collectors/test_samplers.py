"""Samplers write valid key poses from the observation alone."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from actaim2 import keys
from actaim2.collectors import RandomSampler, clearance
from actaim2.envs import FusedPointCloud, KeyPoses


def plane_cloud(batch=2, n=2000, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(batch, n, 3, generator=g)
    p[..., 0] = 0.6  # a wall at x = 0.6
    p[..., 1] = p[..., 1] - 0.5
    return TensorDict({keys.POINTS: p, keys.POINT_MASK: torch.ones(batch, n, dtype=torch.bool)}, [batch])


def test_random_sampler_on_a_wall():
    bounds = torch.tensor([[0.2, -0.5, 0.0], [1.0, 0.5, 1.0]])
    td = RandomSampler(bounds, seed=0)(plane_cloud())
    kp = KeyPoses.from_action(td[keys.ACTION])
    assert kp.shape == (2, 4)
    assert bool(kp.validate(bounds=bounds).all())
    assert torch.allclose(kp.position[:, 1, 0], torch.full((2,), 0.6))  # p1 on the observed surface
    assert torch.equal(kp.position[:, 1], kp.position[:, 2])
    assert kp.gripper.tolist() == [[1.0, 1.0, 0.0, 0.0]] * 2
    cloud = plane_cloud()[keys.POINTS]
    for s in (0, 3):  # p0 and p2 stay clear of the geometry
        assert (clearance(kp.position[:, s:s + 1], cloud) >= 0.02).all()
    approach = kp.rotation_matrix()[:, 0, :, 2]
    assert torch.allclose(kp.position[:, 1] - kp.position[:, 0], 0.1 * approach, atol=1e-5)


def test_random_sampler_needs_a_point_cloud():
    with pytest.raises(KeyError, match="add a FusedPointCloud transform"):
        RandomSampler(torch.zeros(2, 3))(TensorDict({}, [1]))
    with pytest.raises(ValueError, match="validation-only"):
        from actaim2.keys import assert_no_validation_keys

        assert_no_validation_keys([keys.GT_QPOS], owner="RandomSampler")


@pytest.mark.slow
def test_random_sampler_drives_the_keypose_env():
    from actaim2.envs import KeyPoseEnv

    base = KeyPoseEnv("storage_furniture:0", camera_width=64, camera_height=64, num_cameras=3)
    wb = base.base_env.workspace_bounds(margin=0.05)
    env = TransformedEnv(base, FusedPointCloud(num_points=2048, bounds=base.base_env.workspace_bounds(margin=0.0)))
    try:
        sampler = RandomSampler(wb, seed=0)
        td = sampler(env.reset())
        out = env.step(td)["next"]
        assert bool(out[keys.PRIMITIVE, "valid"].all())
        p1 = td[keys.ACTION][0, 1, :3]
        assert clearance(p1[None, None], td[keys.POINTS][:1]).item() < 1e-3  # on the observed cloud
    finally:
        env.close()
