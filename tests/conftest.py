import os

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys

# Procedural objects are written to a per-session cache so tests never touch the user's cache.
os.environ.setdefault("ACTAIM2_CACHE", os.path.join(os.path.dirname(__file__), "..", ".actaim2_cache", "tests"))


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs CUDA and ManiSkill's GPU simulation")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


def wall_with_bar(n_wall=3000, n_bar=600, seed=0):
    """A cloud of a wall (x = 0.7) and a horizontal bar handle 4 cm in front of it, along y: ``[n_wall + n_bar, 3]``,
    the wall's points first (``from conftest import wall_with_bar``)."""
    g = torch.Generator().manual_seed(seed)
    wall = torch.rand(n_wall, 3, generator=g) * torch.tensor([0.0, 0.6, 0.6]) + torch.tensor([0.7, -0.3, 0.3])
    t = torch.rand(n_bar, generator=g) * 0.16 - 0.08
    ang = torch.rand(n_bar, generator=g) * 2 * torch.pi
    bar = torch.stack([0.66 + 0.007 * torch.cos(ang), t, 0.6 + 0.007 * torch.sin(ang)], -1)
    return torch.cat([wall, bar])


@pytest.fixture(scope="session")
def tmp_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("objects")


# --- small models and synthetic data the models' tests and their trainers' tests share --------------------

#: a ModeSelectorConfig's sizes
SMALL_MODE_SELECTOR = dict(num_views=3, obs_dim=8, embedding_dim=8, hidden=64, x_dim=8, y_dim=8)
#: an ActionPredictorConfig's
SMALL_ACTION_PREDICTOR = dict(image_size=48, patch_size=8, dim=64, view_layers=1, joint_layers=2, cond_layers=1,
                              embedding_dim=16, workspace_center=[0.6, 0.0, 0.5], workspace_half_size=0.4)


def two_scenes(n_per_mode: int = 16, *, small: float = 0.5, large: float = 10.0, seed: int = 0) -> TensorDict:
    """Two scenes, each rendered alike every time (as an object at its reset), with two modes each: one
    scene's changes 20 times smaller than the other's and the features far larger than both (as a
    faucet's next to a cabinet's, from a frozen encoder)."""
    g = torch.Generator().manual_seed(seed)
    scenes = 40.0 * torch.randn(2, 3, 8, generator=g)
    dirs = torch.randn(2, 2, 3, 8, generator=g)
    dirs = dirs / dirs.flatten(2).norm(dim=-1)[..., None, None]
    obs, eps, scene, mode = [], [], [], []
    for s, size in enumerate((large, small)):
        for m in range(2):
            obs.append(scenes[s].expand(n_per_mode, 3, 8))
            eps.append(size * dirs[s, m] + 0.02 * size * torch.randn(n_per_mode, 3, 8, generator=g))
            scene += [s] * n_per_mode
            mode += [m] * n_per_mode
    return TensorDict({keys.OBS_FEATURES: torch.cat(obs), keys.TASK_EMBEDDING: torch.cat(eps),
                       (keys.VALIDATION, "object"): torch.tensor(scene), (keys.VALIDATION, "mode"): torch.tensor(mode)},
                      [4 * n_per_mode])


def part_scenes(n_scenes: int, per_mode: int, *, seed: int) -> TensorDict:
    """Scenes of one 8 x 8 view (RGB + depth) with a 2 x 2 part at a random place; its two modes move the
    part nearer the camera (depth - 0.3, colour + 0.2) or away (depth + 0.3, colour - 0.2)."""
    g = torch.Generator().manual_seed(seed)
    obs, emb, mode = [], [], []
    for _ in range(n_scenes):
        img = torch.zeros(4, 8, 8)
        img[3] = 1.0
        r, c = torch.randint(0, 7, (2,), generator=g).tolist()
        img[:3, r:r + 2, c:c + 2] = 0.5
        img[3, r:r + 2, c:c + 2] = 0.7
        for m, sign in enumerate((1.0, -1.0)):
            change = torch.zeros(4, 8, 8)
            change[:3, r:r + 2, c:c + 2] = 0.2 * sign
            change[3, r:r + 2, c:c + 2] = -0.3 * sign
            for _ in range(per_mode):
                obs.append(img.flatten())
                emb.append((change * (1 + 0.05 * torch.randn(4, 8, 8, generator=g))).flatten())
                mode.append(m)
    td = TensorDict({keys.OBS_FEATURES: torch.stack(obs)[:, None], keys.TASK_EMBEDDING: torch.stack(emb)[:, None]},
                    [len(obs)])
    td.set((keys.VALIDATION, "mode"), torch.tensor(mode))
    return td
