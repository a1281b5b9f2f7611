"""The key-pose primitive and its torchrl envs, on procedural objects (CPU sim, tiny cameras)."""

import functools

import gymnasium as gym
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from actaim2 import keys
from actaim2.collectors import UniformKeyPosePolicy
from actaim2.envs import ENV_ID, InvalidKeyPoseError, KeyPoseEnv, KeyPosePrimitive, KeyPoses
from actaim2.envs.scripted import scripted_keyposes

pytestmark = pytest.mark.slow


def make_task(obj):
    env = gym.make(ENV_ID, object=obj, obs_mode="state", control_mode="pd_joint_pos", camera_width=64,
                   camera_height=64, num_cameras=2, reconfiguration_freq=0)
    env.reset(seed=0)
    return env


def run(env, joint, direction, mode, capture=False):
    env.reset(seed=0)
    base = env.unwrapped
    kp = scripted_keyposes(base.assets[0], base.placements[0], joint, direction, mode=mode)
    out = KeyPosePrimitive(env).execute(kp[None], capture=capture)
    names = [j.name for j in base.assets[0].joints]
    return out, out[keys.GT_DELTA][0, names.index(joint)].item()


@pytest.fixture(scope="module")
def cabinet():
    env = make_task("storage_furniture:0")
    yield env
    env.close()


def test_grasp_and_pull_opens_a_drawer_by_30_percent(cabinet):
    out, delta = run(cabinet, "joint_drawer_1", +1, "grasp", capture=True)
    assert delta >= 0.3, delta
    assert out[keys.PRIMITIVE, "reached"].all() and out[keys.PRIMITIVE, "grasped"].all()
    assert out[keys.OBS_KEYPOSES].batch_size == torch.Size([1, 4])
    assert out[keys.OBS_KEYPOSES][keys.RGB].shape == (1, 4, 2, 64, 64, 3)
    assert out[keys.OBS_INIT][keys.RGB].shape == out[keys.OBS_FINAL][keys.RGB].shape == (1, 2, 64, 64, 3)
    # the robot-hidden O_final differs from O_init where the drawer moved
    assert (out[keys.OBS_FINAL][keys.DEPTH] - out[keys.OBS_INIT][keys.DEPTH]).abs().max() > 0.02


def test_push_closes_a_drawer_by_30_percent(cabinet):
    _, delta = run(cabinet, "joint_drawer_1", -1, "grasp")
    assert delta <= -0.3, delta
    _, delta = run(cabinet, "joint_drawer_1", -1, "push")
    assert delta <= -0.3, delta


def test_grasp_and_pull_opens_a_refrigerator_door():
    # solid at SAPIEN's default density (1000 kg/m^3) the door weighed 21.5 kg: grasped, it stayed shut
    env = make_task("refrigerator:1")
    try:
        out, delta = run(env, "joint_door_1", +1, "grasp")
    finally:
        env.close()
    assert out[keys.PRIMITIVE, "grasped"].all() and delta >= 0.3, delta


@pytest.mark.parametrize("obj,joint", [("faucet:0", "joint_lever_0"), ("door:0", "joint_door_0")],
                         ids=["faucet lever turns", "door swings"])
def test_pushing_turns_a_revolute_part(obj, joint):
    env = make_task(obj)
    try:
        _, delta = run(env, joint, -1, "push")
        assert delta <= -0.3, delta
    finally:
        env.close()


def test_unreachable_and_invalid_poses(cabinet):
    cabinet.reset(seed=0)
    prim = KeyPosePrimitive(cabinet)
    q = [1.0, 0.0, 0.0, 0.0]
    far = KeyPoses.from_sequence([[0.4, 0, 0.6], [0.4, 0, 0.6], [0.4, 0, 0.6], [1.05, 0.0, 0.3]], [q] * 4, [1, 1, 0, 0])
    out = prim.execute(far[None], capture=False)
    assert not out[keys.PRIMITIVE, "reached"][0, 3] and not out[keys.PRIMITIVE, "ik_ok"][0, 3]
    bad = far.clone()
    bad.quaternion[0] = torch.tensor([2.0, 0, 0, 0])
    with pytest.raises(InvalidKeyPoseError, match="quaternion norm"):
        prim.execute(bad[None])
    qpos = cabinet.unwrapped.agent.robot.get_qpos().clone()
    flagged = prim.execute(bad[None], on_invalid="flag", capture=False)
    assert not flagged[keys.PRIMITIVE, "valid"][0]
    assert torch.allclose(cabinet.unwrapped.agent.robot.get_qpos()[:, :7], qpos[:, :7], atol=0.02)  # held still


def test_keypose_env_specs_both_modes():
    env = KeyPoseEnv("switch:0", camera_width=64, camera_height=64, num_cameras=2)
    try:
        check_env_specs(env)
        assert env.action_spec.shape == (1, 4, 8)
    finally:
        env.close()
    env = KeyPoseEnv("switch:0", stepwise=True, camera_width=64, camera_height=64, num_cameras=2)
    try:
        check_env_specs(env)
        assert env.action_spec.shape == (1, 8)
    finally:
        env.close()


def test_stepwise_env_returns_each_key_pose_observation():
    env = KeyPoseEnv("storage_furniture:0", stepwise=True, camera_width=64, camera_height=64, num_cameras=2)
    try:
        base = env.base_env
        kp = scripted_keyposes(base.assets[0], base.placements[0], "joint_drawer_1", 1)
        td = env.reset()
        for s in range(4):
            td.set(keys.ACTION, kp.to_action()[None, s])
            td = env.step(td)["next"]
            assert int(td[keys.STAGE]) == s + 1 and bool(td[keys.DONE]) == (s == 3)
            assert td[keys.RGB].shape == (1, 2, 64, 64, 3)
        assert td[keys.GT_DELTA].max() >= 0.3
        assert td[keys.OBS_FINAL][keys.DEPTH].abs().sum() > 0
    finally:
        env.close()


def test_two_collector_workers_gather_random_trajectories():
    import torch.multiprocessing as mp
    from torchrl.collectors import MultiSyncCollector

    from actaim2.collectors import use_file_system_sharing

    use_file_system_sharing()
    assert mp.get_sharing_strategy() == "file_system"
    make = functools.partial(KeyPoseEnv, "storage_furniture:0", camera_width=64, camera_height=64, num_cameras=2)
    policy = UniformKeyPosePolicy(torch.tensor([[0.35, -0.3, 0.4], [0.9, 0.3, 1.0]]), seed=0)
    from torchrl.weight_update import SharedMemWeightSyncScheme

    collector = MultiSyncCollector([make, make], policy=policy, frames_per_batch=4, total_frames=4,
                                   weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
    try:
        batches = [b.clone() for b in collector]
    finally:
        collector.shutdown()
    assert sum(b.numel() for b in batches) == 4
    b = batches[0]
    assert b["next", keys.OBS_KEYPOSES][keys.RGB].shape[-5:] == (4, 2, 64, 64, 3)
    assert b["next", keys.PRIMITIVE, "valid"].all()
