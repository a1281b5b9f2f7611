"""The ManiSkill task ActAIM2-Articulated-v1 (CPU simulation, tiny scenes)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import actaim2.envs.task  # noqa: F401  (registers the task)
from actaim2.envs import CATEGORIES, ENV_ID, list_procedural, place_object, procedural_object

pytestmark = pytest.mark.slow


def make(obj, **kw):
    kw.setdefault("obs_mode", "state")
    kw.setdefault("render_backend", "none")
    return gym.make(ENV_ID, object=obj, **kw)


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_every_instance_loads_steps_and_starts_half_open(category):
    for cat, idx in list_procedural([category]):
        env = make(f"{cat}:{idx}")
        try:
            env.reset(seed=0)
            base = env.unwrapped
            gt = base.ground_truth()
            lo, hi = gt["object_qlimits"][0, :, 0], gt["object_qlimits"][0, :, 1]
            assert torch.allclose(gt["object_qpos"][0], 0.5 * (lo + hi), atol=1e-4), f"{cat}:{idx}"
            assert len(base.assets[0].joints) == gt["object_qpos"].shape[-1]
            zero = torch.zeros(1, *base.single_action_space.shape)
            for _ in range(30):
                env.step(zero)
            # nothing moves the object by itself (gravity, the robot's home pose)
            assert base.joint_change_fraction().max() < 0.02, f"{cat}:{idx} drifts"
        finally:
            env.close()


def _drive(env, joint_index, target, steps=150):
    obj = env.unwrapped.object
    joint = obj.active_joints[joint_index]
    joint.set_drive_properties(stiffness=2000.0, damping=50.0, force_limit=500.0)
    joint.set_drive_target(torch.tensor([target], dtype=torch.float32))
    for _ in range(steps):
        env.unwrapped.scene.step()


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_first_instance_joints_move_through_physics(category):
    """Each movable joint, driven by a PD joint drive (a force, not a qpos write), moves both ways."""
    env = make(f"{category}:0")
    try:
        env.reset(seed=0)
        base = env.unwrapped
        limits = base.object.get_qlimits()[0]
        for k in range(limits.shape[0]):
            lo, hi = limits[k].tolist()
            start = float(base.object.qpos[0, k])
            _drive(env, k, hi)
            up = float(base.object.qpos[0, k])
            _drive(env, k, lo)
            down = float(base.object.qpos[0, k])
            rng = hi - lo
            assert up - start > 0.3 * rng, f"{category}:0 joint {k}: {start:.3f} -> {up:.3f} (range {rng:.3f})"
            assert up - down > 0.6 * rng, f"{category}:0 joint {k}: {up:.3f} -> {down:.3f}"
    finally:
        env.close()


def test_objects_are_in_reach_and_clear_of_the_home_pose():
    for cat, idx in list_procedural():
        asset = procedural_object(cat, idx)
        p = place_object(asset)
        # the closest part of the half-open object stands clear of the tucked hand (x ~ 0.26 m)
        assert p.bounds[0, 0] >= 0.4
        poses = asset.link_poses(asset.middle_qpos())
        for h in asset.handles:
            world = poses[h["link"]][:3, :3] @ np.asarray(h["grasp"]) + poses[h["link"]][:3, 3] + np.asarray(p.position)
            assert np.linalg.norm(world - np.array([0, 0, 0.333])) < 1.05, f"{cat}:{idx} handle out of reach"


def test_ground_truth_is_not_in_the_policy_observation():
    env = make("table:1", obs_mode="state_dict")
    try:
        obs, info = env.reset(seed=0)
        flat = str(obs.keys()) + str(obs.get("extra", {}).keys())
        assert "object_qpos" not in flat and "qlimits" not in flat
        assert "moved" in info and "max_joint_change" in info
    finally:
        env.close()


def test_robot_hidden_capture_removes_the_robot():
    env = make("storage_furniture:0", obs_mode="rgbd", render_backend="cpu", camera_width=64,
               camera_height=64, num_cameras=3)
    try:
        env.reset(seed=0)
        base = env.unwrapped
        shown = base.capture_sensors(hide_robot=False)["sensor_data"]
        hidden = base.capture_sensors(hide_robot=True)["sensor_data"]
        again = base.capture_sensors(hide_robot=False)["sensor_data"]
        diffs = [(shown[c]["rgb"].int() - hidden[c]["rgb"].int()).abs().sum().item() for c in shown]
        assert len(shown) == 3
        assert max(diffs) > 0  # the robot was in view of at least one camera and is gone
        assert all(torch.equal(shown[c]["rgb"], again[c]["rgb"]) for c in shown)  # visibility restored
    finally:
        env.close()


@pytest.mark.gpu
def test_gpu_sim_many_parallel_envs():
    env = gym.make(ENV_ID, object=["storage_furniture:0", "storage_furniture:0"], num_envs=16,
                   obs_mode="state", sim_backend="physx_cuda")
    try:
        env.reset(seed=0)
        gt = env.unwrapped.ground_truth()
        assert gt["object_qpos"].shape[0] == 16 and gt["object_qpos"].is_cuda
        for _ in range(5):
            env.step(torch.zeros(16, 8, device="cuda"))
    finally:
        env.close()


def test_object_density_sets_the_mass_of_links_without_inertials():
    masses = {}
    for density in (300.0, 1000.0):
        env = make("refrigerator:1", object_density=density)
        try:
            env.reset(seed=0)
            masses[density] = torch.cat([link.mass for link in env.unwrapped.object.links])
        finally:
            env.close()
    moving = masses[300.0] > 0
    assert moving.any()
    assert torch.allclose(masses[1000.0][moving] / masses[300.0][moving], torch.tensor(1000.0 / 300.0), rtol=1e-3)
    with pytest.raises(ValueError, match="object_density"):
        make("refrigerator:1", object_density=0.0)
