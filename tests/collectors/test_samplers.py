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


def wall_with_bar(n_wall=3000, n_bar=600, seed=0):
    """A wall (x = 0.7) and a horizontal bar handle 4 cm in front of it, along y."""
    g = torch.Generator().manual_seed(seed)
    wall = torch.rand(n_wall, 3, generator=g) * torch.tensor([0.0, 0.6, 0.6]) + torch.tensor([0.7, -0.3, 0.3])
    t = torch.rand(n_bar, generator=g) * 0.16 - 0.08
    ang = torch.rand(n_bar, generator=g) * 2 * torch.pi
    bar = torch.stack([0.66 + 0.007 * torch.cos(ang), t, 0.6 + 0.007 * torch.sin(ang)], -1)
    return torch.cat([wall, bar])


def test_handle_segments_and_antipodal_grasps_find_the_bar():
    import numpy as np

    from actaim2.collectors import AntipodalGraspProposer, handle_segments

    pts = wall_with_bar().double().numpy()
    segments, normal = handle_segments(pts)
    assert abs(abs(normal[0]) - 1) < 1e-3  # the wall's normal is +-x
    assert len(segments) == 1 and (segments[0] >= 3000).mean() > 0.95  # the bar, not the wall
    bar = pts[segments[0]]
    radial = bar - np.array([0.66, 0.0, 0.6])
    radial[:, 1] = 0
    normals = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    grasps = AntipodalGraspProposer(seed=0).propose(bar, normals, np.array([1.0, 0, 0]))
    centre, approach, finger, score = grasps[0]
    assert np.linalg.norm(centre[[0, 2]] - [0.66, 0.6]) < 0.005  # on the bar's axis
    assert abs(finger[1]) < 0.2  # the fingers close across the bar, not along it
    assert abs(approach @ finger) < 1e-6 and approach[0] > 0.9 and score > 0.5


def test_grasp_heuristic_sampler_grasps_the_bar():
    from actaim2.collectors import GraspHeuristicSampler

    pts = wall_with_bar()[None]
    td = TensorDict({keys.POINTS: pts, keys.POINT_MASK: torch.ones(pts.shape[:2], dtype=torch.bool)}, [1])
    bounds = torch.tensor([[0.3, -0.5, 0.2], [1.0, 0.5, 1.0]])
    out = GraspHeuristicSampler(bounds, seed=0)(td)
    assert bool(out[keys.SAMPLER_GRASP_FOUND].all())
    kp = KeyPoses.from_action(out[keys.ACTION])
    assert (kp.position[0, 1, [0, 2]] - torch.tensor([0.66, 0.6])).norm() < 0.01
    assert kp.rotation_matrix()[0, 0, 0, 2] < -0.9 or kp.rotation_matrix()[0, 0, 0, 2] > 0.9  # approach along x


def test_gmm_sampler_draws_equally_from_each_cluster_near_its_successes():
    from actaim2.collectors import GMMAdaptiveSampler

    g = torch.Generator().manual_seed(0)
    q = torch.tensor([1.0, 0, 0, 0])
    groups = [torch.tensor([0.5, -0.2, 0.6]), torch.tensor([0.7, 0.2, 0.8])]
    emb, acts = [], []
    for k, centre in enumerate(groups):
        for _ in range(30):
            e = torch.zeros(2, 8)
            e[:, k] = 1.0
            emb.append(e + 0.01 * torch.randn(2, 8, generator=g))
            p = centre + 0.01 * torch.randn(3, generator=g)
            a = torch.cat([p.expand(4, 3), q.expand(4, 4), torch.tensor([1.0, 1, 0, 0])[:, None]], -1)
            acts.append(a)
    sampler = GMMAdaptiveSampler(torch.tensor([[0.0, -1, 0], [1.5, 1, 1.5]]), num_clusters=2, seed=0)
    labels = sampler.fit(torch.stack(emb), torch.stack(acts))
    assert len(set(labels[:30].tolist())) == 1 and labels[0] != labels[30]  # one cluster per group
    td = sampler(TensorDict({}, [40]))
    assert td[keys.CLUSTER].bincount().tolist() == [20, 20]  # an equal number from each cluster
    kp = KeyPoses.from_action(td[keys.ACTION])
    assert bool(kp.validate().all())
    for c in (0, 1):
        pos = kp.position[td[keys.CLUSTER] == c][:, 1]
        d = torch.stack([(pos - gc).norm(dim=-1).mean() for gc in groups])
        assert d.min() < 0.05  # the cluster's samples sit on one group's successes
    with pytest.raises(RuntimeError, match="call fit"):
        GMMAdaptiveSampler(torch.zeros(2, 3))(TensorDict({}, [1]))
