"""The observation transforms inside a TransformedEnv on the real task."""

import pytest
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from actaim2 import keys
from actaim2.envs import FusedPointCloud, ManiSkillEnv, OrthographicViews
from actaim2.envs.geometry import backproject_depth

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def base():
    env = ManiSkillEnv("ActAIM2-Articulated-v1", object="table:0", obs_mode="rgb+depth+segmentation",
                       camera_width=64, camera_height=64)
    yield env
    env.close()


def test_check_env_specs_with_transforms(base):
    wb = base.base_env.workspace_bounds()
    env = TransformedEnv(base, Compose(FusedPointCloud(num_points=2048, bounds=wb),
                                       OrthographicViews(bounds=wb, image_size=32)))
    check_env_specs(env)
    td = env.reset()
    assert td[keys.POINTS].shape == (1, 2048, 3)
    assert td[keys.ORTHO_VIEWS].shape == (1, 5, 10, 32, 32)
    step = env.rollout(2)
    assert step["next", keys.ORTHO_VIEWS].shape == (1, 2, 5, 10, 32, 32)


def test_rendered_ground_backprojects_onto_the_floor(base):
    td = base.reset()
    seg = td[keys.SEGMENTATION][0]
    ground_id = int(base.base_env.ground.per_scene_id[0])
    pts = backproject_depth(td[keys.DEPTH][0], td[keys.INTRINSICS][0], td[keys.CAM2WORLD][0])
    on_ground = (seg[..., 0] == ground_id) & (td[keys.DEPTH][0, ..., 0] > 0)
    z = pts[on_ground][:, 2]
    assert on_ground.sum() > 500
    assert z.abs().quantile(0.99) < 1e-3  # within a millimetre of the floor plane
