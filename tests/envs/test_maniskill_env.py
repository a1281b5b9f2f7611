"""The native torchrl env for ManiSkill3."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from actaim2 import keys
from actaim2.envs import ManiSkillEnv

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ours():
    env = ManiSkillEnv("ActAIM2-Articulated-v1", object="storage_furniture:0", obs_mode="rgbd",
                       camera_width=64, camera_height=64)
    yield env
    env.close()


def test_check_env_specs_pickcube_state():
    env = ManiSkillEnv("PickCube-v1", obs_mode="state", render_backend="none")
    try:
        check_env_specs(env)
        assert env.batch_size == torch.Size([1])
        assert env.observation_spec[keys.STATE].shape[0] == 1
    finally:
        env.close()


def test_check_env_specs_pickcube_rgbd():
    env = ManiSkillEnv("PickCube-v1", obs_mode="rgbd", sensor_configs=dict(width=64, height=64))
    try:
        check_env_specs(env)
        td = env.reset()
        assert td[keys.RGB].shape == (1, 1, 64, 64, 3)
        assert td[keys.DEPTH].dtype == torch.float32
    finally:
        env.close()


def test_check_env_specs_our_task(ours):
    check_env_specs(ours)


def test_camera_layout_and_depth_in_metres(ours):
    td = ours.reset()
    assert td[keys.RGB].shape == (1, 5, 64, 64, 3) and td[keys.RGB].dtype == torch.uint8
    assert td[keys.DEPTH].shape == (1, 5, 64, 64, 1)
    raw = ours.base_env._get_obs_sensor_data()
    mm = raw["cam0"]["depth"][0].to(torch.float32)
    assert torch.allclose(td[keys.DEPTH][0, 0], mm / 1000.0)
    valid = td[keys.DEPTH] > 0
    assert 0.2 < td[keys.DEPTH][valid].median() < 5.0  # a scene a metre or two away, in metres
    # cam2world inverts the OpenCV extrinsics
    w2c = torch.eye(4).repeat(5, 1, 1)
    w2c[:, :3] = td[keys.EXTRINSICS][0]
    assert torch.allclose(td[keys.CAM2WORLD][0] @ w2c, torch.eye(4).expand(5, 4, 4), atol=1e-4)
    assert td[keys.INTRINSICS].shape == (1, 5, 3, 3)


def test_ground_truth_only_under_validation(ours):
    td = ours.reset()
    leaves = [k for k in td.keys(include_nested=True, leaves_only=True)]
    gt_like = [k for k in leaves if "object_q" in str(k) or "moved" in str(k)]
    assert gt_like and all(keys.is_validation_key(k) for k in gt_like)
    assert keys.GT_QPOS in leaves and keys.GT_QLIMITS in leaves


def test_rollout(ours):
    td = ours.rollout(4)
    assert td.batch_size == torch.Size([1, 4])
    assert td["next", keys.REWARD].shape == (1, 4, 1)


def test_collector_rolls_out_our_task():
    from torchrl.collectors import Collector

    env = ManiSkillEnv("ActAIM2-Articulated-v1", object="faucet:0", obs_mode="rgbd",
                       camera_width=64, camera_height=64, num_cameras=2)
    collector = Collector(env, policy=None, frames_per_batch=4, total_frames=8)
    try:
        batches = [b.clone() for b in collector]
    finally:
        collector.shutdown()  # closes the env too
    assert len(batches) == 2 and batches[0].numel() == 4
    assert batches[0]["next", keys.RGB].shape[-4:] == (2, 64, 64, 3)
    assert (batches[0]["action"].abs() <= 1).all()


def test_seed_is_used_on_next_reset(ours):
    ours.set_seed(3)
    a = ours.reset()[keys.AGENT_QPOS]
    ours.set_seed(3)
    b = ours.reset()[keys.AGENT_QPOS]
    assert torch.equal(a, b)


def test_capture_hides_robot(ours):
    ours.reset()
    shown, hidden = ours.capture(hide_robot=False), ours.capture(hide_robot=True)
    assert shown[keys.RGB].shape == hidden[keys.RGB].shape == (1, 5, 64, 64, 3)
    assert not torch.equal(shown[keys.RGB], hidden[keys.RGB])


def test_unstackable_cameras_raise_a_clear_error():
    from actaim2.envs import stack_cameras

    data = {"a": {"rgb": torch.zeros(1, 8, 8, 3, dtype=torch.uint8)},
            "b": {"rgb": torch.zeros(1, 4, 4, 3, dtype=torch.uint8)}}
    with pytest.raises(ValueError, match="cameras must share one image size"):
        stack_cameras(data, {})


@pytest.mark.gpu
def test_batched_gpu_env_specs():
    env = ManiSkillEnv("ActAIM2-Articulated-v1", num_envs=8, sim_backend="physx_cuda", obs_mode="rgbd",
                       camera_width=64, camera_height=64, object="storage_furniture:0")
    try:
        check_env_specs(env)
        td = env.rollout(3)
        assert td.batch_size == torch.Size([8, 3]) and td.device.type == "cuda"
    finally:
        env.close()
